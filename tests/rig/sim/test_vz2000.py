"""The VZ-2000: panorama grid, range noise, LAS 1.4 and PLY files."""

from __future__ import annotations

import datetime as dt

import laspy
import numpy as np
import pytest

from rig.geometry import make_T, rotation_from_rpy, transform_points
from rig.sim.meshes import PartBuilder
from rig.sim.raycast import Caster
from rig.sim.scene import build_street
from rig.sim.vz2000 import (
    TlsScan,
    VZ2000Model,
    concat,
    read_ply_xyz,
    scan,
    scan_grid,
    write_las,
    write_ply,
)


def test_panorama_grid_spans_360_by_100_degrees():
    az, el = scan_grid(0.5)
    assert az[0] == 0.0 and az[-1] == pytest.approx(359.5) and len(az) == 720
    assert el[0] == -40.0 and el[-1] == 60.0 and len(el) == 201


def _box_room(half: float = 20.0) -> Caster:
    """Walls of a 40 m room around the origin, floor 2 m below, ceiling 30 m up."""
    b = PartBuilder("facade", "concrete")
    o = b.new_object()
    h = half
    b.add_quads([[-h, -h, -2.0]], [[2 * h, 0, 0]], [[0, 2 * h, 0]], o)
    b.add_quads([[-h, -h, 30.0]], [[2 * h, 0, 0]], [[0, 2 * h, 0]], o)
    for x in (-h, h):
        b.add_quads([[x, -h, -2.0]], [[0, 2 * h, 0]], [[0, 0, 32.0]], o)
    for y in (-h, h):
        b.add_quads([[-h, y, -2.0]], [[2 * h, 0, 0]], [[0, 0, 32.0]], o)
    return Caster((b.build(),))


def test_scan_lands_on_the_surfaces_in_the_scanner_frame():
    scene = build_street(np.random.default_rng(0), 10.0)
    T = make_T(rotation_from_rpy(0.01, -0.02, 1.0), [3.0, -4.0, 0.0])  # tilted, turned, moved
    blocks = list(
        scan(VZ2000Model(), _box_room(), scene, T, 0, 10**9, 1.0, np.random.default_rng(0))
    )
    assert blocks[-1][0] == blocks[-1][1] == 360
    s = concat([b for _, _, b in blocks])
    world = transform_points(T, s.xyz)
    # every point is on the floor (z = -2) or on a wall (|x| or |y| = 20)
    d = np.minimum(np.abs(world[:, 2] + 2.0), np.abs(np.abs(world[:, :2]) - 20.0).min(axis=1))
    d = np.minimum(d, np.abs(world[:, 2] - 30.0))
    assert len(s) > 0.9 * 360 * 101
    assert np.std(d[d < 0.1]) == pytest.approx(0.005 * np.sqrt(1 - 2 / np.pi), rel=0.25)
    assert np.percentile(d, 99) < 0.03
    assert np.all(np.diff(s.gps_time) >= 0)  # column by column in time
    assert np.all(np.isfinite(s.amplitude)) and np.all(s.amplitude > 0)


def _scan(n: int = 1000) -> TlsScan:
    rng = np.random.default_rng(0)
    return TlsScan(
        rng.uniform(-2500, 2500, (n, 3)),
        rng.uniform(0, 40, n).astype(np.float32),
        rng.uniform(-25, 0, n).astype(np.float32),
        np.sort(rng.uniform(4e8, 4.1e8, n)),
    )


def test_las_roundtrip_and_fixed_header(tmp_path):
    s = _scan()
    write_las(tmp_path / "a.las", s, dt.date(2024, 6, 1))
    las = laspy.read(tmp_path / "a.las")
    assert las.header.version.major == 1 and las.header.version.minor == 4
    assert las.header.point_format.id == 6
    assert las.header.creation_date == dt.date(2024, 6, 1)
    assert np.allclose(las.header.scales, 0.001)
    xyz = np.stack([las.x, las.y, las.z], axis=1)
    assert np.abs(xyz - s.xyz).max() <= 0.0005 + 1e-9
    assert np.allclose(las.amplitude, s.amplitude) and np.allclose(las.reflectance, s.reflectance)
    assert np.allclose(las.gps_time, s.gps_time)
    write_las(tmp_path / "b.las", s, dt.date(2024, 6, 1))
    assert (tmp_path / "a.las").read_bytes() == (tmp_path / "b.las").read_bytes()
    assert not list(tmp_path.glob(".*"))  # no temporary file left


def test_ply_roundtrip_with_trimesh(tmp_path):
    import trimesh

    s = _scan(50)
    write_ply(tmp_path / "s.ply", s)
    assert np.array_equal(read_ply_xyz(tmp_path / "s.ply"), s.xyz)
    cloud = trimesh.load(tmp_path / "s.ply")
    assert np.allclose(np.asarray(cloud.vertices), s.xyz)


def test_tripod_stands_beside_the_sensors_out_of_the_cameras_view_and_sees_most_of_it():
    from rig.geometry import invert
    from rig.sim import PRESETS
    from rig.sim.simulator import HFOV_DEG, build_world
    from rig.sim.vz2000 import _camera_view, _visible_fraction, place_tripod

    w = build_world(PRESETS["tiny"], 0)
    stop = w.traj.stops[0]
    mid = (stop.start_ns + stop.end_ns) // 2
    T_wv = w.traj.T_world_vehicle(mid)
    T_wl = T_wv @ w.T_vehicle_lidar
    window = (stop.start_ns, stop.end_ns)
    targets = _camera_view(w.caster, T_wl)
    assert len(targets) > 300  # the camera's view, sampled

    def placed(spots: int):
        T = place_tripod(np.random.default_rng(4), w.scene, w.caster, T_wv, T_wl, window, spots)
        return T, _visible_fraction(w.caster, T[:3, 3], targets)

    T, seen = placed(24)
    in_vehicle = (invert(T_wv) @ T)[:3, 3]
    x_lidar = w.T_vehicle_lidar[0, 3]
    assert x_lidar - 0.5 <= in_vehicle[0] <= x_lidar + 2.0
    assert 1.8 <= abs(in_vehicle[1]) <= 3.5
    ground = float(w.scene.street.ground_z(np.array(T[1, 3])))
    assert 1.75 <= T[2, 3] - ground <= 1.95  # head raised to about the camera's height
    assert np.degrees(np.arccos(T[2, 2])) < 0.3  # levelled
    # Outside the camera's horizontal field of view, legs (0.6 m) included.
    x_cam, _, z_cam = (invert(T_wv @ w.T_vehicle_cam) @ T)[:3, 3]
    assert z_cam <= 0 or np.degrees(np.arctan2(abs(x_cam) - 0.6, z_cam)) > HFOV_DEG / 2
    # The best of the spots tried: no worse than the first one, and most of the view.
    _, first = placed(1)
    assert seen >= first and seen > 0.85
