"""Typed errors of the `dataset` package (calibration, ground truth, dataset building).

Every failure on bad input is one of these, with a one-line message that says what was expected
and what was found.
"""

from __future__ import annotations

from rig.errors import LeadError


class DatasetError(LeadError):
    """A dataset-side problem: a scan, a capture layout or a calibration that cannot be used."""


class ScanFormatError(DatasetError):
    """A terrestrial laser scan file that is missing, empty, truncated or of an unknown format."""


class AlignmentError(DatasetError):
    """Registration could not run (too few points, no overlap at all, a degenerate input)."""


class CalibrationFileError(DatasetError):
    """A calibration.yaml (or calibrate config) that does not follow its schema."""


class StationError(DatasetError):
    """A capture's station that cannot be calibrated: no station, no LiDAR data in its window,
    no still interval where one was asked for."""


class RenderError(DatasetError):
    """Inputs that cannot be rendered (bad shapes, non-finite parameters)."""


class BuildError(DatasetError):
    """A build that cannot start: bad sources, a bad configuration, an executor that fails."""
