"""The SDK-1 packet codec (rig.livox): every data type against bytes laid out from the format
table, the encoders, timestamps, the status word, and every bad-packet case."""

from __future__ import annotations

import numpy as np
import pytest

from rig import livox, timebase
from rig.errors import PacketError
from tests.conftest import (
    DATA_TYPE_LAYOUT,
    PTP_T0,
    TELE15_STATUS,
    gps_ns,
    gps_stamp,
    header,
    imu_packets,
    make_packets,
    payload_size,
    real_datagrams,
    requires_real_capture,
)

POINT_TYPES = [0, 1, 2, 3, 4, 5, 7, 8]


def decode_rows(rows: np.ndarray, **kw) -> livox.PacketBatch:
    n, size = rows.shape
    return livox.decode_datagrams(rows.reshape(-1), np.arange(n) * size, np.full(n, size), **kw)


def test_payload_sizes_match_the_format_table():
    for dt, (samples, returns, size) in DATA_TYPE_LAYOUT.items():
        info = livox.DATA_TYPES[dt]
        assert (info.samples, info.returns, info.sample_size) == (samples, returns, size)
        assert info.payload_size == payload_size(dt) == livox.PAYLOAD_SIZE_BY_TYPE[dt]
    assert [payload_size(dt) for dt in range(9)] == [1318, 918, 1362, 978, 1362, 786, 42, 1278, 678]


@pytest.mark.parametrize("data_type", POINT_TYPES)
def test_every_point_type_decodes_to_the_laid_out_values(data_type):
    pk = make_packets(data_type, 4, seed=data_type)
    batch = decode_rows(pk.rows)
    pts = batch.points
    assert len(pts) == len(pk.xyz)
    np.testing.assert_array_equal(pts.valid, pk.valid)
    # float32 metres: Cartesian mm are exact to float32 rounding; spherical float32 trigonometry
    # is good to ~0.15 mm at 500 m, below the data's 1 mm resolution.
    atol = 5e-4 if data_type in (1, 3, 5, 8) else 2e-5
    np.testing.assert_allclose(pts.xyz[pk.valid], pk.xyz[pk.valid], rtol=2e-6, atol=atol)
    assert not pts.xyz[~pk.valid].any()
    np.testing.assert_array_equal(pts.reflectivity, pk.reflectivity)
    np.testing.assert_array_equal(pts.tag, pk.tag)
    np.testing.assert_array_equal(pts.return_index, pk.return_index)
    np.testing.assert_array_equal(pts.timestamp_ns, pk.timestamp_ns)
    assert pts.xyz.dtype == np.float32 and pts.timestamp_ns.dtype == np.int64
    rec = batch.packets
    assert (rec["data_type"] == data_type).all() and (rec["status"] == TELE15_STATUS).all()
    np.testing.assert_array_equal(rec["timestamp_ns"], pk.stamps_ns)
    np.testing.assert_array_equal(rec["offset"], np.arange(4) * payload_size(data_type))
    assert batch.bad == {} and len(batch.imu) == 0


@pytest.mark.parametrize("data_type", [1, 3, 5, 8])
def test_spherical_conversion_follows_the_driver_formula(data_type):
    # One sample at depth 10 m, zenith 90 deg, azimuth 0 -> (10, 0, 0); zenith 45, azimuth 90
    # -> (0, 7.071, 7.071); zenith 0 -> straight up.
    samples, returns, _ = DATA_TYPE_LAYOUT[data_type]
    cases = [(10_000, 9000, 0, (10, 0, 0)), (10_000, 4500, 9000, (0, 7.0710678, 7.0710678)),
             (2_500, 0, 12345, (0, 0, 2.5)), (1_000, 18000, 0, (0, 0, -1))]  # fmt: skip
    for depth, theta, phi, expected in cases:
        depth_m = np.full(samples * returns, depth / 1000)
        theta_deg = np.full(samples, theta / 100)
        phi_deg = np.full(samples, phi / 100)
        refl = np.full(samples * returns, 7)
        s = livox.spherical_samples(data_type, depth_m, theta_deg, phi_deg, refl)
        rows = livox.encode_packets(data_type, s, np.array([PTP_T0], np.uint64))
        pts = decode_rows(rows).points
        np.testing.assert_allclose(pts.xyz, np.tile(expected, (len(pts), 1)), atol=2e-6 * depth)


@pytest.mark.parametrize("data_type", [4, 5, 7, 8])
def test_multi_return_samples_share_their_time_and_count_their_returns(data_type):
    pk = make_packets(data_type, 2, seed=3, zero_fraction=0)
    pts = decode_rows(pk.rows).points
    samples, returns, _ = DATA_TYPE_LAYOUT[data_type]
    ri = pts.return_index.reshape(2, samples, returns)
    assert (ri == np.arange(returns)).all()
    t = pts.timestamp_ns.reshape(2, samples, returns)
    assert (t == t[..., :1]).all()
    assert (np.diff(t[0, :, 0]) == 4160).all()


def test_point_interval_override_and_defaults():
    pk = make_packets(0, 2, seed=1)
    t = decode_rows(pk.rows).points.timestamp_ns.reshape(2, 100)
    assert (np.diff(t, axis=1) == 10_000).all()  # Mid-40: 10 us
    t = decode_rows(pk.rows, point_interval_ns=7).points.timestamp_ns.reshape(2, 100)
    assert (np.diff(t, axis=1) == 7).all()
    assert (t[:, 0] == pk.stamps_ns).all()


def test_cartesian_encoder_round_trip():
    rng = np.random.default_rng(5)
    for dt in (0, 2, 4, 7):
        per = livox.DATA_TYPES[dt].points_per_packet
        xyz = np.round(rng.uniform(-200, 200, (3 * per, 3)), 3)
        refl = rng.integers(0, 256, 3 * per)
        tag = rng.integers(0, 64, 3 * per)
        rows = livox.encode_packets(
            dt, livox.cartesian_samples(dt, xyz, refl, tag), np.arange(3, dtype=np.uint64)
        )
        pts = decode_rows(rows).points
        np.testing.assert_allclose(pts.xyz, xyz, atol=1e-5 * 200)
        np.testing.assert_array_equal(pts.reflectivity, refl)
        np.testing.assert_array_equal(pts.tag, tag if dt != 0 else 0)


def test_encoders_reject_wrong_shapes():
    with pytest.raises(PacketError, match="packs 96 points a packet, got 95"):
        livox.cartesian_samples(2, np.zeros((95, 3)), np.zeros(95))
    with pytest.raises(PacketError, match="not a Cartesian"):
        livox.cartesian_samples(3, np.zeros((96, 3)), np.zeros(96))
    with pytest.raises(PacketError, match="not a spherical"):
        livox.spherical_samples(2, np.zeros(96), np.zeros(96), np.zeros(96), np.zeros(96))
    with pytest.raises(PacketError, match=r"needs samples of shape \(2, 96\)"):
        livox.encode_packets(2, np.zeros((1, 96), livox.DATA_TYPES[2].sample_dtype), np.zeros(2))


def test_imu_packets_decode():
    pk = imu_packets(5, seed=2)
    batch = decode_rows(pk.rows)
    assert len(batch.points) == 0 and len(batch.imu) == 5
    np.testing.assert_array_equal(batch.imu.gyro, pk.gyro)
    np.testing.assert_array_equal(batch.imu.acc, pk.acc)
    np.testing.assert_array_equal(batch.imu.timestamp_ns, pk.stamps_ns)
    assert (batch.packets["data_type"] == 6).all()


def test_mixed_data_types_keep_packet_order():
    a, b, imu = make_packets(2, 2, seed=1), make_packets(4, 2, seed=2), imu_packets(2)
    payloads = [a.payloads()[0], imu.payloads()[0], b.payloads()[0], a.payloads()[1],
                b.payloads()[1], imu.payloads()[1]]  # fmt: skip
    buf = b"".join(payloads)
    lengths = np.array([len(p) for p in payloads])
    batch = livox.decode_datagrams(buf, np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths)
    assert batch.packets["data_type"].tolist() == [2, 6, 4, 2, 4, 6]
    expect = np.concatenate([a.xyz[:96], b.xyz[:96], a.xyz[96:], b.xyz[96:]])
    valid = np.concatenate([a.valid[:96], b.valid[:96], a.valid[96:], b.valid[96:]])
    np.testing.assert_allclose(batch.points.xyz[valid], expect[valid], atol=1e-4)
    np.testing.assert_array_equal(batch.imu.timestamp_ns, imu.stamps_ns)


# --- timestamps and status -----------------------------------------------------------------------


def test_gps_stamps_become_unix_ns():
    stamps = [gps_stamp(2024, 9, 17, 15, 2_875_299_964), gps_stamp(2020, 2, 29, 23, 3_599_999_999),
              gps_stamp(2000, 1, 1, 0, 0)]  # fmt: skip
    expect = [gps_ns(2024, 9, 17, 15, 2_875_299_964), gps_ns(2020, 2, 29, 23, 3_599_999_999),
              gps_ns(2000, 1, 1, 0, 0)]  # fmt: skip
    pk = make_packets(2, 3, raw_stamps=np.array(stamps, np.uint64), timestamp_type=3)
    batch = decode_rows(pk.rows)
    assert batch.packets["timestamp_ns"].tolist() == expect
    assert batch.points.timestamp_ns[1] == expect[0] + 4160
    assert timebase.gps_stamp_to_ns(np.array(stamps, np.uint64)).tolist() == expect
    assert timebase.ns_to_gps_stamp(np.array(expect)).tolist() == stamps
    assert timebase.utc_to_ns(2024, 9, 17, 15, 2_875_299_964) == expect[0]


def test_gps_stamps_know_leap_years():
    ok = [gps_stamp(2024, 2, 29, 0, 0), gps_stamp(2000, 2, 29, 0, 0), gps_stamp(2023, 2, 28, 0, 0)]
    bad = [gps_stamp(2023, 2, 29, 0, 0), gps_stamp(2100, 2, 29, 0, 0), gps_stamp(2023, 4, 31, 0, 0)]
    valid = timebase.gps_stamp_valid(np.array(ok + bad, np.uint64))
    assert valid.tolist() == [True] * 3 + [False] * 3
    pk = make_packets(2, 1, raw_stamps=np.array(bad[:1], np.uint64), timestamp_type=3)
    with pytest.raises(PacketError, match="timestamp type 3 with stamp"):
        decode_rows(pk.rows)


def test_timestamp_types_0_1_4_are_ns():
    raw = np.array([342_307_696_760, 10, 999_999_999], np.uint64)
    for tt in (0, 1, 4):
        ns = livox.stamps_to_ns(raw, np.full(3, tt))
        assert ns.tolist() == raw.astype(np.int64).tolist()


def test_status_word_of_the_real_sensor():
    s = livox.LidarStatus.from_word(TELE15_STATUS)
    assert (s.dirty_warn, s.fan_status, s.ptp_status, s.time_sync_status, s.system_status) == (
        1, 1, 1, 1, 1
    )  # fmt: skip
    assert (s.temp_status, s.volt_status, s.motor_status, s.pps_status) == (0, 0, 0, 0)
    assert s.to_word() == TELE15_STATUS
    rng = np.random.default_rng(0)
    for word in rng.integers(0, 2**32, 50):
        word = int(word) & ~(0x1FFF << 17)  # reserved bits 17-29 are not kept
        assert livox.LidarStatus.from_word(word).to_word() == word


def test_tag_bits_split():
    pk = make_packets(2, 1, seed=4)
    pts = decode_rows(pk.rows).points
    np.testing.assert_array_equal(pts.return_number, (pk.tag >> 4) & 3)
    np.testing.assert_array_equal(pts.noise_intensity, (pk.tag >> 2) & 3)
    np.testing.assert_array_equal(pts.noise_spatial, pk.tag & 3)


# --- bad packets ---------------------------------------------------------------------------------

GOOD = make_packets(2, 1, seed=9).payloads()[0]


def _with(offset: int, value: int) -> bytes:
    b = bytearray(GOOD)
    b[offset] = value
    return bytes(b)


BAD_CASES = [
    ("truncated", GOOD[:17], r"datagram of 17 bytes is shorter than the 18-byte Livox header"),
    ("version", _with(0, 4), r"Livox packet version 4, expected 5"),
    ("data_type", _with(9, 9), r"unknown Livox data type 9, expected 0 to 8"),
    ("length", GOOD[:-1], r"data type 2 needs a 1362-byte datagram, got 1361 bytes"),
    ("length", GOOD + b"\0", r"data type 2 needs a 1362-byte datagram, got 1363 bytes"),
    ("length", _with(9, 6), r"data type 6 needs a 42-byte datagram, got 1362 bytes"),
    ("timestamp", _with(8, 2), r"timestamp type 2 with stamp .* is not a valid time"),
    ("timestamp", _with(8, 5), r"timestamp type 5 with stamp .* is not a valid time"),
    (
        "timestamp",
        header(2, gps_stamp(2024, 13, 1, 0, 0), timestamp_type=3) + GOOD[18:],
        r"timestamp type 3 with stamp .* is not a valid time",
    ),
    (
        "timestamp",
        header(2, gps_stamp(2024, 1, 1, 24, 0), timestamp_type=3) + GOOD[18:],
        r"timestamp type 3",
    ),
]


@pytest.mark.parametrize(("reason", "bad", "message"), BAD_CASES)
def test_bad_packets_raise_with_offset_or_are_counted(reason, bad, message):
    good = make_packets(2, 2, seed=1).payloads()
    payloads = [good[0], bad, good[1]]
    lengths = np.array([len(p) for p in payloads])
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    buf = b"".join(payloads)
    with pytest.raises(PacketError, match=message) as err:
        livox.decode_datagrams(buf, offsets, lengths, base_offset=1000)
    assert err.value.offset == 1000 + len(good[0])
    assert f"(at byte {1000 + len(good[0])})" in str(err.value)
    batch = livox.decode_datagrams(buf, offsets, lengths, strict=False)
    assert batch.bad == {reason: 1}
    assert batch.packets["offset"].tolist() == [0, int(offsets[2])]
    assert len(batch.points) == 192


def test_a_datagram_past_its_buffer_is_an_error():
    with pytest.raises(PacketError, match="extends past the end"):
        livox.decode_datagrams(GOOD, np.array([0]), np.array([len(GOOD) + 1]))


def test_zero_datagrams():
    batch = livox.decode_datagrams(b"", np.zeros(0, np.int64), np.zeros(0, np.int64))
    assert len(batch.points) == 0 and len(batch.packets) == 0


# --- the real capture ----------------------------------------------------------------------------


@requires_real_capture
def test_real_capture_datagrams_decode_to_the_measured_facts():
    rows = real_datagrams()
    payloads = [p for _, _, _, p in rows]
    lengths = np.array([len(p) for p in payloads])
    batch = livox.decode_datagrams(
        b"".join(payloads), np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths
    )
    pk = batch.packets
    assert (
        len(pk) == 1000
        and (pk["data_type"] == 2).sum() == 926
        and (pk["data_type"] == 6).sum() == 74
    )
    assert (pk["timestamp_type"] == 1).all() and (pk["status"] == TELE15_STATUS).all()
    assert (pk["slot"] == 1).all() and (pk["id"] == 1).all()
    pts = batch.points
    assert len(pts) == 88_896 and int((~pts.valid).sum()) == 52
    real = pts.select(pts.valid)
    assert real.xyz[:, 0].min() == pytest.approx(15.774, abs=5e-4)
    assert real.xyz[:, 0].max() == pytest.approx(28.863, abs=5e-4)
    tags, counts = np.unique(real.tag, return_counts=True)
    assert dict(zip(tags.tolist(), counts.tolist())) == {0x10: 88_580, 0x18: 264}
    stamps = pk["timestamp_ns"][pk["data_type"] == 2]
    assert stamps[0] == 1726588075299964555 and stamps[-1] == 1726588075669376635
    d = np.diff(stamps)
    assert np.median(d) == 399_360 and d.min() == 397_880 and d.max() == 400_840
    imu = batch.imu
    assert imu.timestamp_ns[0] == 1726588075301351415
    np.testing.assert_allclose(imu.gyro[0], [0.0010, -0.0029, 0.0010], atol=6e-5)
    np.testing.assert_allclose(imu.acc[0], [-0.073, -0.011, 0.992], atol=6e-4)
