"""The model package's typed error (torch-free, so metrics and baselines can raise it too)."""

from __future__ import annotations

from rig.errors import LeadError


class ModelError(LeadError):
    """A model, checkpoint, config or evaluation input that cannot be used as given."""
