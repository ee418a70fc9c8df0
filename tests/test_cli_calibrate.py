"""lead-calibrate end to end on a simulated capture: exit codes, --json, --dump-config/--config,
and the bad inputs (corrupt scan, a scan of somewhere else, bad config) that must leave the
capture untouched or carry a clear verdict."""

from __future__ import annotations

import json
import subprocess
import sys

import laspy
import numpy as np
import pytest
import yaml

from cli import calibrate_main
from dataset.calibration import calibration_file as cf
from rig.geometry import rotation_angle_deg, translation_error_m
from rig.sim import load_truth
from tests.dataset.calibration.sim_fixture import calib_capture, fresh_copy


@pytest.fixture(scope="module")
def original(tmp_path_factory):
    return calib_capture(tmp_path_factory)


@pytest.fixture
def capture(original, tmp_path):
    return fresh_copy(original, tmp_path / "capture")


def _untouched(folder) -> bool:
    return not (folder / "calibration.yaml").exists() and not (folder / "qa").exists()


def test_help_is_instant_and_lists_the_flags():
    out = subprocess.run(
        [sys.executable, "-c", "import sys, cli; sys.exit(cli.calibrate_main(['--help']))"],
        capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    assert out.returncode == 0
    for flag in ("--json", "--config", "--dump-config", "--station", "--refine-extrinsic"):
        assert flag in out.stdout
    assert "open3d" not in subprocess.run(
        [sys.executable, "-c", "import sys, cli; cli.calibrate_main; print(sorted(sys.modules))"],
        capture_output=True, text=True, timeout=30,
    ).stdout  # fmt: skip


def test_calibrates_the_simulated_capture(capture, capsys):
    assert calibrate_main([str(capture), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    truth = load_truth(capture)
    assert report["accepted"] == 2 and report["rejected"] == 0
    for st in report["stations"]:
        T_true = np.array(truth.station(st["name"]).T_lidar_tls)
        T = np.array(st["T_lidar_tls"])
        assert rotation_angle_deg(T, T_true) < 0.01 and translation_error_m(T, T_true) < 0.005
    doc = cf.load(capture)
    assert all(e.verdict == "accepted" for e in doc.stations.values())
    assert doc.stations["ScanPos001"].scan == "tls/ScanPos001.las"
    assert len(list((capture / "qa").glob("*.png"))) == 4


def test_the_verdict_table_fits_80_columns(capture, capsys):
    assert calibrate_main([str(capture), "--station", "ScanPos001", "--no-refine-extrinsic"]) == 0
    out = capsys.readouterr().out
    assert max(len(line) for line in out.splitlines() if "│" in line) <= 80
    row = next(line for line in out.splitlines() if "ScanPos001" in line and "│" in line)
    # the whole verdict and both bounds, none cut short
    cells = [c.strip() for c in row.split("│")[1:-1]]
    assert cells[:3] == ["ScanPos001", "accepted", "initial"]
    assert float(cells[5]) > 0 and float(cells[6]) > 0


def test_dump_config_round_trips_through_config(capture, tmp_path, capsys):
    assert calibrate_main(["--dump-config"]) == 0
    text = capsys.readouterr().out
    data = yaml.safe_load(text)
    assert data["registration"]["global"]["seeds"] == [0, 1, 2]
    data["qa"]["enabled"] = False
    (tmp_path / "cfg.yaml").write_text(yaml.safe_dump(data))
    assert calibrate_main([str(capture), "--config", str(tmp_path / "cfg.yaml"), "--station",
                           "ScanPos001", "--json"]) == 0  # fmt: skip
    assert [s["name"] for s in json.loads(capsys.readouterr().out)["stations"]] == ["ScanPos001"]
    assert not (capture / "qa").exists()
    assert cf.load(capture).config["qa"]["enabled"] is False


def test_bad_config_is_a_one_line_error(capture, tmp_path, capsys):
    (tmp_path / "bad.yaml").write_text("registration:\n  stagez: []\n")
    assert calibrate_main([str(capture), "--config", str(tmp_path / "bad.yaml")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "registration.stagez: unknown key" in err
    (tmp_path / "broken.yaml").write_text("qa: [\n")
    assert calibrate_main([str(capture), "--config", str(tmp_path / "broken.yaml")]) == 2
    assert "not valid YAML" in capsys.readouterr().err
    assert _untouched(capture)


def test_corrupt_scan_is_an_error_and_writes_nothing(capture, capsys):
    scan = capture / "tls" / "ScanPos002.las"
    data = scan.read_bytes()
    scan.unlink()  # hard-linked: replace, never edit in place
    scan.write_bytes(data[: len(data) // 2])
    assert calibrate_main([str(capture)]) == 2
    err = capsys.readouterr().err.strip()
    # the point records are counted against the header before any is read
    assert err.count("\n") == 0 and "ScanPos002.las: header announces 543,942 points" in err
    assert _untouched(capture)


def test_scan_of_somewhere_else_is_rejected(capture, capsys):
    scan = capture / "tls" / "ScanPos002.las"
    las = laspy.read(scan)
    las.x = las.x + 500.0  # the same street, half a kilometre away: no overlap with the sweeps
    scan.unlink()
    las.write(scan)
    assert calibrate_main([str(capture), "--station", "ScanPos002", "--json"]) == 1
    st = json.loads(capsys.readouterr().out)["stations"][0]
    assert st["verdict"] == "rejected" and st["reason"].startswith("no overlap")
    entry = cf.load(capture).stations["ScanPos002"]
    assert entry.verdict == "rejected" and entry.T_lidar_tls is None


def test_unknown_station_and_missing_capture(capture, tmp_path, capsys):
    assert calibrate_main([str(capture), "--station", "ScanPos009"]) == 2
    assert "no station 'ScanPos009'" in capsys.readouterr().err
    assert calibrate_main([str(tmp_path / "nowhere")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert calibrate_main([]) == 2
    assert "a CAPTURE folder is required" in capsys.readouterr().err
    assert _untouched(capture)


def test_refine_extrinsic_fixes_a_rough_extrinsic(capture, capsys):
    from rig.capture import load_rig, save_rig
    from rig.geometry import make_T, rotation_from_axis_angle

    truth = load_truth(capture)
    T_true = np.array(truth.T_cam_lidar)
    rough = make_T(rotation_from_axis_angle(np.radians([0.0, 1.5, 0.0]))) @ T_true
    spec = load_rig(capture)
    (capture / "rig.yaml").unlink()
    save_rig(spec.model_copy(update={"T_cam_lidar": rough.tolist()}), capture)
    assert calibrate_main([str(capture), "--refine-extrinsic", "--json"]) == 0
    refinement = json.loads(capsys.readouterr().out)["extrinsic_refinement"]
    assert refinement["applied"] and refinement["delta_rotation_deg"] > 1.0
    doc = cf.load(capture)
    assert doc.extrinsic_refinement.applied
    np.testing.assert_array_equal(doc.extrinsic_refinement.T_cam_lidar_before, rough)
    assert rotation_angle_deg(np.array(doc.T_cam_lidar), T_true) < 0.5


def _flatten_to_a_wall(capture, x_mm: int = 15_000) -> None:
    """Rewrite the capture's Tele-15 pcap so that every point lies on one wall facing the
    sensor (x = x_mm in the lidar frame; y, z kept inside the 15 degree cone), timestamps and
    everything else unchanged, and replace ScanPos001's scan by the same wall (tls frame)."""
    from rig.recording import PcapReader, PcapWriter

    rng = np.random.default_rng(3)
    pcap = capture / "lidar" / "tele15.pcap"
    with PcapWriter(capture / "lidar" / "wall.pcap") as writer:
        for chunk in PcapReader(pcap).datagram_chunks():
            buf = chunk.buf.copy()
            points = chunk.offsets[buf[chunk.offsets + 9] == 2]  # data type 2: 96 x 14 bytes
            starts = (points[:, None] + 18 + 14 * np.arange(96)[None]).ravel()
            yz = rng.uniform(-0.12, 0.12, (len(starts), 2)) * x_mm
            xyz = np.column_stack([np.full(len(starts), x_mm), yz]).astype("<i4")
            buf[starts[:, None] + np.arange(12)[None]] = xyz.view(np.uint8).reshape(-1, 12)
            writer.write_datagrams(buf, chunk.offsets, chunk.lengths, chunk.capture_ns)
    pcap.unlink()
    (capture / "lidar" / "wall.pcap").rename(pcap)
    T_tls_lidar = np.linalg.inv(np.array(load_truth(capture).station("ScanPos001").T_lidar_tls))
    y, z = np.meshgrid(np.linspace(-8, 8, 400), np.linspace(-4, 4, 200))
    wall = np.column_stack([np.full(y.size, x_mm / 1000), y.ravel(), z.ravel(), np.ones(y.size)])
    xyz = (wall @ T_tls_lidar.T)[:, :3]
    scan = capture / "tls" / "ScanPos001.las"
    las = laspy.read(scan)
    header = laspy.LasHeader(point_format=las.header.point_format, version=las.header.version)
    header.scales, header.offsets = [0.001] * 3, np.floor(xyz.min(axis=0))
    out = laspy.LasData(header)
    out.x, out.y, out.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    scan.unlink()
    out.write(scan)


def test_flat_wall_scene_is_rejected_as_degenerate(capture, capsys):
    _flatten_to_a_wall(capture)
    assert calibrate_main([str(capture), "--station", "ScanPos001", "--json"]) == 1
    st = json.loads(capsys.readouterr().out)["stations"][0]
    assert st["verdict"] == "rejected" and st["reason"].startswith("degenerate geometry")
    entry = cf.load(capture).stations["ScanPos001"]
    assert entry.verdict == "rejected" and entry.T_lidar_tls is None
