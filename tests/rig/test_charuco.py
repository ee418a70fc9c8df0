"""ChArUco calibration on synthetic renders of a board seen by a known, distorted camera."""

from __future__ import annotations

import functools

import cv2
import numpy as np
import pytest

from rig import charuco
from rig import geometry as g
from rig.camera import CameraError, Intrinsics, project, unproject_pixels
from rig.charuco import CharucoBoardSpec

SPEC = CharucoBoardSpec(cols=9, rows=6, square_m=0.03, marker_m=0.022)
CAMERA = Intrinsics(640, 480, 620.0, 615.0, 318.2, 243.6, (-0.12, 0.05, 0.0005, -0.0005, 0.0))
PX, MARGIN, PAD = 60, 30, 120


def _render(spec: CharucoBoardSpec, intr: Intrinsics, T_cam_board, rng, board=None) -> np.ndarray:
    """Image (H, W) uint8 of the board at pose T_cam_board, through the distortion, with noise.

    The board is warped by the plane homography into a padded pinhole canvas, then each
    distorted pixel samples the canvas at its undistorted position."""
    board = charuco.board_image(spec, PX, MARGIN) if board is None else board
    s = spec.square_m / PX
    A = np.array([[s, 0, (0.5 - MARGIN) * s], [0, s, (0.5 - MARGIN) * s], [0, 0, 1]])
    K_pad = intr.K + np.array([[0, 0, PAD], [0, 0, PAD], [0, 0, 0]])
    H = K_pad @ np.c_[T_cam_board[:3, :2], T_cam_board[:3, 3]] @ A
    canvas_size = (intr.width + 2 * PAD, intr.height + 2 * PAD)
    canvas = cv2.warpPerspective(
        board, H, canvas_size, flags=cv2.INTER_LINEAR, borderValue=150
    ).astype(np.float32)
    maps = _distortion_maps(intr)
    img = cv2.remap(canvas, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR)
    img = cv2.GaussianBlur(img, (3, 3), 0.6) + rng.normal(0.0, 2.0, img.shape)
    return np.clip(img, 0, 255).round().astype(np.uint8)


@functools.lru_cache(maxsize=2)
def _distortion_maps(intr: Intrinsics) -> np.ndarray:
    """(H, W, 2) float32: where each distorted pixel looks in the padded pinhole canvas."""
    v, u = np.mgrid[0 : intr.height, 0 : intr.width]
    xy = unproject_pixels(intr, np.stack([u.ravel(), v.ravel()], 1).astype(np.float64))
    maps = (xy * [intr.fx, intr.fy] + [intr.cx + PAD, intr.cy + PAD]).astype(np.float32)
    return maps.reshape(intr.height, intr.width, 2)


def _pose(spec, rpy_deg, centre) -> np.ndarray:
    """T_cam_board with the board centre at `centre` (camera frame) and tilted by rpy."""
    R = g.rotation_from_rpy(*np.radians(rpy_deg))
    c_board = np.array([spec.cols * spec.square_m / 2, spec.rows * spec.square_m / 2, 0.0])
    return g.make_T(R, np.asarray(centre) - R @ c_board)


def _views(n: int = 12, seed: int = 0):
    rng = np.random.default_rng(seed)
    poses, images = [], []
    for _ in range(n):
        rpy = rng.uniform([-35, -35, -20], [35, 35, 20])
        centre = rng.uniform([-0.12, -0.09, 0.32], [0.12, 0.09, 0.5])
        poses.append(_pose(SPEC, rpy, centre))
        images.append(_render(SPEC, CAMERA, poses[-1], rng))
    return poses, images


@pytest.fixture(scope="module")
def views():
    return _views()


def test_calibration_recovers_the_camera(views):
    poses, images = views
    blank = np.full_like(images[0], 150)
    result = charuco.calibrate_intrinsics(SPEC, [*images, blank])
    got = result.intrinsics
    assert (got.width, got.height) == (640, 480)
    for name in ("fx", "fy", "cx", "cy"):
        assert getattr(got, name) == pytest.approx(getattr(CAMERA, name), abs=1.0), name
    assert result.rms_px < 0.5
    assert result.per_view_errors_px.shape == (len(result.views_used),)
    assert result.per_view_errors_px.max() < 1.0
    assert result.views_used == tuple(range(12))
    assert result.views_rejected == (12,)
    assert result.rejection_reasons == ("0 ChArUco corners found, need 8",)
    # The distortion is recovered well enough that the models agree within 2 px even at the
    # image corners, where the views saw few board corners.
    pixels = np.array([[5.0, 5.0], [630.0, 470.0], [320.0, 20.0]])
    pts = np.c_[unproject_pixels(CAMERA, pixels), np.ones(3)]
    assert np.abs(project(got, pts).uv - project(CAMERA, pts).uv).max() < 2.0
    for T_est, T_true in zip(result.T_cam_board, poses):
        assert g.translation_error_m(T_est, T_true) < 0.003
        assert g.rotation_angle_deg(T_est, T_true) < 0.3


def test_calibration_with_other_models_and_view_rejection(views):
    _, images = views
    four = charuco.calibrate_intrinsics(SPEC, images, n_dist=4)
    assert len(four.intrinsics.dist) == 4 and four.rms_px < 0.6
    eight = charuco.calibrate_intrinsics(SPEC, images, n_dist=8)
    assert len(eight.intrinsics.dist) == 8 and eight.rms_px <= four.rms_px + 0.05
    with pytest.raises(CameraError, match=r"0 usable views, need at least 1 \(image 0: RMS error"):
        charuco.calibrate_intrinsics(SPEC, images, max_view_error_px=0.0, min_views=1)


def test_max_view_error_drops_bad_views(views):
    _, images = views
    full = charuco.calibrate_intrinsics(SPEC, images)
    worst = int(np.argmax(full.per_view_errors_px))
    limit = float(np.sort(full.per_view_errors_px)[-2]) + 1e-9  # just under the worst view
    pruned = charuco.calibrate_intrinsics(SPEC, images, max_view_error_px=limit)
    assert worst in pruned.views_rejected and worst not in pruned.views_used
    assert len(pruned.views_used) == 11
    assert "RMS error" in pruned.rejection_reasons[pruned.views_rejected.index(worst)]


def test_too_few_views_is_an_error(views):
    _, images = views
    blank = np.full_like(images[0], 150)
    with pytest.raises(CameraError, match=r"3 usable views, need at least 5 \(image 3: 0 ChArUco"):
        charuco.calibrate_intrinsics(SPEC, [*images[:3], blank])
    with pytest.raises(CameraError, match="no images given"):
        charuco.calibrate_intrinsics(SPEC, [])
    with pytest.raises(CameraError, match="image 1 is 320x240, the first was 640x480"):
        charuco.calibrate_intrinsics(SPEC, [images[0], images[1][:240, :320]])
    with pytest.raises(CameraError, match="n_dist must be 4, 5 or 8"):
        charuco.calibrate_intrinsics(SPEC, images, n_dist=3)


def test_detect_finds_every_corner_of_a_frontal_view():
    rng = np.random.default_rng(1)
    img = _render(SPEC, CAMERA, _pose(SPEC, (0, 0, 0), (0, 0, 0.5)), rng)
    corners, ids = charuco.detect(SPEC, img)
    assert sorted(ids.tolist()) == list(range(SPEC.n_corners))
    assert corners.shape == (SPEC.n_corners, 2) and corners.dtype == np.float64
    # RGB and 16-bit inputs are accepted and give the same corners.
    rgb = np.repeat(img[..., None], 3, axis=2)
    assert np.allclose(charuco.detect(SPEC, rgb)[0], corners, atol=1e-3)
    wide = img.astype(np.uint16) * 16  # 12-bit data in a 16-bit container
    assert len(charuco.detect(SPEC, wide)[1]) == SPEC.n_corners
    empty_corners, empty_ids = charuco.detect(SPEC, np.zeros((100, 100), np.uint8))
    assert empty_corners.shape == (0, 2) and empty_ids.shape == (0,)
    with pytest.raises(CameraError, match="expected uint8 or uint16"):
        charuco.detect(SPEC, img.astype(np.float32))


def test_estimate_board_pose():
    rng = np.random.default_rng(2)
    T_true = _pose(SPEC, (20, -15, 5), (0.03, -0.02, 0.55))
    img = _render(SPEC, CAMERA, T_true, rng)
    T_est, rms = charuco.estimate_board_pose(SPEC, CAMERA, img)
    assert g.translation_error_m(T_est, T_true) < 0.002
    assert g.rotation_angle_deg(T_est, T_true) < 0.2
    assert rms < 0.5
    with pytest.raises(CameraError, match="0 ChArUco corners found"):
        charuco.estimate_board_pose(SPEC, CAMERA, np.zeros_like(img))


def test_legacy_layout_flag():
    legacy = CharucoBoardSpec(9, 6, 0.03, 0.022, legacy=True)
    rng = np.random.default_rng(3)
    pose = _pose(legacy, (0, 0, 0), (0, 0, 0.5))
    img = _render(legacy, CAMERA, pose, rng)
    assert len(charuco.detect(legacy, img)[1]) == legacy.n_corners
    assert len(charuco.detect(SPEC, img)[1]) == 0  # OpenCV's silent mismatch
    with pytest.raises(CameraError, match="needs legacy=True"):
        charuco.estimate_board_pose(SPEC, CAMERA, img)


def test_board_image_geometry():
    img = charuco.board_image(SPEC, 50, 20)
    assert img.shape == (6 * 50 + 40, 9 * 50 + 40) and img.dtype == np.uint8
    corners, ids = charuco.detect(SPEC, img)
    obj = SPEC.board().getChessboardCorners()[ids]
    # Documented mapping: board point (X, Y) sits at pixel margin - 0.5 + X / square * px.
    assert np.abs(corners - (20 - 0.5 + obj[:, :2] / SPEC.square_m * 50)).max() < 0.25
    assert charuco.board_image(SPEC, 40).shape == (6 * 40 + 40, 9 * 40 + 40)
    with pytest.raises(CameraError, match="at least 10 pixels"):
        charuco.board_image(SPEC, 5)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"cols": 1}, "at least 2x2"),
        ({"rows": 4.0}, "must be integers"),
        ({"marker_m": 0.03}, "expected 0 < marker_m < square_m"),
        ({"dictionary": "DICT_9X9_1"}, "unknown ArUco dictionary 'DICT_9X9_1'"),
        ({"dictionary": "CALIB_FIX_K3"}, "unknown ArUco dictionary"),
        (
            {"cols": 12, "rows": 12, "dictionary": "DICT_4X4_50"},
            "need 72 markers, DICT_4X4_50 has only 50",
        ),
    ],
)
def test_board_spec_validation(kwargs, message):
    base = {"cols": 9, "rows": 6, "square_m": 0.03, "marker_m": 0.022}
    with pytest.raises(CameraError, match=message):
        CharucoBoardSpec(**{**base, **kwargs})


def test_board_spec_dict_round_trip():
    assert CharucoBoardSpec.from_dict(SPEC.to_dict()) == SPEC
    assert (
        CharucoBoardSpec.from_dict(
            {"cols": 5, "rows": 7, "square_m": 0.04, "marker_m": 0.03}
        ).legacy
        is False
    )
    with pytest.raises(CameraError, match=r"unknown keys \['size'\]"):
        CharucoBoardSpec.from_dict({**SPEC.to_dict(), "size": 1})


def test_lead_intrinsics_command(tmp_path, views, capsys):
    import json

    import yaml

    from cli import intrinsics_main
    from rig.frames import write_frames

    _, images = views
    stamps = np.arange(len(images), dtype=np.int64) * 100_000_000
    rgb = [np.repeat(im[..., None], 3, axis=2) for im in images]
    write_frames(tmp_path / "frames", rgb, stamps, fmt="bayer-png", bayer="GR")
    board = ["--board", "9", "6", "0.03", "0.022"]
    out = tmp_path / "camera.yaml"
    argv = [str(tmp_path / "frames"), *board, "--bayer", "GR", "--out", str(out)]
    assert intrinsics_main(argv) == 0
    printed = json.loads(capsys.readouterr().out)
    saved = yaml.safe_load(out.read_text())
    assert saved == printed
    got = Intrinsics.from_dict(saved["intrinsics"])
    assert got.fx == pytest.approx(CAMERA.fx, abs=1.5) and got.cy == pytest.approx(
        CAMERA.cy, abs=1.5
    )
    assert saved["rms_px"] < 0.6 and saved["views_used"] == list(range(12))
    assert intrinsics_main([str(tmp_path / "frames"), *board, "--bayer", "GR", "--every", "4"]) == 2
    assert "3 usable views, need at least 5" in capsys.readouterr().err
    png = tmp_path / "board.png"
    assert intrinsics_main([*board, "--print-board", str(png), "--px-per-square", "40"]) == 0
    printed_board = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(printed_board, charuco.board_image(SPEC, 40))
    assert intrinsics_main([str(tmp_path / "absent"), *board]) == 2
    assert "not a folder of camera frames" in capsys.readouterr().err
