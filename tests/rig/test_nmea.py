"""NMEA RMC parsing and formatting, and speed tracks (distance driven between fixes)."""

from __future__ import annotations

import numpy as np
import pytest

from rig.errors import SyncError
from rig.nmea import (
    MPS_PER_KNOT,
    SpeedTrack,
    format_rmc,
    nmea_checksum,
    parse_rmc,
    read_speed_track,
    speed_track,
    split_sentence,
    travelled_m,
)
from rig.timebase import UtcTime

# The widely published example sentence (NMEA 0183 references) with its checksum 6A.
CLASSIC = "$GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W*6A"
GGA = "$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*47"
GSA = "$GPGSA,A,3,04,05,,09,12,,,24,,,,,2.5,1.3,2.1*39"


def sentence(body: str) -> str:
    return f"${body}*{nmea_checksum(body):02X}"


def test_checksum_matches_published_sentences():
    assert nmea_checksum(CLASSIC[1:-3]) == 0x6A
    assert nmea_checksum(GGA[1:-3]) == 0x47
    assert nmea_checksum(GSA[1:-3]) == 0x39
    assert split_sentence(GGA)[0] == "GPGGA"


def test_parse_rmc_fields():
    fix = parse_rmc(CLASSIC + "\r\n")
    assert fix.talker == "GP" and fix.valid
    assert fix.utc == UtcTime(2094, 3, 23, 12, 35, 19)  # ddmmyy: 2000 + yy, as the SDK does
    assert fix.lat_deg == pytest.approx(48 + 7.038 / 60)
    assert fix.lon_deg == pytest.approx(11 + 31.0 / 60)
    assert (fix.speed_knots, fix.course_deg, fix.fraction_s) == (22.4, 84.4, 0.0)


BAD = [
    (CLASSIC[:-2] + "6B", "checksum mismatch: sentence says 6B, computed 6A"),
    (CLASSIC[:-3], r"must end in '\*hh'"),
    (CLASSIC[:-2] + "G1", "two hex digits"),
    (CLASSIC[1:], "must start with '\\$'"),
    (GGA, r"expected a \$GPRMC or \$GNRMC sentence, got \$GPGGA"),
    (sentence("GLRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,230394,,"), "got \\$GLRMC"),
    (sentence("GPRMC,123519,A,4807.038,N"), "at least 10 fields, got 5"),
    (sentence("GPRMC,12351,A,,,,,,,230394,,"), "time must be hhmmss"),
    (sentence("GPRMC,123519:5,A,,,,,,,230394,,"), "time must be hhmmss"),
    (sentence("GPRMC,123519,A,,,,,,,2303945,,"), "date must be ddmmyy"),
    (sentence("GPRMC,123519,X,,,,,,,230394,,"), "status must be A .* got 'X'"),
    (sentence("GPRMC,123519,A,,,,,,,320194,,"), "day must be 1 to 31"),
    (sentence("GPRMC,126519,A,,,,,,,230394,,"), "time of day must be"),
    (sentence("GPRMC,123519,A,48x7.038,N,,,,,230394,,"), "latitude must be ddmm.mmmm"),
    (sentence("GPRMC,123519,A,4807.038,E,,,,,230394,,"), "latitude hemisphere must be N/S"),
    (sentence("GPRMC,123519,A,,,,,fast,,230394,,"), "speed must be a number"),
]


@pytest.mark.parametrize(("line", "message"), BAD)
def test_bad_sentences(line, message):
    with pytest.raises(SyncError, match=message):
        parse_rmc(line)


def test_format_rmc_round_trip():
    utc_ns = 1_726_588_075_299_964_555  # 2024-09-17 15:47:55.30
    line = format_rmc(utc_ns, -33.8688, 151.2093, 12.5, 359.99)
    assert line.startswith("$GPRMC,154755.29,A,") and line[-3] == "*"
    fix = parse_rmc(line)
    assert fix.valid and fix.utc == UtcTime.from_ns(utc_ns)
    assert fix.fraction_s == pytest.approx(0.29)
    assert fix.lat_deg == pytest.approx(-33.8688, abs=1e-7)
    assert fix.lon_deg == pytest.approx(151.2093, abs=1e-7)
    assert (fix.speed_knots, fix.course_deg) == (12.5, 359.99)
    void = parse_rmc(format_rmc(utc_ns, 0.0, 0.0, valid=False, talker="GN"))
    assert not void.valid and void.talker == "GN"


T0 = 1_713_598_036_000_000_000  # 2024-04-20 07:27:16 UTC, a whole second
S = 1_000_000_000


def _accelerating_log() -> list[str]:
    """Fixes once a second for 6 s: 2 m/s at first, +1 m/s each second (speed to 0.01 kn)."""
    return [format_rmc(T0 + k * S, 48.0, 11.7, (2.0 + k) / MPS_PER_KNOT, 90.0) for k in range(6)]


def test_speed_track_integrates_the_speed_between_fixes():
    track = speed_track(_accelerating_log())
    assert track.skipped == 0
    np.testing.assert_array_equal(track.utc_ns, T0 + np.arange(6) * S)
    np.testing.assert_allclose(track.speed_mps, 2.0 + np.arange(6), atol=0.003)
    # v(t) = 2 + t (s from T0): the distance from a to b is 2 (b - a) + (b^2 - a^2) / 2.
    a = np.array([0.0, 0.25, 1.9, 4.5, 3.0])
    b = np.array([0.1, 1.75, 2.1, 5.0, 2.0])  # the last pair in reverse order
    d = travelled_m(track, (T0 + a * S).astype(np.int64), (T0 + b * S).astype(np.int64))
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    np.testing.assert_allclose(d, 2 * (hi - lo) + (hi**2 - lo**2) / 2, rtol=2e-3)


def test_travel_outside_the_fixes_is_unknown():
    track = speed_track(_accelerating_log())
    d = travelled_m(
        track, np.array([T0 - 1, T0, T0 + 5 * S]), np.array([T0 + S, T0 + 5 * S, T0 + 5 * S + 1])
    )
    assert np.isnan(d[0]) and np.isfinite(d[1]) and np.isnan(d[2])
    one = SpeedTrack(np.array([T0], np.int64), np.array([3.0]))
    assert np.isnan(travelled_m(one, np.array([T0]), np.array([T0]))).all()


def test_travel_across_a_long_gap_between_fixes_is_unknown():
    # fixes at 0, 1, 2 s, then none until 10 s (a tunnel), then 11 s
    times = [0, 1, 2, 10, 11]
    track = speed_track([format_rmc(T0 + k * S, 48.0, 11.7, 4.0) for k in times])
    a = np.array([0.5, 1.9, 2.5, 9.0, 10.2])
    b = np.array([1.5, 2.0, 3.0, 10.5, 10.8])
    d = travelled_m(track, (T0 + a * S).astype(np.int64), (T0 + b * S).astype(np.int64))
    v = 4.0 * MPS_PER_KNOT
    np.testing.assert_allclose(d[[0, 1, 4]], v * (b - a)[[0, 1, 4]], rtol=1e-9)
    assert np.isnan(d[[2, 3]]).all()
    # with a longer allowed gap the straight line is taken
    wide = travelled_m(track, np.array([T0 + 3 * S]), np.array([T0 + 4 * S]), max_gap_ns=10 * S)
    np.testing.assert_allclose(wide, v, rtol=1e-9)


def test_speed_track_skips_what_is_not_a_usable_fix(tmp_path):
    good = _accelerating_log()
    lines = [
        GGA,
        good[2],
        "$GPRMC,0727",  # torn by opening the port mid-sentence
        good[0][:-2] + "00",  # bad checksum
        format_rmc(T0 + 9 * S, 48.0, 11.7, 5.0, valid=False),  # void: no fix
        sentence("GPRMC,072725.00,A,4800.00000,N,01142.00000,E,,90.00,200424,,,A"),  # no speed
        "\x00\x7f" + good[1],  # line noise before the sentence is cut off
        good[0],
        good[1],  # a repeated time keeps the first fix
        "",
    ]
    track = speed_track(lines)
    np.testing.assert_array_equal(track.utc_ns, T0 + np.arange(3) * S)
    assert track.skipped == 6
    path = tmp_path / "nmea.log"
    path.write_bytes(("\r\n".join(good) + "\r\n").encode() + b"\xff\r\n")
    from_file = read_speed_track(path)
    np.testing.assert_array_equal(from_file.utc_ns, speed_track(good).utc_ns)
    assert from_file.skipped == 1
    with pytest.raises(SyncError, match="cannot read the NMEA log"):
        read_speed_track(tmp_path / "missing.log")
