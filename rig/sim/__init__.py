"""The rig simulator: a procedural street seen by a Livox Tele-15, a camera and a Riegl VZ-2000,
written as a capture (`rig.capture` layout) with its ground truth. `simulate(out_dir, preset,
seed)` is the entry point; `lead-simulate` is its command line.

Modules:
    presets     Preset, the table of presets, and the per-part random streams of a seed
    textures    integer hashing, value noise and the periodic patterns materials are made of
    materials   albedo (what the camera sees) and NIR reflectance (what the LiDARs see)
    meshes      triangle-mesh building blocks: quads, boxes, cars, trees, poles, as Parts
    scene       the procedural street (buildings, parked cars, trees, far structures), movers
    raycast     Caster: Open3D ray casting of the street and its movers, for every sensor
    trajectory  the vehicle's drive: speed profile with stops at the stations, poses, IMU
    traffic     the moving cars, timed to cross the sensors' view at the stations
    camera      ray-cast rendering through the distorted pixel grid, exposure and noise
    tele15      the Tele-15's scan pattern, measurement model and packet stream
    vz2000      the VZ-2000's panorama from a tripod, its LAS and PLY files
    nmea        the GNSS receiver's RMC log along the drive
    truth       the ground truth under OUT/truth/ (for tests and benchmarks only)
    simulator   simulate(): every step into one capture folder, written atomically

The names below load their module on first use (PEP 562), so that `from rig.sim import textures`
does not load the ray caster and the simulator.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from rig.sim.presets import PRESETS, Preset, get_preset
    from rig.sim.simulator import (
        SimulateCallback,
        SimulationResult,
        StageStats,
        World,
        build_world,
        simulate,
    )
    from rig.sim.truth import Truth, load_truth, read_depth, read_trajectory

# Public name -> the module that defines it.
_EXPORTS: dict[str, str] = {
    "PRESETS": "rig.sim.presets",
    "Preset": "rig.sim.presets",
    "get_preset": "rig.sim.presets",
    "SimulateCallback": "rig.sim.simulator",
    "SimulationResult": "rig.sim.simulator",
    "StageStats": "rig.sim.simulator",
    "World": "rig.sim.simulator",
    "build_world": "rig.sim.simulator",
    "simulate": "rig.sim.simulator",
    "Truth": "rig.sim.truth",
    "load_truth": "rig.sim.truth",
    "read_depth": "rig.sim.truth",
    "read_trajectory": "rig.sim.truth",
}

__all__ = [
    "PRESETS",
    "Preset",
    "SimulateCallback",
    "SimulationResult",
    "StageStats",
    "Truth",
    "World",
    "build_world",
    "get_preset",
    "load_truth",
    "read_depth",
    "read_trajectory",
    "simulate",
]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    loaded = importlib.import_module(module)
    # Bind every public name of that module, so that later lookups skip this function.
    for other, where in _EXPORTS.items():
        if where == module:
            globals()[other] = getattr(loaded, other)
    return globals()[name]


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])
