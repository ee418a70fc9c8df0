"""The package's public surface: `import rig` loads nothing, every name in an `__all__` exists,
and `rig.sim` loads its modules only when a name is used."""

from __future__ import annotations

import importlib
import json
import subprocess
import sys

import pytest

import rig

PROBE = """
import json, sys
import rig
after_rig = sorted(m for m in sys.modules if m.startswith("rig"))
from rig.sim import textures
after_textures = sorted(m for m in sys.modules if m.startswith(("rig.sim", "open3d", "trimesh")))
print(json.dumps([after_rig, after_textures]))
"""


def test_import_rig_loads_nothing_and_sim_is_lazy():
    done = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, check=True)
    after_rig, after_textures = json.loads(done.stdout)
    assert after_rig == ["rig"]
    assert after_textures == ["rig.sim", "rig.sim.textures"]


@pytest.mark.parametrize("name", ["rig.recording", "rig.live", "rig.sim"])
def test_every_public_name_exists(name):
    module = importlib.import_module(name)
    for attr in module.__all__:
        assert getattr(module, attr) is not None, f"{name}.{attr}"


def test_rig_lists_its_modules():
    import pkgutil

    assert sorted(rig.__all__) == sorted(m.name for m in pkgutil.iter_modules(rig.__path__))


def test_the_lazy_names_of_rig_sim_are_its_public_names():
    import rig.sim

    assert sorted(rig.sim.__all__) == sorted(rig.sim._EXPORTS)
    assert rig.sim.simulate.__module__ == "rig.sim.simulator"  # the function, not a module
    with pytest.raises(AttributeError, match="has no attribute 'nothing'"):
        rig.sim.nothing  # noqa: B018
