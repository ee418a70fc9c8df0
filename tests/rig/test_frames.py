"""Camera frames on disk: Bayer demosaicing, image round trips, frames folders and their errors."""

from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np
import pytest

from rig import frames as fr
from rig.errors import CameraError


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
        ("file,timestamp_ns\nframe_000000.png,9223372036854775808\n", "does not fit 64 bits"),
        ("file,timestamp_ns\nframe_000000.png,-99999999999999999999\n", "does not fit 64 bits"),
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


def _png_header(width: int, height: int, body: bytes = b"") -> bytes:
    """A PNG's signature and IHDR (8-bit RGB) declaring width x height, then `body`."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = struct.pack(">I", 13) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    return b"\x89PNG\r\n\x1a\n" + chunk + body


@pytest.mark.parametrize("fmt", [".png", ".jpg", ".tif"])
def test_the_declared_size_is_read_from_the_header(fmt):
    img = _smooth_rgb(30, 40)
    ok, buf = cv2.imencode(fmt, img)
    assert ok
    assert fr.declared_image(buf.tobytes())[:2] == (40, 30)


def test_empty_truncated_and_oversized_images_are_refused_before_decoding(tmp_path):
    """No OpenCV error escapes, and no pixel is allocated for a size the file cannot hold."""
    cases = {
        "empty.png": (b"", "an empty file, not an image"),
        "cut.png": (_png_header(8, 8), "not a readable image"),
        "wide.png": (_png_header(20000, 20000), r"declares 20000x20000 pixels, more than the"),
        "dense.png": (_png_header(10000, 10000, bytes(1000)), r"more than its 1,033 bytes"),
        "noise.jpg": (b"\xff\xd8" + bytes(64), "not a readable image"),
    }
    for name, (data, message) in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(CameraError, match=message):
            fr.read_image(tmp_path / name)
    fr.write_frames(tmp_path / "ok", [_smooth_rgb(8, 12)], STAMPS[:1], fmt="png")
    with pytest.raises(CameraError, match="expected a 9x9 image, found 12x8"):
        fr.read_image(tmp_path / "ok" / "frame_000000.png", size=(9, 9))


def test_check_size_compares_the_first_frame_with_the_intrinsics(tmp_path):
    frames = fr.FrameFolder(_valid_folder(tmp_path))
    frames.check_size((8, 8), "the intrinsics are for")
    with pytest.raises(CameraError, match=r"frames are 8x8 pixels \(frame_000000\.png\), the "
                       r"intrinsics are for 40000x30000"):  # fmt: skip
        frames.check_size((40000, 30000), "the intrinsics are for")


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
