"""Simulation presets: an explicit table of frozen records, one per size of capture.

`tiny` is for tests (seconds), `demo` for the README demo (well under two minutes on two cores),
`full` for benchmarks (the real camera's 1536 x 1024 pixels, dense TLS scans).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rig.errors import RigError


@dataclass(frozen=True)
class Preset:
    """Everything that sizes a simulated capture. Lengths in metres, times in seconds."""

    name: str
    image_scale: float  # of the full 1536 x 1024 camera
    n_stations: int
    dwell_s: float  # how long the vehicle stands still at each station
    lead_in_m: float  # drive from the start to the first station
    station_gap_m: float  # drive between stations
    lead_out_m: float  # drive after the last station
    cruise_mps: float
    street_length_m: float  # the built-up street; far structures continue beyond it to ~1 km
    n_moving_cars: int
    tls_step_deg: float  # angular step of the VZ-2000 panorama, both axes
    init_error_m: float  # of the rough T_lidar_tls written to rig.yaml
    init_error_deg: float
    extrinsic_error_m: float = 0.005  # of rig.yaml's T_cam_lidar: a good target calibration
    extrinsic_error_deg: float = 0.1
    shadows: bool = True
    chunk_s: float = 0.25  # LiDAR rays cast per batch (memory vs. overhead)


PRESETS: dict[str, Preset] = {
    "tiny": Preset(
        name="tiny",
        image_scale=0.125,  # 192 x 128
        n_stations=2,
        dwell_s=1.0,
        lead_in_m=0.0,
        station_gap_m=4.0,
        lead_out_m=0.0,
        cruise_mps=4.0,
        street_length_m=90.0,
        n_moving_cars=2,
        tls_step_deg=0.4,
        init_error_m=0.5,
        init_error_deg=2.0,
    ),
    "demo": Preset(
        name="demo",
        image_scale=0.3125,  # 480 x 320
        n_stations=2,
        dwell_s=3.0,
        lead_in_m=0.0,
        station_gap_m=30.0,
        lead_out_m=0.0,
        cruise_mps=6.0,
        street_length_m=160.0,
        n_moving_cars=3,
        tls_step_deg=0.15,
        init_error_m=0.5,
        init_error_deg=2.0,
    ),
    "full": Preset(
        name="full",
        image_scale=1.0,  # 1536 x 1024
        n_stations=3,
        dwell_s=3.0,
        lead_in_m=0.0,
        station_gap_m=20.0,
        lead_out_m=0.0,
        cruise_mps=7.0,
        street_length_m=240.0,
        n_moving_cars=6,
        tls_step_deg=0.08,
        init_error_m=0.5,
        init_error_deg=2.0,
    ),
}


def get_preset(name: str) -> Preset:
    try:
        return PRESETS[name]
    except KeyError:
        raise RigError(
            f"unknown simulation preset {name!r}, expected one of {list(PRESETS)}"
        ) from None


# Independent random streams per part of the simulation, so that changing how one part draws its
# numbers leaves the others' draws (and their files) unchanged. Values are fixed forever.
STREAMS: dict[str, int] = {
    "scene": 1,
    "trajectory": 2,
    "rig": 3,
    "tele15": 4,
    "imu": 5,
    "camera": 6,
    "tls": 7,
    "gnss": 8,
    "time": 9,
    "init": 10,
    "network": 11,
}


def rng_for(seed: int, stream: str, *sub: int) -> np.random.Generator:
    """The numpy Generator of one named stream (and optional sub-stream indices) of a seed."""
    return np.random.default_rng(
        np.random.SeedSequence(int(seed), spawn_key=(STREAMS[stream], *sub))
    )
