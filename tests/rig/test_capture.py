"""rig.yaml: the strict schema, load / save, path resolution, missing files, clear errors."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from rig.camera import Intrinsics
from rig.capture import (
    CaptureError,
    IntrinsicsSpec,
    RigSpec,
    dump_rig,
    load_rig,
    open_capture,
    parse_rig,
    save_rig,
)

EYE = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
NOMINAL = [[0, -1, 0, 0.1], [0, 0, -1, -0.05], [1, 0, 0, 0.02], [0, 0, 0, 1]]


def _doc() -> dict:
    """A complete rig.yaml as plain data, the way a user would type it (ints where they fit)."""
    return {
        "version": 1,
        "name": "test rig",
        "lidar": {"recording": "lidar/tele15.pcap", "alternates": ["lidar/tele15.lvx"]},
        "camera": {
            "frames": "camera",
            "intrinsics": {
                "width": 1536,
                "height": 1024,
                "fx": 2030.5,
                "fy": 2031,
                "cx": 767.5,
                "cy": 511.5,
                "dist": [-0.08, 0.01, 0, 0, 0],
            },
            "time_offset_ns": 3_000_000,
        },
        "T_cam_lidar": NOMINAL,
        "gnss": {"nmea": "gnss/nmea.log"},
        "stations": [
            {
                "name": "ScanPos001",
                "scan": "tls/ScanPos001.las",
                "window_ns": [1_700_000_000_000_000_000, 1_700_000_003_000_000_000],
                "T_lidar_tls_init": EYE,
            }
        ],
    }


def _text(doc: dict) -> str:
    return yaml.safe_dump(doc, sort_keys=False)


def _make_files(root, doc: dict) -> None:
    for rel in (doc["lidar"]["recording"], *doc["lidar"]["alternates"], doc["gnss"]["nmea"],
                *(s["scan"] for s in doc["stations"])):  # fmt: skip
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(b"x")
    (root / doc["camera"]["frames"]).mkdir(exist_ok=True)


def test_parse_accepts_a_typed_in_rig():
    spec = parse_rig(_text(_doc()))
    assert spec.camera.intrinsics.fy == 2031.0
    assert spec.stations[0].name == "ScanPos001"
    k = spec.camera.intrinsics.to_intrinsics()
    assert isinstance(k, Intrinsics) and k.dist == (-0.08, 0.01, 0.0, 0.0, 0.0)
    assert IntrinsicsSpec.from_intrinsics(k) == spec.camera.intrinsics


def test_save_load_roundtrip(tmp_path):
    spec = parse_rig(_text(_doc()))
    path = save_rig(spec, tmp_path)
    assert path == tmp_path / "rig.yaml"
    assert load_rig(tmp_path) == spec == load_rig(path)
    text = path.read_text()
    assert text.startswith("# Capture description") and "docs/capture-layout.md" in text
    assert "- [0.0, -1.0, 0.0, 0.1]" in text  # matrix rows on one line each
    assert not list(tmp_path.glob(".*"))  # no temporary file left


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.update(colour="red"), "colour: unknown key"),
        (lambda d: d["camera"].update(gain=2), "camera.gain: unknown key"),
        (lambda d: d["camera"]["intrinsics"].update(k1=0.1), "camera.intrinsics.k1: unknown key"),
        (lambda d: d["stations"][0].update(pose=EYE), r"stations.0.pose: unknown key"),
        (lambda d: d.pop("T_cam_lidar"), "T_cam_lidar: Field required"),
        (lambda d: d.update(version=2), "version: Input should be 1"),
        (
            lambda d: d["camera"]["intrinsics"].update(width="1536"),
            "width: Input should be a valid integer",
        ),
        (lambda d: d["camera"]["intrinsics"].update(fx=-1), "fx: Input should be greater than 0"),
        (
            lambda d: d["camera"]["intrinsics"].update(dist=[0.1, 0.2]),
            "dist must have 0, 4, 5 or 8",
        ),
        (
            lambda d: d["camera"].update(time_offset_ns=1.5),
            "time_offset_ns: Input should be a valid integer",
        ),
        (lambda d: d["camera"].update(bayer="RGB"), "bayer"),
        (lambda d: d["stations"][0].update(window_ns=[5, 3]), "start < end"),
        (
            lambda d: d["stations"][0].update(window_ns=[5]),
            "window_ns: List should have at least 2",
        ),
        (
            lambda d: d["stations"][0].update(name="scan pos/1"),
            "stations.0.name: String should match",
        ),
        (lambda d: d["stations"].append(dict(d["stations"][0])), "station names must be unique"),
        (
            lambda d: d.update(
                T_cam_lidar=[[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
            ),
            "not orthonormal",
        ),
        (lambda d: d.update(T_cam_lidar=EYE[:3]), "T_cam_lidar: List should have at least 4"),
        (
            lambda d: d["lidar"].update(recording=""),
            "lidar.recording: String should have at least 1",
        ),
    ],
)
def test_schema_errors_name_the_key(edit, message):
    doc = _doc()
    edit(doc)
    with pytest.raises(CaptureError, match=message):
        parse_rig(_text(doc), "my/rig.yaml")


def test_errors_name_the_file():
    with pytest.raises(CaptureError, match=r"^my/rig.yaml: .*colour: unknown key"):
        parse_rig(_text({**_doc(), "colour": 1}), "my/rig.yaml")


def test_bad_yaml_and_non_mappings(tmp_path):
    with pytest.raises(CaptureError, match="not valid YAML"):
        parse_rig("version: [1,\n")
    with pytest.raises(CaptureError, match="expected a mapping at the top, got list"):
        parse_rig("- 1\n- 2\n")
    with pytest.raises(CaptureError, match="no such file"):
        load_rig(tmp_path)
    (tmp_path / "rig.yaml").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(CaptureError, match="cannot be read"):
        load_rig(tmp_path)


def test_open_capture_resolves_paths_and_checks_files(tmp_path):
    doc = _doc()
    (tmp_path / "rig.yaml").write_text(_text(doc))
    with pytest.raises(CaptureError, match="5 missing file"):
        open_capture(tmp_path)
    _make_files(tmp_path, doc)
    cap = open_capture(tmp_path)
    assert cap.root == tmp_path
    assert cap.lidar_recording == tmp_path / "lidar" / "tele15.pcap"
    assert cap.camera_frames == tmp_path / "camera"
    assert cap.scan_path("ScanPos001") == tmp_path / "tls" / "ScanPos001.las"
    assert np.array_equal(cap.T_lidar_tls_init("ScanPos001"), np.eye(4))
    assert cap.T_cam_lidar.dtype == np.float64 and cap.T_cam_lidar[0, 3] == 0.1
    with pytest.raises(CaptureError, match="no station 'ScanPos009'"):
        cap.station("ScanPos009")
    (tmp_path / "tls" / "ScanPos001.las").unlink()
    with pytest.raises(CaptureError, match=r"stations\[ScanPos001\].scan: tls/ScanPos001.las"):
        open_capture(tmp_path)
    assert open_capture(tmp_path, check_files=False).station_names == ["ScanPos001"]


def test_absolute_paths_stay_absolute(tmp_path):
    doc = _doc()
    other = tmp_path / "elsewhere" / "scan.las"
    other.parent.mkdir()
    other.write_bytes(b"x")
    doc["stations"][0]["scan"] = str(other)
    (tmp_path / "cap").mkdir()
    (tmp_path / "cap" / "rig.yaml").write_text(_text(doc))
    cap = open_capture(tmp_path / "cap" / "rig.yaml", check_files=False)
    assert cap.scan_path("ScanPos001") == other


def test_dump_is_what_parse_reads():
    spec = RigSpec.model_validate(_doc())
    assert parse_rig(dump_rig(spec)) == spec
    with pytest.raises(Exception, match="frozen"):
        spec.version = 2
