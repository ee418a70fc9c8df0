"""Tests of dataset.store: depth TIFF / KITTI PNG round trips, the manifest (torn lines, lock,
validation), split files and the reader."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dataset import store
from dataset.store import (
    DatasetReader,
    IntrinsicsRecord,
    ManifestWriter,
    SampleRecord,
    SourceRecord,
    StoreError,
)
from rig.camera import Intrinsics
from rig.files import atomic_write, remove_stale_temporaries


def _depth(seed=0, shape=(40, 60), far=2500.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = rng.uniform(0.5, far, shape).astype(np.float32)
    d[rng.random(shape) < 0.3] = 0.0
    return d


def test_depth_tiff_is_lossless_to_2500_m(tmp_path):
    d = _depth()
    d[0, 0], d[0, 1] = 2500.0, np.nextafter(np.float32(2500.0), np.float32(0))
    path = store.write_depth(tmp_path / "d.tif", d)
    back = store.read_depth(path)
    assert back.dtype == np.float32 and back.shape == d.shape
    np.testing.assert_array_equal(back, d)  # bit for bit
    assert path.stat().st_size < d.nbytes  # compressed (30 % zeros)
    assert store.encode_depth_tiff(d) == store.encode_depth_tiff(d)  # deterministic bytes
    assert not list(tmp_path.glob(".*tmp*"))


@pytest.mark.parametrize(
    ("bad", "match"),
    [
        (np.full((4, 4), np.nan, np.float32), "finite"),
        (np.full((4, 4), -1.0, np.float32), ">= 0"),
        (np.zeros((4, 4, 2), np.float32), r"\(H, W\)"),
        (np.zeros((4, 4), np.uint16), "float"),
    ],
)
def test_depth_writer_refuses_bad_maps(tmp_path, bad, match):
    with pytest.raises(StoreError, match=match):
        store.write_depth(tmp_path / "d.tif", bad)
    assert not list(tmp_path.iterdir())  # no file, no temporary


def test_read_depth_failures(tmp_path):
    with pytest.raises(StoreError, match="no such depth file"):
        store.read_depth(tmp_path / "missing.tif")
    (tmp_path / "junk.tif").write_bytes(b"II*\x00garbage")
    with pytest.raises(StoreError, match="not a readable TIFF"):
        store.read_depth(tmp_path / "junk.tif")


@pytest.mark.parametrize(("value", "shown"), [(np.nan, "nan"), (np.inf, "inf"), (-2.0, "-2.0")])
def test_read_depth_refuses_values_that_are_not_finite_or_negative(tmp_path, value, shown):
    """Written by another tool (tifffile here): the reader checks what the writer would."""
    import tifffile

    d = _depth()
    d[3, 4:7] = value
    tifffile.imwrite(tmp_path / "d.tif", d)
    with pytest.raises(StoreError, match=rf"d\.tif: depths must be finite and >= 0 .* found 3 "
                       rf"bad value\(s\), e.g. {shown}"):  # fmt: skip
        store.read_depth(tmp_path / "d.tif")


def test_read_depth_checks_the_declared_size_before_decoding(tmp_path):
    import tifffile

    # 2^28 float32 pixels declared (1 GiB) in a deflated file of a few KB; and a stripped
    # uncompressed map cut short: both refused from the header alone.
    store.write_depth(tmp_path / "big.tif", _depth(shape=(16, 16)))
    with tifffile.TiffFile(tmp_path / "big.tif", mode="r+b") as tif:
        for name in ("ImageWidth", "ImageLength", "RowsPerStrip"):
            tif.pages.first.tags[name].overwrite(1 << 14)
    with pytest.raises(StoreError, match=r"declares 16384x16384 pixels, more than the"):
        store.read_depth(tmp_path / "big.tif")
    tifffile.imwrite(tmp_path / "cut.tif", _depth(shape=(400, 600)))
    data = (tmp_path / "cut.tif").read_bytes()
    (tmp_path / "cut.tif").write_bytes(data[:1000] + data[-2000:])  # the IFD at the end stays
    with pytest.raises(StoreError, match=r"cut\.tif: (the header declares|not a readable)"):
        store.read_depth(tmp_path / "cut.tif")


def test_kitti_png_export_round_trip_and_range(tmp_path):
    d = _depth(far=200.0)
    n = store.write_kitti_png(tmp_path / "d.png", d)
    back = store.read_kitti_png(tmp_path / "d.png")
    assert n == 0
    np.testing.assert_allclose(back, d, atol=0.5 / 256 + 1e-6)
    np.testing.assert_array_equal(back == 0, d == 0)
    raw = np.round(d.astype(np.float64) * 256).astype(np.uint16)
    np.testing.assert_array_equal(np.round(back * 256).astype(np.uint16), raw)
    far = d.copy()
    far[3, 3], far[4, 4] = 300.0, 2400.0
    with pytest.raises(StoreError, match="2 pixel"):
        store.write_kitti_png(tmp_path / "far.png", far)
    assert not (tmp_path / "far.png").exists()
    assert store.write_kitti_png(tmp_path / "far.png", far, clip=True) == 2
    clipped = store.read_kitti_png(tmp_path / "far.png")
    assert (
        clipped[3, 3] == 0
        and clipped[4, 4] == 0
        and clipped[5, 5] == pytest.approx(far[5, 5], abs=0.002)
    )


def _record(i: int, split="train", gt=True) -> SampleRecord:
    intr = Intrinsics.from_fov(60, 40, 40.0, 30.0)
    return SampleRecord(
        id=f"cap_{i:04d}",
        split=split,
        image=f"images/cap/{i:04d}.png",
        partial_depth=f"partial/cap_{i:04d}.tif",
        gt=f"gt/cap_{i:04d}.tif" if gt else None,
        prev_image=f"images/cap/{i - 1:04d}.png" if i > 0 else None,
        next_image=f"images/cap/{i + 1:04d}.png",
        intrinsics=IntrinsicsRecord.of(intr),
        source=SourceRecord(kind="lead", capture="cap", frame=f"{i:04d}", timestamp_ns=i * 100),
        travel_m=(0.25 * i if i > 0 else None, 0.5),
        quality={"partial_pixels": i},
    )


def _write_sample_files(ds, rec: SampleRecord, seed: int) -> None:
    rng = np.random.default_rng(seed)
    for rel in (rec.image, rec.prev_image, rec.next_image):
        if rel and not (ds / rel).exists():
            img = rng.integers(0, 256, (40, 60, 3), dtype=np.uint8)
            atomic_write(ds / rel, store.encode_png(img))
    store.write_depth(ds / rec.partial_depth, _depth(seed))
    if rec.gt:
        store.write_depth(ds / rec.gt, _depth(seed + 100))


def _dataset(tmp_path, n=4):
    ds = store.init_dataset(tmp_path / "ds")
    recs = [_record(i, split="test" if i % 2 else "train", gt=bool(i % 2)) for i in range(n)]
    with ManifestWriter(ds) as w:
        for k, r in enumerate(recs):
            _write_sample_files(ds, r, k)
            w.append(r)
    return ds, recs


def test_manifest_and_reader_round_trip(tmp_path):
    ds, recs = _dataset(tmp_path)
    assert store.read_manifest(ds) == recs
    reader = DatasetReader(ds)
    assert len(reader) == 4 and reader.ids == [r.id for r in recs]
    s = reader.sample(1)
    assert s.image.shape == (40, 60, 3) and s.image.dtype == np.uint8
    np.testing.assert_array_equal(s.partial_depth, _depth(1))
    np.testing.assert_array_equal(s.gt, _depth(101))
    assert s.prev_image is not None and s.next_image is not None
    np.testing.assert_allclose(s.K, recs[1].intrinsics.intrinsics().K)
    assert s.record == recs[1] and s.id == "cap_0001"
    assert reader.sample(0).gt is None and reader.sample(0).prev_image is None
    test = DatasetReader(ds, "test")
    assert [r.split for r in test.records] == ["test", "test"]
    assert len(DatasetReader(ds, ["train", "test"])) == 4
    with pytest.raises(IndexError):
        test.sample(2)
    with pytest.raises(StoreError, match="split"):
        DatasetReader(ds, "holdout")


def test_the_reader_stays_inside_the_dataset_and_names_an_unreadable_image(tmp_path):
    ds, recs = _dataset(tmp_path, n=2)
    outside = tmp_path / "secret.tif"
    store.write_depth(outside, _depth(7))
    (ds / recs[0].partial_depth).unlink()
    (ds / recs[0].partial_depth).symlink_to(outside)  # the manifest's path is lexically inside
    reader = DatasetReader(ds)
    with pytest.raises(StoreError, match=r"cap_0000\.tif: leads outside the dataset"):
        reader.sample(0)
    (ds / recs[1].image).write_bytes(b"")  # a 0-byte image: no OpenCV traceback
    with pytest.raises(StoreError, match=r"\.png: an empty file, not an image"):
        reader.sample(1)
    inside = ds / "partial" / "alias.tif"  # a link that stays inside is followed
    inside.symlink_to(ds / recs[1].partial_depth)
    np.testing.assert_array_equal(store.read_depth(reader.path("partial/alias.tif")), _depth(1))


def test_torn_last_line_is_ignored_and_cut_by_the_next_writer(tmp_path):
    ds, recs = _dataset(tmp_path, n=3)
    path = ds / store.MANIFEST_FILE
    whole = path.read_bytes()
    extra = (_record(9).model_dump_json() + "\n").encode()
    path.write_bytes(whole + extra[: len(extra) // 2])  # a writer killed mid-line
    assert [r.id for r in store.read_manifest(ds)] == [r.id for r in recs]
    with ManifestWriter(ds) as w:  # opening cuts the torn tail ...
        assert path.read_bytes() == whole
        w.append(_record(5))  # ... so the next line starts on a line of its own
    assert [r.id for r in store.read_manifest(ds)][-1] == "cap_0005"


def test_malformed_manifest_lines_are_errors(tmp_path):
    ds, _ = _dataset(tmp_path, n=2)
    path = ds / store.MANIFEST_FILE
    good = path.read_text()
    bad_split = json.loads(good.splitlines()[0])
    bad_split["split"] = "holdout"
    cases = {
        "not json\n": "line 3",
        json.dumps({**bad_split, "split": "holdout"}) + "\n": "split must be one of",
        json.dumps({**bad_split, "split": "train", "extra": 1}) + "\n": "extra",
        json.dumps({**bad_split, "split": "train", "image": "../x.png"})
        + "\n": "inside the dataset",
        json.dumps({**bad_split, "split": "train", "id": "a/b"}) + "\n": "sample id",
        json.dumps({**bad_split, "split": "train", "travel_m": [0.3, -0.1]})
        + "\n": "greater than or equal to 0",
        json.dumps({**bad_split, "split": "train", "travel_m": [0.3]}) + "\n": "travel_m",
    }
    for line, match in cases.items():
        path.write_text(good + line)
        with pytest.raises(StoreError, match=match):
            store.read_manifest(ds)


def test_a_second_writer_is_refused(tmp_path):
    ds, _ = _dataset(tmp_path, n=1)
    with ManifestWriter(ds), pytest.raises(StoreError, match="another build"):
        ManifestWriter(ds)


def test_rewrite_sorts_atomically_and_splits(tmp_path):
    ds, recs = _dataset(tmp_path, n=4)
    with ManifestWriter(ds) as w:
        w.rewrite(list(reversed(recs)))
        w.append(_record(7))
    assert [r.id for r in store.read_manifest(ds)] == [r.id for r in reversed(recs)] + ["cap_0007"]
    counts = store.write_splits(ds, recs)
    assert counts == {"train": 2, "val": 0, "test": 2}
    assert store.read_split(ds, "test") == ["cap_0001", "cap_0003"]
    assert store.read_split(ds, "val") == []
    with pytest.raises(StoreError, match="split must be"):
        store.read_split(ds, "nope")


def test_complete_records_and_stale_temporaries(tmp_path):
    ds, recs = _dataset(tmp_path, n=3)
    (ds / recs[2].partial_depth).unlink()
    assert [r.id for r in store.complete_records(ds, recs)] == ["cap_0000", "cap_0001"]
    (ds / "partial" / ".cap_0002.tif.tmp-123").write_bytes(b"half")
    assert remove_stale_temporaries(ds) == 1
    assert not list((ds / "partial").glob(".*"))


def test_dataset_header(tmp_path):
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "file.txt").write_text("x")
    with pytest.raises(StoreError, match="not a dataset folder"):
        store.init_dataset(tmp_path / "other")
    ds = store.init_dataset(tmp_path / "ds")
    assert store.init_dataset(ds) == ds  # reopening is fine
    (ds / store.HEADER_FILE).write_text('{"format": "lead-dataset", "version": 99}')
    with pytest.raises(StoreError, match="version 99"):
        DatasetReader(ds)


def test_export_kitti(tmp_path):
    ds, recs = _dataset(tmp_path, n=2)
    # far depths (2,500 m) do not fit: refused, or clipped to invalid
    with pytest.raises(StoreError, match="KITTI 16-bit PNG"):
        store.export_kitti(ds, tmp_path / "k")
    counts = store.export_kitti(ds, tmp_path / "k", clip=True)
    assert counts["samples"] == 2 and counts["maps"] == 3 and counts["clipped_pixels"] > 0
    back = store.read_kitti_png(tmp_path / "k" / "test" / "gt" / "cap_0001.png")
    src = store.read_depth(ds / recs[1].gt)
    near = (src > 0) & (src < 255)
    np.testing.assert_allclose(back[near], src[near], atol=0.5 / 256 + 1e-4)
    assert np.all(back[src >= 256] == 0)
