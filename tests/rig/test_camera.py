"""The camera model: intrinsics, projection and unprojection against OpenCV, undistortion."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import yaml

from rig import camera as cam
from rig.camera import CameraError, Intrinsics

DIST5 = (-0.28, 0.09, 0.0012, -0.0008, -0.015)
DIST8 = (-0.25, 0.07, 0.001, -0.002, 0.01, 0.05, -0.01, 0.002)


def _intrinsics(dist=DIST5) -> Intrinsics:
    return Intrinsics(640, 480, 520.0, 515.0, 322.4, 236.9, dist)


def _points_in_view(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    z = rng.uniform(1.0, 50.0, n)
    xy = rng.uniform([-0.6, -0.45], [0.6, 0.45], (n, 2)) * z[:, None]
    return np.c_[xy, z]


def test_intrinsics_K_fov_and_from_fov():
    intr = _intrinsics()
    assert np.array_equal(intr.K, [[520.0, 0, 322.4], [0, 515.0, 236.9], [0, 0, 1]])
    built = Intrinsics.from_fov(1920, 1080, 60.0, 36.0, dist=DIST5)
    assert built.fov_deg == pytest.approx((60.0, 36.0))
    assert (built.cx, built.cy) == (959.5, 539.5)
    assert built.dist == DIST5
    assert isinstance(built.width, int)


@pytest.mark.parametrize("factor", [0.5, 0.25, 2.0])
def test_scaled_matches_cv2_resize(factor):
    """A linear ramp in normalised x (y) is resampled exactly by resize; the scaled intrinsics
    must predict the resized values (this fails for the naive cx * factor)."""
    intr = Intrinsics(160, 120, 40.0, 45.0, 77.3, 61.8)
    v, u = np.mgrid[0 : intr.height, 0 : intr.width].astype(np.float64)
    ramp = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy], axis=-1).astype(np.float32)
    small = intr.scaled(factor)
    resized = cv2.resize(ramp, small.size, interpolation=cv2.INTER_LINEAR)
    v2, u2 = np.mgrid[0 : small.height, 0 : small.width].astype(np.float64)
    expected = np.stack([(u2 - small.cx) / small.fx, (v2 - small.cy) / small.fy], axis=-1)
    inner = (slice(2, -2), slice(2, -2))  # resize clamps at the border
    assert np.abs(resized[inner] - expected[inner]).max() < 1e-4
    assert small.dist == intr.dist


def test_scaled_keeps_a_centred_camera_centred_and_round_trips():
    intr = Intrinsics.from_fov(1280, 960, 50.0, 40.0)
    half = intr.scaled(0.5)
    assert (half.width, half.height) == (640, 480)
    assert (half.cx, half.cy) == (319.5, 239.5)
    assert half.fov_deg == pytest.approx(intr.fov_deg)
    back = half.scaled(2.0)
    assert back.cx == pytest.approx(intr.cx) and back.fx == pytest.approx(intr.fx)
    with pytest.raises(CameraError, match="positive"):
        intr.scaled(0.0)
    with pytest.raises(CameraError, match="empty image"):
        intr.scaled(1e-4)


def test_intrinsics_dict_and_yaml_round_trip():
    for dist in ((), DIST5[:4], DIST5, DIST8):
        intr = _intrinsics(dist)
        text = yaml.safe_dump(intr.to_dict())
        assert Intrinsics.from_dict(yaml.safe_load(text)) == intr
    with pytest.raises(CameraError, match=r"unknown keys \['fz'\]"):
        Intrinsics.from_dict({**_intrinsics().to_dict(), "fz": 1.0})
    d = _intrinsics().to_dict()
    del d["cy"]
    with pytest.raises(CameraError, match=r"missing keys \['cy'\]"):
        Intrinsics.from_dict(d)
    with pytest.raises(CameraError, match="expected a mapping"):
        Intrinsics.from_dict([1, 2])


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"width": 0}, "width must be a positive integer"),
        ({"height": 480.5}, "height must be a positive integer"),
        ({"width": True}, "width must be a positive integer"),
        ({"fx": -1.0}, "fx must be positive"),
        ({"fy": 0.0}, "fy must be positive"),
        ({"cx": float("nan")}, "cx must be finite"),
        ({"cy": "centre"}, "cy must be a number"),
        ({"dist": (0.1, 0.2, 0.3)}, "expected 0, 4, 5 or 8 distortion coefficients"),
        ({"dist": (0.1, float("inf"), 0, 0)}, "dist coefficient must be finite"),
        ({"dist": 0.1}, "dist must be a sequence"),
    ],
)
def test_intrinsics_validation(kwargs, message):
    base = {"width": 640, "height": 480, "fx": 500.0, "fy": 500.0, "cx": 320.0, "cy": 240.0}
    with pytest.raises(CameraError, match=message):
        Intrinsics(**{**base, **kwargs})


def test_from_fov_rejects_bad_angles():
    with pytest.raises(CameraError, match="hfov_deg must be in"):
        Intrinsics.from_fov(640, 480, 180.0, 40.0)


@pytest.mark.parametrize("dist", [(), DIST5[:4], DIST5, DIST8])
def test_project_matches_cv2_projectPoints(dist):
    intr = _intrinsics(dist)
    pts = _points_in_view(2000)
    out = cam.project(intr, pts)
    ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), intr.K, intr.dist_array)
    assert out.uv.dtype == np.float64 and out.uv.shape == (2000, 2)
    assert np.abs(out.uv - ref[:, 0]).max() < 1e-9
    assert np.array_equal(out.z, pts[:, 2]) and out.in_front.all()


def test_project_behind_camera_is_nan():
    intr = _intrinsics()
    pts = np.array([[0.1, 0.2, -3.0], [0.0, 0.0, 0.0], [0.1, 0.1, 2.0]])
    uv, z, in_front = cam.project(intr, pts)
    assert in_front.tolist() == [False, False, True]
    assert np.isnan(uv[:2]).all() and np.isfinite(uv[2]).all()
    assert z.tolist() == [-3.0, 0.0, 2.0]


def test_project_refuses_points_where_the_distortion_folds_back():
    intr = Intrinsics(640, 480, 400.0, 400.0, 319.5, 239.5, (-0.5, 0.0, 0.0, 0.0))
    # r_d = r (1 - 0.5 r^2) peaks at r = sqrt(2/3); a point at r = 1.6 lands back inside the image
    # with the raw polynomial even though it is 58 degrees off axis.
    far = np.array([[1.6, 0.0, 1.0]])
    ref, _ = cv2.projectPoints(far, np.zeros(3), np.zeros(3), intr.K, intr.dist_array)
    assert 0 <= ref[0, 0, 0] < intr.width  # the hazard is real
    assert intr.max_normalized_radius == pytest.approx(np.sqrt(2 / 3), rel=1e-3)
    uv, _, in_front = cam.project(intr, far)
    assert in_front[0] and np.isnan(uv).all()
    assert _intrinsics(()).max_normalized_radius == np.inf
    # A rational model whose denominator 1 - 2 r^2 vanishes at r = sqrt(1/2).
    pole = Intrinsics(640, 480, 400.0, 400.0, 319.5, 239.5, (0, 0, 0, 0, 0, -2.0, 0, 0))
    assert pole.max_normalized_radius == pytest.approx(np.sqrt(0.5), rel=1e-3)


def test_project_rejects_bad_shape():
    with pytest.raises(CameraError, match=r"expected points \(N, 3\)"):
        cam.project(_intrinsics(), np.zeros((3, 2)))


@pytest.mark.parametrize("dist", [(), DIST5, DIST8])
def test_unproject_inverts_project(dist):
    intr = _intrinsics(dist)
    rng = np.random.default_rng(1)
    uv = rng.uniform([-0.5, -0.5], [intr.width - 0.5, intr.height - 0.5], (3000, 2))
    xy = cam.unproject_pixels(intr, uv)
    back = cam.project(intr, np.c_[xy, np.ones(len(xy))]).uv
    assert np.abs(back - uv).max() < 1e-6
    pts = _points_in_view(500, seed=2)
    uv = cam.project(intr, pts).uv
    assert np.abs(cam.unproject_pixels(intr, uv) - pts[:, :2] / pts[:, 2:]).max() < 1e-9
    assert cam.unproject_pixels(intr, np.zeros((0, 2))).shape == (0, 2)


def test_pixel_rays_hit_their_pixels():
    intr = Intrinsics(64, 48, 50.0, 52.0, 31.2, 24.1, DIST5)
    rays = cam.pixel_rays(intr)
    assert rays.shape == (48, 64, 3) and np.all(rays[..., 2] == 1.0)
    uv = cam.project(intr, 7.5 * rays.reshape(-1, 3)).uv.reshape(48, 64, 2)
    v, u = np.mgrid[0:48, 0:64]
    assert np.abs(uv - np.stack([u, v], axis=-1)).max() < 1e-6
    unit = cam.pixel_rays(intr, unit=True)
    assert np.allclose(np.linalg.norm(unit, axis=-1), 1.0)
    assert np.allclose(unit / unit[..., 2:], rays)


def _pattern(xy: np.ndarray) -> np.ndarray:
    """A smooth grid-like pattern on normalised coordinates (period ~0.1)."""
    return (np.sin(60.0 * xy[..., 0]) * np.cos(55.0 * xy[..., 1])).astype(np.float32)


def test_undistort_image_of_a_synthetic_grid():
    intr = _intrinsics()
    v, u = np.mgrid[0 : intr.height, 0 : intr.width]
    uv = np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64)
    # The distorted image: each pixel sees the pattern at its undistorted normalised coordinate.
    distorted = _pattern(cam.unproject_pixels(intr, uv)).reshape(intr.height, intr.width)
    pin = cam.undistorted_intrinsics(intr)
    assert pin.dist == () and (pin.fx, pin.cx) == (intr.fx, intr.cx)
    ideal = _pattern(cam.unproject_pixels(pin, uv)).reshape(intr.height, intr.width)
    out = cam.undistort_image(distorted, intr)
    # Compare where the source pixel lies well inside the distorted image.
    src = cam.project(intr, np.c_[cam.unproject_pixels(pin, uv), np.ones(len(uv))]).uv
    inside = ((src > 2) & (src < [intr.width - 3, intr.height - 3])).all(axis=1)
    inside = inside.reshape(intr.height, intr.width)
    assert inside.mean() > 0.8
    err = np.abs(out - ideal)[inside]
    assert err.mean() < 0.01 and err.max() < 0.08
    # Without undistortion the two images differ a lot (the test can fail).
    assert np.abs(distorted - ideal)[inside].mean() > 0.2
    hits = cam._undistort_maps.cache_info().hits
    assert np.array_equal(cam.undistort_image(distorted, intr), out)
    assert cam._undistort_maps.cache_info().hits == hits + 1  # the remap tables are reused


def test_undistorted_intrinsics_alpha_and_errors():
    intr = _intrinsics()
    keep_all = cam.undistorted_intrinsics(intr, alpha=1.0)
    valid_only = cam.undistorted_intrinsics(intr, alpha=0.0)
    assert keep_all.dist == () and valid_only.dist == ()
    assert keep_all.fx < valid_only.fx  # barrel distortion: keeping every pixel zooms out
    with pytest.raises(CameraError, match=r"alpha must be in \[0, 1\]"):
        cam.undistorted_intrinsics(intr, alpha=2.0)
    with pytest.raises(CameraError, match="intrinsics are for 640x480"):
        cam.undistort_image(np.zeros((10, 10), np.uint8), intr)
    with pytest.raises(CameraError, match="no distortion"):
        cam.undistort_image(np.zeros((480, 640), np.uint8), intr, intr)
