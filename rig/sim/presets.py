"""Simulation presets: an explicit table, one row per size of capture.

`tiny` is for tests, `demo` for the README demo, `full` for benchmarks (the real camera's
1536 x 1024 pixels, dense TLS scans).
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
    station_gap_m: float  # drive between stations
    cruise_mps: float
    street_length_m: float  # the built-up street; far structures continue beyond it to ~1 km
    n_moving_cars: int
    tls_step_deg: float  # angular step of the VZ-2000 panorama, both axes
    init_error_m: float = 0.5  # of the rough T_lidar_tls written to rig.yaml
    init_error_deg: float = 2.0
    extrinsic_error_m: float = 0.005  # of rig.yaml's T_cam_lidar: a good target calibration
    extrinsic_error_deg: float = 0.1


# The columns are Preset's fields from image_scale to tls_step_deg, in order.
PRESETS: dict[str, Preset] = {
    name: Preset(name, *row)
    for name, row in {
        #         image   stations  dwell  station  cruise  street  moving  TLS step
        #         scale             s      gap m    m/s     m       cars    deg
        "tiny": (0.125,   2,        1.0,   4.0,     4.0,    90.0,   2,      0.4),   # 192 x 128
        "demo": (0.3125,  2,        3.0,   30.0,    6.0,    160.0,  3,      0.15),  # 480 x 320
        "full": (1.0,     3,        3.0,   20.0,    7.0,    240.0,  6,      0.08),  # 1536 x 1024
    }.items()
}  # fmt: skip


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
