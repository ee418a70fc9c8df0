"""The simulated capture the build tests share (simulated once per test process)."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def tiny_capture(tmp_path_factory):
    """A `tiny` simulated capture of a seed the renderer was not tuned on."""
    sim = pytest.importorskip("rig.sim", reason="the simulator is not available")
    out = tmp_path_factory.mktemp("sim") / "cap"
    sim.simulate(out, "tiny", 5)
    return out
