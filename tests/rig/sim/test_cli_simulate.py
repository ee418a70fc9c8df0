"""lead-simulate: flags, refusals with exit code 2, and a real run's summary."""

from __future__ import annotations

import pytest

import cli
from rig.capture import open_capture


def test_help_lists_the_flags(capsys):
    with pytest.raises(SystemExit) as e:
        cli.simulate_main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for flag in ("--preset", "--seed", "--formats", "--bayer", "--force", "{tiny,demo,full}"):
        assert flag in out


def test_refusals_exit_2_with_one_line(tmp_path, capsys):
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "x").write_text("x")
    assert cli.simulate_main([str(busy), "--preset", "tiny"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("lead-simulate: error:") and "not empty" in err and "\n" not in err
    assert cli.simulate_main([str(tmp_path / "new"), "--formats", "pcap,las"]) == 2
    assert "formats" in capsys.readouterr().err
    assert cli.simulate_main([str(tmp_path / "new"), "--seed", "-3"]) == 2
    assert not (tmp_path / "new").exists()
    capsys.readouterr()
    # OUT below a file: one line naming OUT, not a traceback
    assert cli.simulate_main([str(busy / "x" / "cap"), "--preset", "tiny"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("lead-simulate: error:") and "not a folder" in err and "\n" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["busy"]


@pytest.mark.slow
def test_a_tiny_run_prints_the_stage_table(tmp_path, capsys):
    out = tmp_path / "cap"
    code = cli.simulate_main([str(out), "--preset", "tiny", "--seed", "2", "--formats", "lvx"])
    assert code == 0
    text = capsys.readouterr().out
    for stage in ("Tele-15 packets", "camera frames", "VZ-2000 scans", "points/s", "frames/s"):
        assert stage in text
    cap = open_capture(out)
    assert cap.lidar_recording.suffix == ".lvx" and len(cap.rig.stations) == 2
