"""Every command against hostile and unlucky inputs, as a user would meet them: configuration
bombs, bad values, damaged checkpoints and captures, a full or read-only disk, SIGTERM. Each
ends in one line on stderr with exit 2 (bad input) or 1 (the run failed), leaves no partial
output, and loses nothing a rerun needs. The hostile files are built here, byte by byte.

The library-level cases live beside their modules (tests/dataset/test_store.py,
tests/dataset/test_tls.py, tests/rig/test_frames.py, tests/model/test_checkpoints.py, ...).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

import cli
from tests.conftest import imu_packets, make_packets, pcap_file, udp_frame

ROOT = Path(__file__).resolve().parents[1]


def one_line_error(capsys, prog: str) -> str:
    """stderr of the command just run, asserted to be its one error line; returns the message."""
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"{prog}: error: "), repr(err)
    return err.removeprefix(f"{prog}: error: ").strip()


def alias_bomb(path: Path) -> Path:
    """A few hundred bytes of YAML whose nested aliases expand to 9^10 (3.5 billion) strings."""
    lines = ["a0: &a0 [" + ",".join(["lol"] * 9) + "]"]
    lines += [f"a{i}: &a{i} [" + ",".join([f"*a{i - 1}"] * 9) + "]" for i in range(1, 10)]
    path.write_text("\n".join(lines) + "\n")
    return path


# --- configuration bombs (1) -------------------------------------------------------------------


@pytest.mark.parametrize(
    ("main", "prog", "argv"),
    [
        (cli.train_main, "lead-train", ["--dump-config"]),
        (cli.eval_main, "lead-eval", ["model.pt", "ds"]),
        (cli.build_dataset_main, "lead-build-dataset", ["--dump-config"]),
        (cli.calibrate_main, "lead-calibrate", ["--dump-config"]),
    ],
)
def test_an_alias_bomb_config_is_refused_at_once(tmp_path, capsys, main, prog, argv):
    bomb = alias_bomb(tmp_path / "bomb.yaml")
    assert bomb.stat().st_size < 500
    assert main(["--config", str(bomb), *argv]) == 2
    message = one_line_error(capsys, prog)
    assert "expands to more than 1,000,000 nodes" in message and "lol" not in message


def test_a_ros2_bag_whose_metadata_is_an_alias_bomb_is_refused_at_once(tmp_path, capsys):
    bag = tmp_path / "bag"
    bag.mkdir()
    alias_bomb(bag / "metadata.yaml")
    assert cli.inspect_main([str(bag)]) == 2
    message = one_line_error(capsys, "lead-inspect")
    assert "metadata.yaml: the YAML expands to more than 1,000,000 nodes" in message


# --- datasets and checkpoints with bad values (3, 8, 10) --------------------------------------


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    from tests.model.synthetic import write_dataset

    return write_dataset(tmp_path_factory.mktemp("ds") / "ds", [0], [7], frames=2)


@pytest.fixture(scope="module")
def model_pt(ds, tmp_path_factory):
    """A model.pt of one training step (evaluation needs weights, not good ones)."""
    tmp = tmp_path_factory.mktemp("model")
    argv = [str(ds), "--out", str(tmp / "run"), "--config", str(micro_yaml(tmp / "m.yaml", 1))]
    assert cli.train_main(argv) == 0
    return tmp / "run" / "model.pt"


def micro_yaml(path: Path, teacher: int = 2, generator: int = 0) -> Path:
    from tests.model.helpers import MICRO_MODEL

    cfg = {
        "threads": 1,
        "checkpoint_every": 1,
        "model": {**MICRO_MODEL, "decoder_channels": list(MICRO_MODEL["decoder_channels"])},
        "data": {"height": 64, "width": 96, "batch_size": 2},
        "optim": {"teacher_steps": teacher, "generator_steps": generator},
    }
    path.write_text(yaml.safe_dump(cfg))
    return path


def tree_hashes(folder: Path) -> dict[str, str]:
    import hashlib

    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}  # fmt: skip


def copy_dataset(ds: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(ds, dst)
    return dst


@pytest.mark.parametrize("value", [np.nan, np.inf, -1.0])
def test_eval_refuses_a_depth_map_that_is_not_finite_or_negative(ds, model_pt, tmp_path, capsys,
                                                                  value):  # fmt: skip
    import tifffile

    bad = copy_dataset(ds, tmp_path / "ds")
    gt = sorted((bad / "gt").glob("*.tif"))[0]
    depth = tifffile.imread(gt)
    depth[5, 5] = value
    tifffile.imwrite(gt, depth)  # written by another tool, as the dataset's reader may meet it
    out = tmp_path / "eval"
    assert cli.eval_main([str(model_pt), str(bad), "--json", "--out", str(out)]) == 2
    message = one_line_error(capsys, "lead-eval")
    assert f"{gt.name}: depths must be finite and >= 0" in message
    assert not out.exists()  # refused half way: no panels left behind


def test_eval_of_weights_that_do_not_fit_their_config_is_one_line(ds, model_pt, tmp_path, capsys):
    import torch

    state = torch.load(model_pt, weights_only=True)
    state["config"]["model"]["encoder_width"] *= 2
    torch.save(state, tmp_path / "other.pt")
    assert cli.eval_main([str(tmp_path / "other.pt"), str(ds)]) == 2
    assert "teacher: its weights do not fit its config" in one_line_error(capsys, "lead-eval")


def test_train_refused_on_a_bad_sample_leaves_no_run_folder(ds, tmp_path, capsys):
    bad = copy_dataset(ds, tmp_path / "ds")
    victim = sorted((bad / "partial").glob("train_*.tif"))[0]
    victim.write_bytes(b"II*\x00 not a depth map")
    run = tmp_path / "run"
    argv = [str(bad), "--out", str(run), "--config", str(micro_yaml(tmp_path / "m.yaml"))]
    assert cli.train_main(argv) == 2
    assert f"{victim.name}: not a readable TIFF depth map" in one_line_error(capsys, "lead-train")
    assert not run.exists()  # no config.json, checkpoints/ or logs of a run that never ran


# --- captures (9, 10) --------------------------------------------------------------------------


def tiny_capture(root: Path, stamp: str = "1000") -> Path:
    """A capture folder by hand: rig.yaml, two 8x6 frames and a pcap of Tele-15 packets."""
    import cv2

    (root / "camera").mkdir(parents=True)
    for name in ("a.png", "b.png"):
        cv2.imwrite(str(root / "camera" / name), np.full((6, 8, 3), 100, np.uint8))
    (root / "camera" / "timestamps.csv").write_text(
        f"file,timestamp_ns\na.png,{stamp}\nb.png,2000\n"
    )
    (root / "lidar").mkdir()
    frames = [(1000 + i, udp_frame(p)) for i, p in enumerate(make_packets(2, 5).payloads())]
    (root / "lidar" / "l.pcap").write_bytes(pcap_file(frames))
    eye = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0, 0, 0, 1.0]]
    rig = {
        "version": 1,
        "lidar": {"recording": "lidar/l.pcap"},
        "camera": {"frames": "camera", "intrinsics": {"width": 8, "height": 6, "fx": 5.0,
                                                      "fy": 5.0, "cx": 4.0, "cy": 3.0}},
        "T_cam_lidar": eye,
    }  # fmt: skip
    (root / "rig.yaml").write_text(yaml.safe_dump(rig))
    return root


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        ("stamp", "timestamp_ns 99999999999999999999999 does not fit 64 bits"),
        ("intrinsics", "the frames are 8x6 pixels (a.png), rig.yaml's camera.intrinsics are for "
                       "40000x30000"),
        ("rig.yaml", "rig.yaml: no such file"),
        ("recording", "got 'l.pcap' starting with 00 00 00"),
    ],
)  # fmt: skip
def test_a_refused_build_leaves_no_dataset_folder(tmp_path, capsys, damage, message):
    cap = tiny_capture(tmp_path / "cap", "99999999999999999999999" if damage == "stamp" else "1000")
    if damage == "intrinsics":
        text = (cap / "rig.yaml").read_text().replace("width: 8", "width: 40000")
        (cap / "rig.yaml").write_text(text.replace("height: 6", "height: 30000"))
    elif damage == "rig.yaml":
        (cap / "rig.yaml").unlink()
    elif damage == "recording":
        (cap / "lidar" / "l.pcap").write_bytes(b"\x00" * 64)
    out = tmp_path / "ds"
    assert cli.build_dataset_main([str(cap), "--out", str(out)]) == 2
    assert message in one_line_error(capsys, "lead-build-dataset")
    assert not out.exists()


# --- recordings (12) ---------------------------------------------------------------------------


def test_inspect_is_strict_about_padding_and_foreign_traffic(tmp_path, capsys):
    payloads = [*make_packets(2, 3).payloads(), *imu_packets(1).payloads()]
    good = pcap_file([(1000 + i, udp_frame(p)) for i, p in enumerate(payloads)])
    (tmp_path / "padded.pcap").write_bytes(good + bytes(16 * 10_000))
    assert cli.inspect_main([str(tmp_path / "padded.pcap")]) == 2
    assert "record of a 0-byte packet (zero padding?)" in one_line_error(capsys, "lead-inspect")
    assert cli.inspect_main([str(tmp_path / "padded.pcap"), "--lenient", "--json"]) == 0
    assert '"record": 10000' in capsys.readouterr().out
    dns = [(1000 + i, udp_frame(b"query %d" % i, dst=("10.0.0.1", 53))) for i in range(3)]
    (tmp_path / "dns.pcap").write_bytes(pcap_file(dns))
    assert cli.inspect_main([str(tmp_path / "dns.pcap")]) == 2
    assert "no Livox datagram among its frames" in one_line_error(capsys, "lead-inspect")
    assert cli.convert_main([str(tmp_path / "dns.pcap"), str(tmp_path / "dns.lvx")]) == 2
    one_line_error(capsys, "lead-convert")
    assert not (tmp_path / "dns.lvx").exists()


# --- full and read-only disks (4, 5) -----------------------------------------------------------


def test_a_full_disk_fails_a_build_that_resumes_to_the_clean_dataset(small_disk, tmp_path,
                                                                     capsys):  # fmt: skip
    from tests.dataset.test_kitti import make_kitti_tree

    root, _ = make_kitti_tree(tmp_path / "kitti", n_frames=4)
    clean = tmp_path / "clean"
    assert cli.build_dataset_main(["--kitti", str(root), "--out", str(clean)]) == 0
    small_disk.resize(256 * 1024)  # about half the dataset
    out = small_disk.path / "ds"
    assert cli.build_dataset_main(["--kitti", str(root), "--out", str(out)]) == 1
    err = capsys.readouterr()
    assert "No space left on device" in err.out + err.err and err.err.count("\n") <= 1
    small_disk.resize(64 * 1024 * 1024)
    assert cli.build_dataset_main(["--kitti", str(root), "--out", str(out)]) == 0
    assert tree_hashes(out) == tree_hashes(clean)


def test_a_full_disk_is_one_line_and_exit_1_for_every_writer(small_disk, ds, model_pt, tmp_path,
                                                             capsys):  # fmt: skip
    from dataset.store import read_manifest

    pcap = tmp_path / "in.pcap"
    payloads = make_packets(2, 200, seed=3).payloads()
    pcap.write_bytes(pcap_file([(1000 + i, udp_frame(p)) for i, p in enumerate(payloads)]))
    disk = small_disk.path
    runs = {
        "lead-convert": (cli.convert_main, [str(pcap), str(disk / "x.ply")]),
        "lead-convert ROS 1": (cli.convert_main, [str(pcap), str(disk / "x.bag")]),
        "lead-convert MCAP": (cli.convert_main, [str(pcap), str(disk / "x.mcap")]),
        "lead-convert ROS 2": (cli.convert_main, [str(pcap), str(disk / "x")]),
        "lead-simulate": (cli.simulate_main, [str(disk / "sim"), "--preset", "tiny"]),
        "lead-train": (cli.train_main, [str(ds), "--out", str(disk / "run"), "--config",
                                        str(micro_yaml(tmp_path / "m.yaml"))]),
        "lead-eval": (cli.eval_main, [str(model_pt), str(ds), "--out", str(disk / "eval")]),
    }  # fmt: skip
    for prog, (main, argv) in runs.items():
        assert main(argv) == 1, prog
        assert "No space left on device" in one_line_error(capsys, prog.split()[0])
        assert os.listdir(disk) == [], f"{prog} left {os.listdir(disk)}"
    from tests.dataset.test_kitti import make_kitti_tree

    kitti, _ = make_kitti_tree(tmp_path / "kitti", n_frames=2)
    runs["lead-build-dataset"] = (cli.build_dataset_main, ["--kitti", str(kitti), "--out",
                                                           str(disk / "ds")])  # fmt: skip
    sample = read_manifest(ds)[0].id  # an MCAP of one sample is smaller than the disk
    runs["lead-export"] = (cli.export_main, [str(ds), str(disk / "x.mcap"), "--sample", sample])
    small_disk.read_only()  # a path that cannot be used: bad input
    for prog, (main, argv) in runs.items():
        assert main(argv) == 2, prog
        assert "Read-only file system" in one_line_error(capsys, prog.split()[0])


# --- signals (2: lead-record in tests/test_cli_record.py) -------------------------------------


def test_sigterm_ends_a_build_as_ctrl_c_does_and_it_resumes(tmp_path):
    from tests.dataset.test_kitti import make_kitti_tree

    root, _ = make_kitti_tree(tmp_path / "kitti", n_frames=30)
    clean = tmp_path / "clean"
    assert cli.build_dataset_main(["--kitti", str(root), "--out", str(clean)]) == 0
    out = tmp_path / "ds"
    code = "import sys, cli; sys.exit(cli.build_dataset_main(sys.argv[1:]))"
    argv = [sys.executable, "-c", code, "--kitti", str(root), "--out", str(out)]
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)  # fmt: skip
    manifest = out / "manifest.jsonl"
    try:
        while proc.poll() is None and not (
            manifest.is_file() and manifest.read_bytes().count(b"\n")
        ):
            time.sleep(0.002)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 130 and err == "lead-build-dataset: interrupted\n"
    assert not list(out.rglob(".*.tmp-*"))  # the writers removed their temporaries
    assert cli.build_dataset_main(["--kitti", str(root), "--out", str(out)]) == 0
    assert tree_hashes(out) == tree_hashes(clean)


# --- the one error path -----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("error", "code", "message"),
    [
        (OSError(28, "No space left on device", "/x/out.bin"), 1, "No space left on device: /x"),
        (OSError(30, "Read-only file system", "/ro"), 2, "Read-only file system: /ro"),
        (MemoryError("Unable to allocate 21.8 TiB"), 1, "out of memory (Unable to allocate"),
        (KeyError("models"), 1, "unexpected KeyError: 'models' (--verbose shows the traceback)"),
    ],
)
def test_failures_map_to_one_line_and_an_exit_code(error, code, message):
    got_code, got = cli._failure(error)
    assert got_code == code and got.startswith(message)


def test_library_warnings_stay_off_stderr_unless_verbose(capsys):
    """Around the one error line, or after a good run, stderr carries no library's warnings."""
    import warnings

    def body(args) -> int:
        warnings.warn("a library's RuntimeWarning", RuntimeWarning, stacklevel=1)
        return 0

    with warnings.catch_warnings(record=True) as shown:
        warnings.simplefilter("always")
        assert cli._run(body, cli._parser("lead-x", ""), []) == 0
    assert shown == [] and capsys.readouterr().err == ""
    with pytest.warns(RuntimeWarning, match="a library's RuntimeWarning"):
        assert cli._run(body, cli._parser("lead-x", ""), ["--verbose"]) == 0


def test_stderr_of_a_successful_eval_off_a_terminal_is_empty(ds, model_pt, capsys):
    assert cli.eval_main([str(model_pt), str(ds), "--json"]) == 0
    assert capsys.readouterr().err == ""  # no progress bar frames in a log file
