"""A simulated capture shared by every test of the session: the `tiny` preset, seed 0, built once
into pytest's temporary folder. Tests must treat it as read-only."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from rig.sim import PRESETS, Preset, load_truth, simulate

SIM_SEED = 0

# A capture even smaller than `tiny` for the tests that simulate several times (determinism):
# one station, half a second standing, a 96 x 64 camera, a 2-degree TLS panorama.
MICRO: Preset = replace(
    PRESETS["tiny"],
    name="micro",
    image_scale=0.0625,
    n_stations=1,
    dwell_s=0.5,
    street_length_m=60.0,
    n_moving_cars=1,
    tls_step_deg=2.0,
)


@pytest.fixture(scope="session")
def sim_capture(tmp_path_factory) -> Path:
    """The folder of a `tiny` capture (rig.yaml, lidar/, camera/, tls/, gnss/, truth/)."""
    out = tmp_path_factory.mktemp("sim") / "tiny"
    simulate(out, "tiny", SIM_SEED)
    return out


@pytest.fixture(scope="session")
def sim_truth(sim_capture):
    return load_truth(sim_capture)


@pytest.fixture(scope="session")
def sim_points(sim_capture):
    """Every real return of the capture's pcap (LidarPoints, zero slots dropped)."""
    from rig.livox import LidarPoints
    from rig.recording import open_recording

    parts = []
    with open_recording(sim_capture / "lidar" / "tele15.pcap") as rec:
        for batch in rec.chunks():
            p = batch.points
            parts.append(p.select(p.valid & np.any(p.xyz != 0, axis=1)))
    return LidarPoints.concat(parts)
