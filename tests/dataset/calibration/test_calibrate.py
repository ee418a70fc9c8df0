"""The per-station pipeline on a simulated capture, scored against truth/truth.yaml, and the
stations it refuses to start on."""

from __future__ import annotations

import pytest

from dataset.calibration.calibrate import calibrate
from dataset.calibration.outputs import summary
from dataset.errors import StationError
from rig.capture import load_rig, save_rig
from rig.sim import load_truth
from tests.dataset.calibration.sim_fixture import fresh_copy

TOL_DEG, TOL_MM = 0.01, 5.0


def test_every_station_is_accepted_within_the_tolerance(run, capture):
    report = summary(run, load_truth(capture))
    assert report["accepted"] == 2 and report["rejected"] == 0
    for st in report["stations"]:
        assert st["verdict"] == "accepted", st["reason"]
        assert st["error_deg"] < TOL_DEG and st["error_mm"] < TOL_MM, st
        assert st["accumulation"] == "static"


def test_unknown_station_and_empty_rig(capture, tmp_path):
    with pytest.raises(StationError, match="no station 'Nope'"):
        calibrate(capture, stations=["Nope"])
    copy = fresh_copy(capture, tmp_path / "cap")
    spec = load_rig(copy)
    (copy / "rig.yaml").unlink()
    save_rig(spec.model_copy(update={"stations": []}), copy)
    with pytest.raises(StationError, match="lists no TLS station"):
        calibrate(copy)
