"""The build's configuration is strict at every level."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from dataset.build import BuildConfig


def test_config_is_strict():
    with pytest.raises(ValidationError, match="extra"):
        BuildConfig.model_validate({"workers": 2, "wokers": 3})
    with pytest.raises(ValidationError, match="extra"):
        BuildConfig.model_validate({"ground_truth": {"splat_scal": 2.0}})
    with pytest.raises(ValidationError, match="odd"):
        BuildConfig.model_validate({"partial": {"visibility_kernel": 4}})
    with pytest.raises(ValidationError):
        BuildConfig.model_validate({"kitti": {"modes": ["left"]}})
