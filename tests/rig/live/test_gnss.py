"""The set-UTC request built from an RMC sentence, and the GNSS time sync over pyserial's loop://
and against the fake Tele-15."""

from __future__ import annotations

import time

import numpy as np
import pytest

from rig.errors import ControlError, SyncError
from rig.live import protocol as p
from rig.live.control import LidarControl
from rig.live.fake_sensor import FakeTele15, ReplayPackets
from rig.live.gnss import GnssTimeSync, open_serial, rmc_set_utc_request
from rig.live.receiver import UdpReceiver
from rig.livox import TimestampType, cartesian_samples, decode_datagrams, encode_packets
from rig.nmea import format_rmc, parse_rmc
from rig.timebase import UtcTime
from tests.rig.test_nmea import CLASSIC, GGA, GSA, sentence


def test_set_utc_request_from_a_known_sentence_is_the_reference_frame():
    rmc = sentence("GPRMC,171500.00,A,4807.038,N,01131.000,E,000.0,000.0,100920,,,A")
    req = rmc_set_utc_request(rmc)
    assert req == p.SetUtcRequest(2020, 9, 10, 17, 900_000_000)
    assert req.pack() == bytes.fromhex("14090A1100E9A435")
    frame = p.set_utc_frame(req, seq=0)
    assert frame == bytes.fromhex("AA0117000000006439010A14090A1100E9A435D0337994")


def test_fractional_seconds_are_dropped_and_gnrmc_is_accepted():
    rmc = sentence("GNRMC,235959.87,A,3348.123,S,15112.456,W,1.5,270.0,311223,,,D")
    fix = parse_rmc(rmc)
    assert fix.talker == "GN" and fix.fraction_s == pytest.approx(0.87)
    assert fix.utc == UtcTime(2023, 12, 31, 23, 59, 59)
    assert fix.lat_deg < 0 and fix.lon_deg < 0
    assert rmc_set_utc_request(rmc).microsecond == (59 * 60 + 59) * 1_000_000


def test_void_fix_is_not_usable():
    void = sentence("GPRMC,081836,V,,,,,,,130998,,")
    fix = parse_rmc(void)
    assert not fix.valid and fix.lat_deg is None and fix.speed_knots is None
    with pytest.raises(SyncError, match=r"status V \(void\)"):
        rmc_set_utc_request(void)


def test_gnss_sync_over_loop_url_with_mixed_sentences_and_garbage():
    port = open_serial("loop://", 9600, timeout_s=0.05)
    assert (port.baudrate, port.bytesize, port.parity, port.stopbits) == (9600, 8, "N", 1)
    times: list[UtcTime] = []
    sync = GnssTimeSync(port, on_time=times.append)
    t1 = format_rmc(1_600_000_000 * 10**9, 48.1, 11.5)
    t2 = format_rmc(1_600_000_001 * 10**9, 48.1, 11.5, talker="GN")
    stream = [
        b"\xff\x00\x13garbage without a dollar\r\n",
        GGA.encode() + b"\r\n",
        b"\x80\x81" + t1.encode() + b"\r\n",  # line noise before a good sentence
        GSA.encode() + b"\r\n",
        (CLASSIC[:-2] + "00").encode() + b"\r\n",  # bad checksum
        format_rmc(1_600_000_000 * 10**9, 0, 0, valid=False).encode() + b"\r\n",
        b"$GPRMC,broken\r\n",
        t2.encode() + b"\r\n",
    ]
    with sync:
        for chunk in stream:
            port.write(chunk[:7])  # a sentence split across reads must still parse
            time.sleep(0.01)
            port.write(chunk[7:])
        deadline = time.monotonic() + 3.0
        while sync.counts.lines < len(stream) and time.monotonic() < deadline:
            time.sleep(0.01)
    assert times == [UtcTime.from_ns(1_600_000_000 * 10**9), UtcTime.from_ns(1_600_000_001 * 10**9)]  # fmt: skip
    counts = sync.counts
    assert (counts.lines, counts.rmc, counts.void, counts.bad, counts.other, counts.synced) == (
        8,
        3,
        1,
        3,
        2,
        2,
    )
    assert sync.last_utc == times[-1]


def test_failed_set_utc_is_counted_and_sync_goes_on():
    def refuse(utc):
        raise ControlError("no ACK to set UTC time")

    sync = GnssTimeSync(None, on_time=refuse)
    assert sync.feed_line(format_rmc(1_600_000_000 * 10**9, 1, 2)) is None
    assert (sync.counts.rmc, sync.counts.synced, sync.counts.sync_failures) == (1, 0, 1)
    assert "no ACK" in sync.last_error


def test_open_errors_are_sync_errors():
    with pytest.raises(SyncError, match="cannot open the GNSS serial port 'nosuch://x'"):
        open_serial("nosuch://x")
    with pytest.raises(SyncError, match="needs a LidarControl or an on_time callback"):
        GnssTimeSync(None)


def test_gnss_sync_switches_the_fake_lidar_to_gps_timestamps():
    n = 64
    xyz = np.tile([[25.0, 0.0, 0.0]], (n * 96, 1))
    samples = cartesian_samples(2, xyz, np.full(n * 96, 9, np.uint8))
    rows = encode_packets(2, samples, (10**9 + np.arange(n) * 399_360).astype(np.uint64))
    utc_ns = 1_726_588_075 * 10**9
    with (
        FakeTele15(ReplayPackets.from_payloads(rows, 100_000)) as fake,
        UdpReceiver("127.0.0.1", 0) as rx,
        LidarControl(lidar_port=fake.address[1], timeout_s=0.3) as ctl,
    ):
        ctl.connect("127.0.0.1", "127.0.0.1", rx.port, 0, rx.port)
        port = open_serial("loop://", timeout_s=0.05)
        rx.start(duration_s=5.0)
        ctl.start_sampling()
        with GnssTimeSync(port, control=ctl) as sync:
            port.write(GGA.encode() + b"\r\n" + format_rmc(utc_ns, 48.1, 11.5).encode() + b"\r\n")
            types, stamps = [], []
            for batch in rx.batches():
                pk = decode_datagrams(batch.buffer, batch.offsets, batch.lengths).packets
                types.extend(pk["timestamp_type"].tolist())
                stamps.extend(pk["timestamp_ns"].tolist())
                if types.count(TimestampType.GPS) >= 20:
                    rx.stop()
        assert sync.counts.synced == 1 and sync.counts.other == 1
    assert fake.utc_request == p.SetUtcRequest(2024, 9, 17, 15, (47 * 60 + 55) * 1_000_000)
    first = types.index(TimestampType.GPS)
    assert set(types[:first]) <= {TimestampType.PTP} and set(types[first:]) == {TimestampType.GPS}
    gps = np.array(stamps[first:], np.int64)
    # The fake maps its clock at the set-UTC to the UTC given, and keeps its packet spacing.
    assert abs(int(gps[0]) - utc_ns) < 10**9
    assert np.all(np.abs(np.diff(gps) - 399_360) <= 1_000)  # the GPS stamp has 1 us resolution
