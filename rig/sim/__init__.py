"""The rig simulator: a procedural street seen by a Livox Tele-15, a camera and a Riegl VZ-2000,
written as a capture (`rig.capture` layout) with its ground truth. `simulate(out_dir, preset,
seed)` is the entry point; `lead-simulate` is its command line."""

from rig.sim.presets import PRESETS, Preset, get_preset
from rig.sim.simulate import SimulationResult, StageStats, build_world, simulate
from rig.sim.truth import Truth, load_truth, read_depth, read_trajectory

__all__ = [
    "PRESETS",
    "Preset",
    "SimulationResult",
    "StageStats",
    "Truth",
    "build_world",
    "get_preset",
    "load_truth",
    "read_depth",
    "read_trajectory",
    "simulate",
]
