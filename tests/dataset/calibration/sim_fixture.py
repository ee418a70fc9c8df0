"""A simulated capture for the calibration tests, built once per test session (cached here, so
every test module that asks shares it) and handed out as hard-linked copies that a test may
write into (calibration.yaml, qa/) or edit (replace a file) without touching the original.

The preset is `tiny` with a 0.2 degree TLS panorama instead of 0.4: at 0.4 degrees (21 cm
between scan points at 30 m, 3 m between rows on the road) the registration is not reliably
within 0.01 degree, and the coarse stages of tiny's station 1 slide along its corridor-like
street (measured: see the lead-calibrate report).
"""

from __future__ import annotations

import os
import shutil
from dataclasses import replace
from pathlib import Path

from rig.sim import PRESETS, Preset, simulate

CALIB_SEED = 0
CALIB_PRESET: Preset = replace(PRESETS["tiny"], name="tiny-tls0.2", tls_step_deg=0.2)

_CACHE: dict[str, Path] = {}


def calib_capture(tmp_path_factory) -> Path:
    """The shared original (read-only by convention)."""
    if "capture" not in _CACHE:
        out = tmp_path_factory.mktemp("calib-sim") / "capture"
        simulate(out, CALIB_PRESET, CALIB_SEED)
        _CACHE["capture"] = out
    return _CACHE["capture"]


def fresh_copy(src: Path, dst: Path) -> Path:
    """A writable copy of a capture: files hard-linked (replace, never edit in place)."""
    shutil.copytree(src, dst, copy_function=os.link)
    return dst
