"""The acceptance on a quick scan (the plain `tiny` preset: VZ-2000 steps of 0.4 degrees, whose
fitness once fell below any fixed threshold): a correct alignment is accepted, and the scan of
another street put in a station's place is rejected for what its rays show."""

from __future__ import annotations

import shutil

import pytest

from dataset.calibration.calibrate import calibrate
from dataset.calibration.config import CalibrateConfig, RegistrationConfig
from dataset.calibration.outputs import summary
from rig.sim import PRESETS, load_truth, simulate
from tests.dataset.calibration.sim_fixture import fresh_copy

COARSE_SEED = 15485863


@pytest.fixture(scope="module")
def coarse(tmp_path_factory):
    out = tmp_path_factory.mktemp("coarse") / "capture"
    simulate(out, PRESETS["tiny"], COARSE_SEED)
    return out


def test_a_quick_scan_is_accepted_when_the_alignment_is_right(coarse):
    report = summary(calibrate(coarse, refine_extrinsic=False), load_truth(coarse))
    for st in report["stations"]:
        assert st["verdict"] == "accepted", st["reason"]
        assert st["method"] == "initial"
        assert st["error_deg"] < 0.02 and st["error_mm"] < 15.0, st
        assert st["consistency"] > 0.9
        # the truth lies inside the station's 95 % bound
        assert st["error_deg"] <= st["bound95_deg"] and st["error_mm"] <= st["bound95_mm"], st


def test_the_scan_of_another_street_is_rejected(coarse, capture, tmp_path):
    copy = fresh_copy(capture, tmp_path / "capture")
    scan = copy / "tls" / "ScanPos002.las"
    scan.unlink()
    shutil.copy(coarse / "tls" / "ScanPos002.las", scan)
    # from the guess only: the verdict is what is tested, the global fallback only costs time
    cfg = CalibrateConfig().model_copy(
        update={"registration": RegistrationConfig(fallback="never")}
    )
    run = calibrate(copy, cfg, stations=["ScanPos002"], refine_extrinsic=False)
    (st,) = run.stations
    assert not st.accepted
    assert "contradicted by the scan" in st.alignment.reason
