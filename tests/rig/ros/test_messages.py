"""Image messages to pixels: every raw encoding against its own layout, Bayer mosaics against
rig.frames.demosaic, compressed jpeg/png against OpenCV's encoder, and the size errors; and the
PointCloud2 field checks."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from rig.errors import CameraError, FormatError
from rig.frames import demosaic
from rig.ros.messages import cloud_records, compressed_pixels, image_msg, image_pixels

RNG = np.random.default_rng(0)
RGB = RNG.integers(0, 256, (5, 7, 3), dtype=np.uint8)
MONO16 = RNG.integers(0, 65536, (5, 7), dtype=np.uint16)


def _image(enc: str, pixels: np.ndarray, bigendian: bool = False, pad: int = 0) -> dict:
    h, w = pixels.shape[:2]
    rows = pixels.astype(pixels.dtype.newbyteorder(">" if bigendian else "<")).reshape(h, -1)
    rows = rows.view(np.uint8).reshape(h, -1)
    rows = np.hstack([rows, np.zeros((h, pad), np.uint8)])
    return {"height": h, "width": w, "encoding": enc, "is_bigendian": int(bigendian),
            "step": rows.shape[1], "data": rows.reshape(-1)}  # fmt: skip


@pytest.mark.parametrize("pad", [0, 3])
def test_raw_encodings(pad):
    assert np.array_equal(image_pixels(_image("rgb8", RGB, pad=pad)), RGB)
    assert np.array_equal(image_pixels(_image("bgr8", RGB[:, :, ::-1], pad=pad)), RGB)
    rgba = np.dstack([RGB, np.full(RGB.shape[:2], 9, np.uint8)])
    assert np.array_equal(image_pixels(_image("rgba8", rgba, pad=pad)), RGB)
    assert np.array_equal(image_pixels(_image("bgra8", rgba[:, :, [2, 1, 0, 3]], pad=pad)), RGB)
    assert np.array_equal(image_pixels(_image("mono8", RGB[:, :, 0], pad=pad)), RGB[:, :, 0])
    for big in (False, True):
        assert np.array_equal(image_pixels(_image("mono16", MONO16, big, pad)), MONO16)


@pytest.mark.parametrize(("enc", "pattern"), [("bayer_rggb", "RG"), ("bayer_bggr", "BG"),
                                              ("bayer_gbrg", "GB"), ("bayer_grbg", "GR")])  # fmt: skip
def test_bayer_encodings(enc, pattern):
    mosaic8 = RGB[:, :, 1].copy()
    assert np.array_equal(image_pixels(_image(enc + "8", mosaic8)), demosaic(mosaic8, pattern))
    assert np.array_equal(image_pixels(_image(enc + "16", MONO16)), demosaic(MONO16, pattern))
    # a mosaic published as mono8: rig.yaml's camera.bayer says its pattern
    assert np.array_equal(
        image_pixels(_image("mono8", mosaic8), pattern), demosaic(mosaic8, pattern)
    )
    with pytest.raises(CameraError, match=r"camera\.bayer says"):
        image_pixels(_image(enc + "8", mosaic8), "RG" if pattern != "RG" else "BG")
    # what the writer makes of a mosaic comes back the same
    msg = image_msg(5, mosaic8, True, pattern)
    assert msg["encoding"] == enc + "8"
    assert np.array_equal(image_pixels(msg), demosaic(mosaic8, pattern))


def test_sizes_that_disagree_with_the_encoding():
    good = _image("rgb8", RGB)
    with pytest.raises(CameraError, match="needs rows of 21 bytes"):
        image_pixels({**good, "step": 20})
    with pytest.raises(CameraError, match="the message holds 104"):
        image_pixels({**good, "data": good["data"][:-1]})
    with pytest.raises(CameraError, match="unsupported encoding '32FC1'"):
        image_pixels({**good, "encoding": "32FC1"})


def test_compressed_images():
    for ext, fmt in ((".png", "png"), (".jpg", "jpeg"), (".png", "rgb8; png compressed bgr8")):
        ok, buf = cv2.imencode(ext, RGB[:, :, ::-1])
        assert ok
        got = compressed_pixels({"format": fmt, "data": buf.reshape(-1)})
        want = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)[:, :, ::-1]
        assert np.array_equal(got, want)
    mosaic = RGB[:, :, 1].copy()
    ok, buf = cv2.imencode(".png", mosaic)
    got = compressed_pixels({"format": "bayer_grbg8; png compressed ", "data": buf.reshape(-1)})
    assert np.array_equal(got, demosaic(mosaic, "GR"))
    with pytest.raises(CameraError, match="not a readable image"):
        compressed_pixels({"format": "png", "data": buf.reshape(-1)[:20]})
    with pytest.raises(CameraError, match="unsupported CompressedImage format"):
        compressed_pixels({"format": "16UC1; compressedDepth", "data": buf.reshape(-1)})


def test_pointcloud2_fields_that_do_not_fit():
    field = {"name": "x", "offset": 0, "datatype": 7, "count": 1}
    cloud = {"height": 1, "width": 2, "point_step": 4, "row_step": 8, "is_bigendian": False,
             "fields": [field], "data": np.zeros(8, np.uint8)}  # fmt: skip
    assert len(cloud_records(cloud)) == 2
    with pytest.raises(FormatError, match="runs past the 4-byte point_step"):
        cloud_records({**cloud, "fields": [{**field, "offset": 2}]})
    with pytest.raises(FormatError, match="needs 8 data bytes, holds 7"):
        cloud_records({**cloud, "data": np.zeros(7, np.uint8)})
    with pytest.raises(FormatError, match="unknown datatype 9"):
        cloud_records({**cloud, "fields": [{**field, "datatype": 9}]})
    with pytest.raises(FormatError, match="row_step 4 is less than"):
        cloud_records({**cloud, "row_step": 4})
