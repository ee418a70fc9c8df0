"""Camera: intrinsics, projection against OpenCV, undistortion, Bayer, frames folders."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import yaml

from rig import camera as cam
from rig import frames as fr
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


# --- intrinsics ---------------------------------------------------------------------------------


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


# --- projection ---------------------------------------------------------------------------------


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


# --- undistortion -------------------------------------------------------------------------------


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


# --- Bayer --------------------------------------------------------------------------------------


def _blocks(h: int, w: int, dtype, seed: int = 3, block: int = 8) -> np.ndarray:
    """An RGB image of flat colour blocks (distinct R, G, B per block)."""
    hi = np.iinfo(dtype).max
    rng = np.random.default_rng(seed)
    colours = rng.integers(0, hi, size=(h // block, w // block, 3), endpoint=True)
    return np.repeat(np.repeat(colours, block, 0), block, 1).astype(dtype)


def _block_interiors(h: int, w: int, block: int = 8) -> np.ndarray:
    idx = np.arange(max(h, w)) % block
    keep = (idx >= 2) & (idx < block - 2)
    return keep[:h, None] & keep[None, :w]


@pytest.mark.parametrize("pattern", ["RG", "BG", "GR", "GB"])
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_demosaic_restores_known_colours(pattern, dtype):
    rgb = _blocks(48, 64, dtype)
    raw = fr.mosaic(rgb, pattern)
    assert raw.shape == (48, 64) and raw.dtype == dtype
    layout = fr.BAYER_LAYOUTS[pattern]
    for k, colour in enumerate(layout):  # the top-left 2x2 holds the named colours
        i, j = divmod(k, 2)
        assert raw[i, j] == rgb[i, j, "RGB".index(colour)]
    out = fr.demosaic(raw, pattern)
    assert out.shape == rgb.shape and out.dtype == dtype
    mask = _block_interiors(48, 64)
    assert np.abs(out[mask].astype(np.int64) - rgb[mask]).max() <= 1
    for other in set(fr.BAYER_LAYOUTS) - {pattern}:  # any other pattern gets colours wrong
        wrong = fr.demosaic(raw, other)
        assert np.abs(wrong[mask].astype(np.int64) - rgb[mask]).max() > 10


def test_bayer_pattern_names():
    assert fr.bayer_pattern("rggb") == "RG" and fr.bayer_pattern("gb") == "GB"
    with pytest.raises(CameraError, match="unknown Bayer pattern 'XY'"):
        fr.bayer_pattern("XY")
    with pytest.raises(CameraError, match="single-channel"):
        fr.demosaic(np.zeros((4, 4, 3), np.uint8), "RG")
    with pytest.raises(CameraError, match="single-channel"):
        fr.demosaic(np.zeros((4, 4), np.float32), "RG")
    with pytest.raises(CameraError, match="expected an RGB image"):
        fr.mosaic(np.zeros((4, 4), np.uint8), "RG")


# --- frames folders -----------------------------------------------------------------------------

STAMPS = np.array([1_000_000_000, 1_033_333_333, 1_066_666_667], dtype=np.int64)


def _smooth_rgb(h: int, w: int, dtype=np.uint8, shift: int = 0) -> np.ndarray:
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    hi = np.iinfo(dtype).max
    chans = [0.1 + 0.8 * u / w, 0.1 + 0.8 * v / h, 0.5 + 0.4 * np.sin((u + v + 3 * shift) / 9.0)]
    return (np.stack(chans, axis=-1) * hi).round().astype(dtype)


def _check_folder(folder, expected, **kwargs):
    frames = fr.FrameFolder(folder, **kwargs)
    assert len(frames) == len(expected)
    assert np.array_equal(frames.timestamps_ns, STAMPS)
    assert [f.timestamp_ns for f in frames] == STAMPS.tolist()
    assert frames.frame(-1).timestamp_ns == STAMPS[-1]
    return [frames.load(i) for i in range(len(frames))]


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("grey", [False, True])
def test_png_round_trip(tmp_path, dtype, grey):
    images = [_smooth_rgb(30, 40, dtype, shift=k) for k in range(3)]
    if grey:
        images = [im[..., 1] for im in images]
    paths = fr.write_frames(tmp_path, images, STAMPS, fmt="png")
    assert [p.suffix for p in paths] == [".png"] * 3
    for got, want in zip(_check_folder(tmp_path, images, size=(40, 30)), images):
        assert got.dtype == dtype and np.array_equal(got, want)


@pytest.mark.parametrize("grey", [False, True])
def test_jpeg_round_trip_within_tolerance(tmp_path, grey):
    images = [_smooth_rgb(48, 64, shift=k) for k in range(3)]
    if grey:
        images = [im[..., 0] for im in images]
    fr.write_frames(tmp_path, images, STAMPS, fmt="jpg", jpeg_quality=95)
    for got, want in zip(_check_folder(tmp_path, images), images):
        assert got.shape == want.shape and got.dtype == np.uint8
        diff = np.abs(got.astype(int) - want)
        assert diff.mean() < 2.0 and diff.max() < 30


@pytest.mark.parametrize("pattern", ["RG", "BG", "GR", "GB"])
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("fmt", ["bayer-png", "raw"])
def test_bayer_round_trip(tmp_path, pattern, dtype, fmt):
    images = [_blocks(32, 48, dtype, seed=k) for k in range(3)]
    fr.write_frames(tmp_path, images, STAMPS, fmt=fmt, bayer=pattern)
    bits = 8 if dtype == np.uint8 else 16
    raw_shape = (48, 32, bits) if fmt == "raw" else None
    # Without demosaicing the stored mosaic comes back as is.
    plain = fr.FrameFolder(tmp_path, raw_shape=raw_shape)
    assert np.array_equal(plain.load(0), fr.mosaic(images[0], pattern))
    mask = _block_interiors(32, 48)
    loaded = _check_folder(tmp_path, images, bayer=pattern, raw_shape=raw_shape)
    for got, want in zip(loaded, images):
        assert got.shape == (32, 48, 3) and got.dtype == dtype
        assert np.abs(got[mask].astype(np.int64) - want[mask]).max() <= 1


def test_raw_with_fewer_significant_bits(tmp_path):
    mosaic = (_blocks(16, 16, np.uint16)[..., 0] >> 4).astype(np.uint16)  # 12-bit values
    fr.write_frames(tmp_path, [mosaic] * 3, STAMPS, fmt="raw", bayer=None)
    frames = fr.FrameFolder(tmp_path, raw_shape=fr.RawFormat(16, 16, 12))
    assert np.array_equal(frames.load(1), mosaic)
    frames = fr.FrameFolder(tmp_path, raw_shape=(16, 16, 10))
    with pytest.raises(CameraError, match="exceed the declared 10-bit depth"):
        frames.load(0)


def _write_csv(folder, text):
    (folder / "timestamps.csv").write_text(text)


def _valid_folder(tmp_path):
    fr.write_frames(tmp_path, [_smooth_rgb(8, 8)] * 3, STAMPS, fmt="png")
    return tmp_path


@pytest.mark.parametrize(
    ("csv_text", "message"),
    [
        ("name,stamp\nframe_000000.png,1\n", "expected header 'file,timestamp_ns'"),
        ("", "expected header 'file,timestamp_ns', found an empty file"),
        ("file,timestamp_ns\nframe_000000.png,1,2\n", "line 2: expected 2 fields, found 3"),
        ("file,timestamp_ns\nframe_000000.png,1.5e9\n", "line 2: expected an integer"),
        ("file,timestamp_ns\n../x.png,1\n", "expected a plain file name"),
        (
            "file,timestamp_ns\nframe_000000.png,5\nframe_000001.png,5\n",
            "duplicate timestamps: line 3 has 5 after 5",
        ),
        (
            "file,timestamp_ns\nframe_000000.png,9\n\nframe_000001.png,5\n",
            "unsorted timestamps: line 4 has 5 after 9",
        ),
        (
            "file,timestamp_ns\nframe_000000.png,1\nframe_000000.png,2\n",
            "'frame_000000.png' is listed more than once",
        ),
        ("file,timestamp_ns\nframe_000000.png,1\nnope.png,2\n", "are missing, first 'nope.png'"),
    ],
)
def test_bad_timestamps_csv(tmp_path, csv_text, message):
    folder = _valid_folder(tmp_path)
    _write_csv(folder, csv_text)
    with pytest.raises(CameraError, match=message):
        fr.FrameFolder(folder)


def test_bad_folders_and_images(tmp_path):
    with pytest.raises(CameraError, match="not a folder of camera frames"):
        fr.FrameFolder(tmp_path / "absent")
    with pytest.raises(CameraError, match=r"no timestamps.csv \(is this a frames folder\?\)"):
        fr.FrameFolder(tmp_path)
    folder = _valid_folder(tmp_path / "ok")
    with pytest.raises(CameraError, match="unknown Bayer pattern 'RB'"):
        fr.FrameFolder(folder, bayer="RB")
    with pytest.raises(CameraError, match="expected a 9x8 image, found 8x8"):
        fr.FrameFolder(folder, size=(9, 8)).load(0)
    with pytest.raises(CameraError, match="expected a single-channel Bayer mosaic, found 3"):
        fr.FrameFolder(folder, bayer="RG").load(0)
    with pytest.raises(IndexError, match="out of range"):
        fr.FrameFolder(folder).frame(3)
    (folder / "frame_000001.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    with pytest.raises(CameraError, match=r"frame_000001\.png: not a readable image"):
        fr.FrameFolder(folder).load(1)
    frames = fr.FrameFolder(folder)
    (folder / "frame_000002.png").unlink()
    with pytest.raises(CameraError, match=r"frame_000002\.png is missing"):
        frames.load(2)


def test_bad_raw_and_jpeg_inputs(tmp_path):
    fr.write_frames(tmp_path / "raw", [np.zeros((4, 6), np.uint16)] * 3, STAMPS, fmt="raw")
    with pytest.raises(CameraError, match=r"need raw_shape=\(width, height, bits\)"):
        fr.FrameFolder(tmp_path / "raw")
    with pytest.raises(CameraError, match="expected 60 bytes for a 6x5 16-bit raw frame, found 48"):
        fr.FrameFolder(tmp_path / "raw", raw_shape=(6, 5, 16)).load(0)
    with pytest.raises(CameraError, match=r"bits must be 8 or 10\.\.16"):
        fr.FrameFolder(tmp_path / "raw", raw_shape=(6, 4, 24))
    with pytest.raises(CameraError, match=r"expected \(width, height\[, bits\]\)"):
        fr.FrameFolder(tmp_path / "raw", raw_shape=(6,))
    fr.write_frames(tmp_path / "jpg", [np.zeros((4, 6), np.uint8)] * 3, STAMPS, fmt="jpg")
    with pytest.raises(CameraError, match="cannot be stored as lossy JPEG"):
        fr.FrameFolder(tmp_path / "jpg", bayer="GB").load(0)
    (tmp_path / "bmp").mkdir()
    (tmp_path / "bmp" / "a.bmp").write_bytes(b"BM")
    _write_csv(tmp_path / "bmp", "file,timestamp_ns\na.bmp,1\n")
    with pytest.raises(CameraError, match=r"unsupported image type '\.bmp'"):
        fr.FrameFolder(tmp_path / "bmp").load(0)


def test_writer_rejects_bad_input_and_leaves_nothing(tmp_path):
    good = _smooth_rgb(8, 8)
    cases = [
        ({"images": [good] * 3, "timestamps_ns": STAMPS[::-1]}, "must strictly increase"),
        ({"images": [good] * 3, "timestamps_ns": STAMPS * 1.0}, "integer timestamps_ns"),
        ({"images": [good] * 2, "timestamps_ns": STAMPS}, "2 images for 3 timestamps"),
        ({"images": [good] * 4, "timestamps_ns": STAMPS}, "more images than the 3 timestamps"),
        ({"images": [good, good.astype(float), good], "timestamps_ns": STAMPS}, "uint8 or uint16"),
        ({"images": [good, good[..., :2], good], "timestamps_ns": STAMPS}, r"\(H, W, 3\)"),
        (
            {"images": [good.astype(np.uint16)] * 3, "timestamps_ns": STAMPS, "fmt": "jpg"},
            "JPEG stores 8-bit",
        ),
        ({"images": [good] * 3, "timestamps_ns": STAMPS, "fmt": "bmp"}, "unknown format 'bmp'"),
        (
            {"images": [good] * 3, "timestamps_ns": STAMPS, "fmt": "raw", "bayer": None},
            "stores one channel",
        ),
        ({"images": [good] * 3, "timestamps_ns": STAMPS, "bayer": "XX"}, "unknown Bayer"),
    ]
    for k, (kwargs, message) in enumerate(cases):
        folder = tmp_path / f"case{k}"
        with pytest.raises(CameraError, match=message):
            fr.write_frames(folder, **kwargs)
        assert not folder.exists() or list(folder.iterdir()) == [], message


def test_writer_refuses_to_overwrite_unless_asked(tmp_path):
    fr.write_frames(tmp_path, [_smooth_rgb(8, 8)] * 3, STAMPS)
    with pytest.raises(CameraError, match=r"already holds timestamps\.csv"):
        fr.write_frames(tmp_path, [_smooth_rgb(8, 8)] * 3, STAMPS)
    new = [_smooth_rgb(8, 8, shift=5)] * 3
    fr.write_frames(tmp_path, new, STAMPS, overwrite=True)
    assert np.array_equal(fr.FrameFolder(tmp_path).load(0), new[0])
    with pytest.raises(CameraError, match="2 images for 3"):
        fr.write_frames(tmp_path, new[:2], STAMPS, overwrite=True)
    assert not (tmp_path / "timestamps.csv").exists()  # no stale index over half-new frames


def test_camera_frame_loads_lazily(tmp_path):
    images = [_smooth_rgb(8, 8, shift=k) for k in range(3)]
    fr.write_frames(tmp_path, images, STAMPS)
    frame = fr.FrameFolder(tmp_path).frame(1)
    assert frame.timestamp_ns == STAMPS[1] and frame.path.name == "frame_000001.png"
    assert np.array_equal(frame.image(), images[1])
    # Pixels are read on each image() call, not when the folder is opened.
    fr.write_frames(tmp_path / "other", images[::-1], STAMPS)
    (tmp_path / "other" / "frame_000000.png").replace(frame.path)
    assert np.array_equal(frame.image(), images[2])
