"""The camera renderer: rays through the distorted pixel grid, z-depth, images."""

from __future__ import annotations

import numpy as np
import pytest

from rig.camera import Intrinsics, project
from rig.geometry import T_cam_lidar_nominal, invert, make_T
from rig.sim.camera import CameraRig, expose, render
from rig.sim.meshes import PartBuilder
from rig.sim.raycast import Caster
from rig.sim.scene import build_street

K = Intrinsics(160, 120, 150.0, 150.5, 80.3, 59.1, (-0.09, 0.02, 0.001, -0.0005, 0.0))


@pytest.fixture(scope="module")
def scene():
    return build_street(np.random.default_rng(0), 40.0)


def _plane_caster(z: float) -> Caster:
    """A big wall at x = z in the world, which the camera below faces."""
    b = PartBuilder("facade", "concrete")
    b.add_quads([[z, -100.0, -100.0]], [[0, 200.0, 0]], [[0, 0, 200.0]], b.new_object())
    return Caster((b.build(),))


def test_depth_of_a_fronto_parallel_wall_is_its_distance(scene):
    cam = CameraRig.make(K)
    T_world_cam = invert(T_cam_lidar_nominal)  # camera at the origin looking along world +x
    r = render(cam, _plane_caster(12.5), scene, T_world_cam, 0, np.random.default_rng(0))
    assert r.image.shape == (120, 160, 3) and r.image.dtype == np.uint8
    assert r.depth.dtype == np.float32
    assert np.allclose(r.depth, 12.5, atol=2e-4)  # z-depth, not range, at every pixel
    assert np.all(r.moving == -1)


def test_pixels_see_where_the_distortion_model_projects(scene):
    """A point hit through pixel (u, v) projects back onto (u, v) with the same intrinsics:
    the images carry exactly the distortion written to rig.yaml."""
    cam = CameraRig.make(K)
    T_world_cam = make_T(np.eye(3), [5.0, -1.6, 1.5]) @ invert(T_cam_lidar_nominal)
    r = render(cam, Caster(scene.parts), scene, T_world_cam, 0, np.random.default_rng(0))
    v, u = np.mgrid[0 : K.height, 0 : K.width]
    ok = r.depth > 0
    pts_cam = cam.rays.reshape(K.height, K.width, 3)[ok] * r.depth[ok, None]
    uv = project(K, pts_cam).uv
    assert np.abs(uv[:, 0] - u[ok]).max() < 1e-3 and np.abs(uv[:, 1] - v[ok]).max() < 1e-3
    assert 0.02 < (~ok).mean() < 0.6  # some sky, mostly street
    assert r.image[~ok].mean() > r.image[ok].mean()  # the sky is brighter than the street


def test_exposure_noise_and_clipping():
    flat = np.full((10000, 3), 0.5, np.float32)
    a = expose(flat, np.random.default_rng(1)).astype(float)
    b = expose(flat, np.random.default_rng(2)).astype(float)
    assert 0.5 < a.std() < 5.0  # shot + read noise of a few grey levels
    assert a.mean() != b.mean()  # exposure jitter between frames
    assert expose(np.full((4, 3), 50.0, np.float32), np.random.default_rng(0)).min() == 255
    dark = expose(np.zeros((1000, 3), np.float32), np.random.default_rng(0))
    assert dark.mean() < 3.0 and dark.max() < 20
