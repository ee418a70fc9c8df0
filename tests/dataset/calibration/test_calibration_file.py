"""calibration.yaml's schema: strict, a transform exactly for the accepted stations, and the
text round trip."""

from __future__ import annotations

import pytest

from dataset.calibration import calibration_file
from dataset.calibration.outputs import calibration_document
from dataset.errors import CalibrationFileError


def test_calibration_file_schema(run):
    doc = calibration_document(run, "test")
    assert calibration_file.parse(calibration_file.dump(doc)) == doc
    data = doc.model_dump(mode="python")
    data["stations"]["ScanPos001"]["T_lidar_tls"] = None
    with pytest.raises(CalibrationFileError, match="T_lidar_tls must be given exactly when"):
        calibration_file.parse(_yaml(data))
    data = doc.model_dump(mode="python")
    data["stations"]["ScanPos001"]["quality"]["fitnes"] = 1.0
    with pytest.raises(
        CalibrationFileError, match=r"stations\.ScanPos001\.quality\.fitnes: unknown key"
    ):
        calibration_file.parse(_yaml(data))
    with pytest.raises(CalibrationFileError, match="not valid YAML"):
        calibration_file.parse("stations: [")
    with pytest.raises(CalibrationFileError, match="no such file"):
        calibration_file.load("/nonexistent/calibration.yaml")


def _yaml(data) -> str:
    import yaml

    return yaml.safe_dump(data)
