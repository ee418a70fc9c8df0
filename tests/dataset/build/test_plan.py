"""Planning a capture's samples: no test samples without an accepted calibration, and the
metres driven between frames from the GNSS log."""

from __future__ import annotations

import numpy as np
import pytest

from dataset.build import BuildConfig, plan_capture
from dataset.build.plan import _frame_travel
from dataset.calibration import StationEntry
from tests.dataset.build.helpers import truth_calibration


@pytest.mark.slow
def test_stations_without_an_accepted_calibration_give_no_test_samples(tiny_capture):
    plan = plan_capture(tiny_capture, BuildConfig())
    assert any("no calibration.yaml" in n for n in plan.notes)
    assert plan.ids and not any("ScanPos" in i for i in plan.ids)
    calib, truth = truth_calibration(tiny_capture)
    first, second = (s.name for s in truth.stations)
    stations = dict(calib.stations)
    stations[first] = StationEntry.model_construct(verdict="rejected", reason="fitness 0.2")
    calib = calib.model_copy(update={"stations": stations})
    plan = plan_capture(tiny_capture, BuildConfig(), calib)
    assert any(f"{first} rejected by calibration (fitness 0.2)" in n for n in plan.notes)
    tests = [i for i in plan.ids if "ScanPos" in i]
    assert tests and all(second in i for i in tests)


def test_frame_travel_without_gnss_or_without_fixes_is_unknown_and_noted(tmp_path):
    from types import SimpleNamespace

    from rig.nmea import format_rmc, read_speed_track

    frames = 1_713_598_036_000_000_000 + np.arange(4, dtype=np.int64) * 100_000_000
    no_gnss = SimpleNamespace(rig=SimpleNamespace(gnss=None))
    notes: list[str] = []
    assert np.isnan(_frame_travel(no_gnss, frames, "cap", notes)).all() and notes == []
    log = tmp_path / "nmea.log"

    def cap(lines):
        log.write_text("".join(line + "\r\n" for line in lines))
        return SimpleNamespace(rig=SimpleNamespace(gnss=SimpleNamespace(nmea="nmea.log")),
                               speed_track=lambda: read_speed_track(log))  # fmt: skip

    late = [format_rmc(int(frames[-1]) + k * 1_000_000_000, 48.0, 11.0, 2.0) for k in (1, 2)]
    assert np.isnan(_frame_travel(cap(late), frames, "cap", notes)).all()
    assert notes == ["cap: no GNSS fix spans the camera frames: no travel distances"]
    around = [format_rmc(int(frames[0]) + k * 1_000_000_000, 48.0, 11.0, 3.0) for k in (-1, 1)]
    travel = _frame_travel(cap(around), frames, "cap", notes)
    # 3 knots for 0.1 s between frames; none before the first frame nor after the last
    assert np.isnan(travel[0, 0]) and np.isnan(travel[-1, 1])
    np.testing.assert_allclose(travel[1:, 0], 3 * 1852 / 3600 * 0.1, rtol=1e-6)
    np.testing.assert_allclose(travel[:-1, 1], travel[1:, 0])
