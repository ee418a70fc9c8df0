"""lead-calibrate's configuration: strict at every level, round trips through its YAML keys,
and checks what pydantic's types alone cannot (stages coarse to fine, MI levels)."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from dataset.calibration.config import (
    CalibrateConfig,
    IcpStage,
    RefineConfig,
    RegistrationConfig,
    config_dict,
    config_from_dict,
)
from dataset.errors import CalibrationFileError


def test_config_round_trip_and_strictness():
    cfg = CalibrateConfig()
    assert config_from_dict(config_dict(cfg)) == cfg
    with pytest.raises(
        CalibrationFileError, match=r"registration\.quality\.min_fitnes: unknown key"
    ):
        config_from_dict({"registration": {"quality": {"min_fitnes": 0.2}}})
    with pytest.raises(CalibrationFileError, match="expected a mapping"):
        config_from_dict([1, 2])


def test_registration_config_is_strict():
    with pytest.raises(ValidationError, match="extra"):
        RegistrationConfig.model_validate({"stagez": []})
    with pytest.raises(ValidationError, match="extra"):
        RegistrationConfig.model_validate({"quality": {"min_fitnes": 0.1}})
    grow = [IcpStage(voxel_m=0.5, max_distance_m=1.0), IcpStage(voxel_m=0.2, max_distance_m=2.0)]
    with pytest.raises(ValidationError, match="must not grow"):
        RegistrationConfig(stages=tuple(grow))
    p2p = IcpStage(voxel_m=0.1, max_distance_m=0.3, method="point_to_point")
    with pytest.raises(ValidationError, match="last stage must be point_to_plane"):
        RegistrationConfig(stages=(p2p,))
    cfg = RegistrationConfig.model_validate({"global": {"seeds": [4]}})
    assert cfg.global_.seeds == (4,)


def test_mi_config_is_checked():
    with pytest.raises(ValueError, match="mi_levels"):
        RefineConfig(mi_levels=((1.0, 0.0),))
    assert RefineConfig().gain_to_apply == 0.0
    assert RefineConfig(method="edges").gain_to_apply == 0.10
    assert RefineConfig(min_gain=0.2).gain_to_apply == 0.2


@pytest.mark.parametrize("neighbours", [[0], [-5], [2, 40], []])
def test_the_bound_needs_normals_from_three_neighbours_or_more(neighbours):
    """Open3D's normal estimation crashes the process on fewer than three neighbours."""
    with pytest.raises(CalibrationFileError, match="bound_normal_neighbours"):
        config_from_dict({"registration": {"quality": {"bound_normal_neighbours": neighbours}}})
