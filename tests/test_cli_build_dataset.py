"""lead-build-dataset: help, config dump and round trip, a KITTI build, exit codes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import yaml

import cli
from dataset import store
from tests.dataset.test_kitti import DATE, DRIVE, make_kitti_tree

ROOT = Path(__file__).resolve().parents[1]


def test_help_is_quick_and_lists_the_flags():
    out = subprocess.run(
        [sys.executable, "-c", "import cli, sys; sys.exit(cli.build_dataset_main(['--help']))"],
        cwd=ROOT, capture_output=True, text=True, check=True,
    )  # fmt: skip
    for flag in ("--out", "--kitti", "--workers", "--executor", "--config", "--dump-config"):
        assert flag in out.stdout
    # --help must not import the heavy modules
    probe = "import cli, sys; cli.build_dataset_main(['--version']) ; print(sorted(m for m in sys.modules if m.startswith(('dataset', 'scipy', 'cv2'))))"
    res = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True)
    assert "dataset.build" not in res.stdout and "cv2" not in res.stdout


def test_dump_config_round_trips_through_config(tmp_path, capsys):
    assert cli.build_dataset_main(["--dump-config", "--workers", "3"]) == 0
    text = capsys.readouterr().out
    data = yaml.safe_load(text)
    assert data["workers"] == 3 and data["partial"]["window_ms"] == 100.0
    (tmp_path / "c.yaml").write_text(text)
    assert cli.build_dataset_main(["--dump-config", "--config", str(tmp_path / "c.yaml")]) == 0
    assert capsys.readouterr().out == text


def test_bad_config_and_arguments_exit_2(tmp_path, capsys):
    (tmp_path / "c.yaml").write_text("ground_truth:\n  splat_scal: 2\n")
    assert cli.build_dataset_main(["--config", str(tmp_path / "c.yaml"), "--dump-config"]) == 2
    assert "ground_truth.splat_scal" in capsys.readouterr().err
    assert cli.build_dataset_main(["--kitti", str(tmp_path)]) == 2
    assert "--out DS is required" in capsys.readouterr().err
    assert cli.build_dataset_main(["--out", str(tmp_path / "ds")]) == 2
    assert "capture folders and/or --kitti" in capsys.readouterr().err
    assert (
        cli.build_dataset_main(["--out", str(tmp_path / "ds"), "--kitti", str(tmp_path / "none")])
        == 2
    )
    assert "not a KITTI raw-data folder" in capsys.readouterr().err


def test_kitti_build_and_summary(tmp_path, capsys):
    root, _ = make_kitti_tree(tmp_path / "kitti", n_frames=3)
    ds = tmp_path / "ds"
    assert cli.build_dataset_main(["--kitti", str(root), "--out", str(ds)]) == 0
    out = capsys.readouterr().out
    assert "card.md" in out and "built" in out
    assert len(store.DatasetReader(ds)) == 3
    cfg = yaml.safe_load((ds / "build-config.yaml").read_text())
    assert cfg["kitti"]["modes"] == ["center"]
    # A sample that cannot be built: the build finishes, lists it, and exits 1.
    (root / DATE / DRIVE / "image_02" / "data" / "0000000001.png").write_bytes(b"not a png")
    assert cli.build_dataset_main(["--kitti", str(root), "--out", str(tmp_path / "ds2")]) == 1
    out = capsys.readouterr().out
    assert "failed:" in out and "0000000001" in out
    first = store.DatasetReader(tmp_path / "ds2").sample(0)  # its next frame is the broken one
    assert first.next_image is None and first.record.quality["neighbours_dropped"] == 1
