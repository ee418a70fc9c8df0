"""The procedural street: different per seed, the same for a seed, with depth relief, movers on
their tracks, ray casting and materials."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from rig.sim.materials import MATERIALS
from rig.sim.raycast import Caster, surface_albedo
from rig.sim.scene import build_street, ego_mover, make_car_mover


def _digest(scene) -> str:
    h = hashlib.sha256()
    for p in scene.parts:
        h.update(p.name.encode())
        h.update(p.vertices.tobytes())
        h.update(p.faces.tobytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def street():
    return build_street(np.random.default_rng(5), 80.0, clear_x=(10.0,))


def test_same_seed_same_street_other_seed_other_street():
    a = build_street(np.random.default_rng(1), 60.0)
    b = build_street(np.random.default_rng(1), 60.0)
    c = build_street(np.random.default_rng(2), 60.0)
    assert _digest(a) == _digest(b)
    assert _digest(a) != _digest(c)


def test_every_class_is_there_with_a_known_material(street):
    names = {p.name for p in street.parts}
    for cls in ("road", "sidewalk", "kerb", "facade", "window", "trim", "pole", "trunk", "crown",
                "car", "far_building", "terrain"):  # fmt: skip
        assert cls in names
    assert all(p.material in MATERIALS for p in street.parts)
    for p in street.parts:
        assert p.face_object.max() < len(p.tints) and len(p.tints) == len(p.variants)
        assert p.faces.max() < len(p.vertices)


def test_facades_have_depth_relief(street):
    """Window reveals, sills and balconies give faces of every orientation, not one plane per
    side: what makes point-to-plane ICP well conditioned along the street."""
    facade = next(p for p in street.parts if p.name == "facade")
    trim = next(p for p in street.parts if p.name == "trim")
    v = np.concatenate([facade.vertices[facade.faces], trim.vertices[trim.faces]])
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    axis = np.argmax(np.abs(n), axis=1)
    assert np.bincount(axis, minlength=3).min() > 100
    window = next(p for p in street.parts if p.name == "window")
    # window panes sit 12-35 cm behind their wall: their |y| is larger than the facade line's
    y_glass = np.abs(window.vertices[:, 1])
    assert y_glass.min() > street.street.road_half_width + street.street.sidewalk_width + 0.1


def test_far_structures_reach_a_kilometre(street):
    far = [p for p in street.parts if p.name in ("far_building", "tower", "terrain")]
    x = np.concatenate([p.vertices[:, 0] for p in far])
    assert x.min() > street.street.x_end and x.max() > 1000.0
    on_axis = [
        f for f in street.far_objects if f["kind"] == "building" and abs(f["y"]) < 0.11 * f["x"]
    ]
    assert on_axis, "some far building stands where the Tele-15 looks"


def test_parking_is_kept_clear_at_stations(street):
    car = next(p for p in street.parts if p.name == "car")
    near = (car.vertices[:, 0] > 10.0 - 3.0) & (car.vertices[:, 0] < 10.0 + 8.0)
    assert not near.any()


def test_mover_positions_and_cast_at_its_time(street):
    car = make_car_mover(
        np.random.default_rng(0), "car_x", (50.0, 1.6, 0.0), np.pi, 10.0, 1_000_000_000
    )
    pos = car.positions(np.array([1_000_000_000, 2_000_000_000]))
    assert np.allclose(pos, [[50.0, 1.6, 0.0], [40.0, 1.6, 0.0]])
    caster = Caster(street.parts, (car,))
    o = np.array([[30.0, 1.6, 0.8]], np.float32)
    d = np.array([[1.0, 0.0, 0.0]], np.float32)
    at1 = caster.cast(o, d, 1_000_000_000)  # car centred at x = 50: its back at ~ 50 - L/2
    at2 = caster.cast(o, d, 2_000_000_000)
    assert at1.mover[0] == 0 and at2.mover[0] == 0
    assert at1.t[0] - at2.t[0] == pytest.approx(10.0, abs=1e-3)
    static = caster.cast(o, d, None)
    assert static.mover[0] == -1 and static.t[0] > at1.t[0]


def test_albedo_of_hits_and_sky(street):
    caster = Caster(street.parts, (ego_mover(np.eye(4), 0),))
    o = np.tile(np.array([0.0, -1.6, 1.5], np.float32), (3, 1))
    d = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0], [0.2, -1.0, 0.05]], np.float32)
    hits = caster.cast(o, d, 0)
    assert hits.hit.tolist() == [True, False, True]
    rgb, nir, _ = surface_albedo(caster, hits, np.full(3, 0.01, np.float32), street.markings)
    assert np.all(rgb[1] == 0) and nir[1] == 0
    assert np.all((rgb >= 0) & (rgb <= 1)) and np.all((nir >= 0) & (nir <= 1))
    assert np.allclose(np.linalg.norm(hits.normal[hits.hit], axis=1), 1.0, atol=1e-5)
    assert np.all(np.einsum("ij,ij->i", hits.normal[hits.hit], d[hits.hit]) <= 0)
