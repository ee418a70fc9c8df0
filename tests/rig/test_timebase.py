"""rig.timebase: GPS, LAS and Livox type-3 stamps against dates worked out by hand."""

from __future__ import annotations

import calendar

import numpy as np
import pytest

from rig import timebase
from rig.errors import PacketError, SyncError


def _stamp(year: int, month: int, day: int, hour: int = 0, us: int = 0) -> int:
    return (year - 2000) | month << 8 | day << 16 | hour << 24 | us << 32


@pytest.mark.parametrize(
    ("date", "ok"),
    [((2024, 2, 29), True), ((2023, 2, 29), False), ((2000, 2, 29), True), ((2100, 2, 29), False),
     ((2023, 4, 31), False), ((2023, 12, 31), True), ((2023, 13, 1), False), ((2023, 1, 0), False)],
)  # fmt: skip
def test_type3_stamp_validity_knows_leap_years_scalar_and_vectorised(date, ok):
    raw = np.array([_stamp(*date)], np.uint64)
    assert bool(timebase.gps_stamp_valid(raw)[0]) is ok
    assert timebase.gps_stamp_ok(*date, 0, 0) is ok


def test_type3_stamp_roundtrip():
    ns = calendar.timegm((2024, 2, 29, 23, 0, 0)) * 10**9 + 3_599_999_999_000
    raw = timebase.ns_to_gps_stamp(ns)
    assert raw.tolist() == [_stamp(2024, 2, 29, 23, 3_599_999_999)]
    assert timebase.gps_stamp_to_ns(raw).tolist() == [ns]
    with pytest.raises(PacketError, match="years 2000 to 2255"):
        timebase.ns_to_gps_stamp(calendar.timegm((1999, 12, 31, 0, 0, 0)) * 10**9)


@pytest.mark.parametrize(
    ("utc", "leap"),
    [((2016, 6, 1), 17), ((2017, 1, 2), 18), ((2024, 5, 1), 18), ((2010, 1, 1), 15)],
)
def test_las_gps_time_uses_the_leap_second_in_force(utc, leap):
    unix_s = calendar.timegm((*utc, 12, 0, 0))
    gps_s = unix_s - timebase.GPS_EPOCH_UNIX_S + leap
    adjusted = np.array([gps_s - 1e9 + 0.25])
    back = timebase.adjusted_gps_to_unix_ns(adjusted)
    assert back.tolist() == [unix_s * 10**9 + 250_000_000]
    again = timebase.unix_ns_to_adjusted_gps(back)
    assert again.tolist() == pytest.approx(adjusted.tolist(), abs=1e-6)


def test_days_in_month():
    assert [timebase.days_in_month(2023, m) for m in (1, 2, 4)] == [31, 28, 30]
    assert timebase.days_in_month(2024, 2) == 29


def test_utc_time_rejects_impossible_times():
    with pytest.raises(SyncError, match="time of day must be"):
        timebase.UtcTime(2024, 1, 1, 24, 0, 0)
    with pytest.raises(SyncError, match="year must be 2000 to 2255, got 1999"):
        timebase.UtcTime(1999, 1, 1, 0, 0, 0)
