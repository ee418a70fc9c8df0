"""lead-inspect and lead-convert: the JSON summary against the real capture's measured facts, the
table, --port / --lenient, exit code 2 with one line on bad input, and the LVX start-up path
importing nothing heavy."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

import cli
from rig.recording import LvxReader, PcapReader
from tests.conftest import (
    PTP_T0,
    REAL_CAPTURE,
    lvx_file,
    make_packets,
    pcap_file,
    requires_real_capture,
    tele15_stream,
    udp_frame,
    write,
)

ROOT = Path(__file__).resolve().parents[1]


def inspect_json(capsys, *args) -> dict:
    assert cli.inspect_main([*map(str, args), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def check_real_oracles(s: dict) -> None:
    """Every fact of ../shared/data/README.md."""
    assert s["format"] == "pcap"
    assert s["packets"] == 1000 and s["point_packets"] == 926 and s["imu_packets"] == 74
    assert s["data_types"] == {"2": 926, "6": 74}
    assert s["point_slots"] == 88_896 and s["points"] == 88_844 and s["zero_points"] == 52
    assert s["tags"] == {"0x10": 88_580, "0x18": 264}
    assert s["timestamp_type"] == 1 and s["timestamp_types"] == {"1": 1000}
    assert s["first_stamp_ns"] == 1726588075299964555
    assert s["last_stamp_ns"] == 1726588075669376635
    assert s["packet_spacing_ns"]["median"] == 399_360
    assert (s["packet_spacing_ns"]["min"], s["packet_spacing_ns"]["max"]) == (397_880, 400_840)
    assert s["status"]["word"] == "0x40006840"
    assert (s["status"]["dirty_warn"], s["status"]["fan_status"], s["status"]["ptp_status"]) == (
        1,
        1,
        1,
    )
    assert (s["status"]["time_sync_status"], s["status"]["system_status"]) == (1, 1)
    assert s["duration_s"] == pytest.approx(0.369, abs=5e-4)
    assert s["point_rate_hz"] == pytest.approx(240_000, rel=0.01)
    assert s["range_m"][0] >= 15.77 and s["range_m"][1] < 29.0
    assert [round(v, 3) for v in s["extent_m"]["x"]] == [15.774, 28.863]
    assert s["extent_m"]["x"][0] < s["mean_xyz"][0] < s["extent_m"]["x"][1]
    assert s["time_jumps_back"] == 0
    assert [round(v, 2) for v in s["fov_deg"]["azimuth"]] == [-7.28, 7.27]
    assert [round(v, 2) for v in s["fov_deg"]["elevation"]] == [-8.07, 8.08]
    assert s["imu_first"]["timestamp_ns"] == 1726588075301351415
    assert s["imu_first"]["gyro_rad_s"] == pytest.approx([0.0010, -0.0029, 0.0010], abs=6e-5)
    assert s["imu_first"]["acc_g"] == pytest.approx([-0.073, -0.011, 0.992], abs=6e-4)
    assert s["bad_packets"]["count"] == 0 and s["skipped"]["count"] == 0


@requires_real_capture
def test_inspect_json_real_capture(capsys):
    check_real_oracles(inspect_json(capsys, REAL_CAPTURE))


@requires_real_capture
def test_inspect_json_real_capture_as_lvx(capsys, tmp_path):
    assert cli.convert_main([str(REAL_CAPTURE), str(tmp_path / "real.lvx")]) == 0
    s = inspect_json(capsys, tmp_path / "real.lvx")
    assert s["format"] == "lvx" and s["version"] == "1.1.0.0"
    check_real_oracles({**s, "format": "pcap"})


def test_inspect_json_whole_process_imports_nothing_heavy(tmp_path):
    stream = tele15_stream(200)
    path = write(tmp_path, "a.lvx", lvx_file([[(0, p) for p in stream.payloads]]))
    code = (
        "import sys, json, cli\n"
        f"rc = cli.inspect_main([{str(path)!r}, '--json'])\n"
        "print(json.dumps(sorted(m.split('.')[0] for m in sys.modules)), file=sys.stderr)\n"
        "sys.exit(rc)\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True
    )
    summary = json.loads(done.stdout)
    assert summary["point_packets"] == 200 and summary["points"] == int(stream.points.valid.sum())
    modules = set(json.loads(done.stderr.strip().splitlines()[-1]))
    assert {"numpy", "rig"} <= modules
    assert not modules & {"dpkt", "laspy", "rich", "pydantic", "yaml", "torch", "scipy", "cv2"}


def test_inspect_table(capsys, tmp_path):
    path = write(
        tmp_path,
        "a.pcap",
        pcap_file([(PTP_T0, udp_frame(p)) for p in make_packets(2, 3).payloads()]),
    )
    assert cli.inspect_main([str(path)]) == 0
    out = capsys.readouterr().out
    assert "packets" in out and "3 (3 point, 0 IMU)" in out and "0x40006840" in out


def test_inspect_port_filter(capsys, tmp_path):
    a, b = make_packets(2, 2, seed=1).payloads(), make_packets(2, 3, seed=2).payloads()
    frames = [(PTP_T0, udp_frame(p)) for p in a]
    frames += [(PTP_T0, udp_frame(p, dst=("10.222.1.1", 56002))) for p in b]
    path = write(tmp_path, "p.pcap", pcap_file(frames))
    assert inspect_json(capsys, path)["point_packets"] == 5
    s = inspect_json(capsys, path, "--port", "56002")
    assert s["point_packets"] == 3 and s["skipped"]["by_kind"] == {"port": 2}


def corrupt_lvx(tmp_path) -> Path:
    pk = make_packets(2, 4, seed=3).payloads()
    bad = bytearray(pk[1])
    bad[0] = 9  # packet version 9
    return write(
        tmp_path, "c.lvx", lvx_file([[(0, pk[0]), (0, bytes(bad))], [(0, pk[2]), (0, pk[3])]])
    )


def test_inspect_strict_error_and_lenient(capsys, tmp_path):
    path = corrupt_lvx(tmp_path)
    assert cli.inspect_main([str(path), "--json"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert err.startswith("lead-inspect: error: Livox packet version 9, expected 5 (at byte ")
    s = inspect_json(capsys, path, "--lenient")
    assert s["point_packets"] == 3 and s["bad_packets"] == {"count": 1, "by_reason": {"version": 1}}


@pytest.mark.parametrize("content", [None, b"", b"hello world, not a capture"])
def test_inspect_bad_input_exit_2(capsys, tmp_path, content):
    path = tmp_path / "x.pcap"
    if content is not None:
        path.write_bytes(content)
    assert cli.inspect_main([str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("lead-inspect: error: ")


# --- lead-convert --------------------------------------------------------------------------------


def test_convert_round_trip(capsys, tmp_path):
    stream = tele15_stream(300, seed=4)
    src = write(
        tmp_path,
        "in.pcap",
        pcap_file([(PTP_T0 + i, udp_frame(p)) for i, p in enumerate(stream.payloads)]),
    )
    assert cli.convert_main([str(src), str(tmp_path / "mid.lvx")]) == 0
    assert cli.convert_main([str(tmp_path / "mid.lvx"), str(tmp_path / "out.pcap")]) == 0
    assert f"wrote {len(stream.payloads):,} datagrams" in capsys.readouterr().err
    assert [p.payload for p in LvxReader(tmp_path / "mid.lvx").packages()] == stream.payloads
    got = [p for c in PcapReader(tmp_path / "out.pcap").datagram_chunks() for p in c.payloads()]
    assert got == stream.payloads
    for suffix in (".ply", ".las", ".csv"):
        assert cli.convert_main([str(tmp_path / "mid.lvx"), str(tmp_path / f"p{suffix}")]) == 0
        assert (tmp_path / f"p{suffix}").stat().st_size > 1000


def test_convert_bad_input(capsys, tmp_path):
    path = corrupt_lvx(tmp_path)
    before = sorted(p.name for p in tmp_path.iterdir())
    for out in ("o.pcap", "o.lvx", "o.las"):
        assert cli.convert_main([str(path), str(tmp_path / out)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "lead-convert: error: Livox packet version 9" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    assert cli.convert_main([str(path), str(tmp_path / "o.txt")]) == 2
    assert "expected an output ending in .pcap, .lvx, .ply, .las, .csv" in capsys.readouterr().err
    assert cli.convert_main([str(path), str(tmp_path / "o.pcap"), "--lenient"]) == 0
    assert "bad {'version': 1}" in capsys.readouterr().err
    assert cli.convert_main([str(tmp_path / "missing.lvx"), str(tmp_path / "o2.pcap")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_convert_never_replaces_its_input_nor_names_a_temporary_file(capsys, tmp_path):
    stream = tele15_stream(20)
    src = write(
        tmp_path,
        "in.pcap",
        pcap_file([(int(t), udp_frame(p)) for t, p in zip(stream.stamps_ns, stream.payloads)]),
    )
    before = src.read_bytes()
    assert cli.convert_main([str(src), str(src)]) == 2
    assert "is the input file" in capsys.readouterr().err
    assert src.read_bytes() == before
    (tmp_path / "afile").write_bytes(b"")
    for out in (tmp_path / "nodir" / "o.lvx", tmp_path / "afile" / "o.ply"):
        assert cli.convert_main([str(src), str(out)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"cannot write {out}" in err and ".tmp" not in err


@pytest.mark.parametrize(
    "argv",
    [
        ["lead-inspect", "x.pcap", "--port", "70000"],
        ["lead-convert", "x.pcap", "y.lvx", "--port", "-1"],
        ["lead-record", "x.lvx", "--lidar-ip", "10.0.0.1.5"],
        ["lead-record", "x.lvx", "--no-control", "--data-port", "65536"],
    ],
)
def test_addresses_and_ports_are_checked_by_the_parser(capsys, argv):
    main = {"lead-inspect": cli.inspect_main, "lead-convert": cli.convert_main,
            "lead-record": cli.record_main}[argv[0]]  # fmt: skip
    with pytest.raises(SystemExit) as exit_:
        main(argv[1:])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "expected an IPv4 address" in err or "expected a UDP port 0 to 65535" in err
    assert "Traceback" not in err
