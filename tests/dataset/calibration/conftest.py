"""The simulated capture of the calibration tests and its calibration run, shared by the test
modules (each run costs a calibration of the capture)."""

from __future__ import annotations

import pytest

from dataset.calibration.calibrate import calibrate
from dataset.calibration.config import CalibrateConfig
from tests.dataset.calibration.sim_fixture import calib_capture


@pytest.fixture(scope="session")
def capture(tmp_path_factory):
    return calib_capture(tmp_path_factory)


@pytest.fixture(scope="session")
def run(capture):
    return calibrate(capture, CalibrateConfig())
