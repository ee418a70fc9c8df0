"""SE(3) helpers: round trips on random poses, conventions, metrics, validation."""

from __future__ import annotations

import numpy as np
import pytest

from rig import geometry as g
from rig.errors import RigError


def _random_poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    R = g.rotation_from_axis_angle(rng.normal(size=(n, 3)))
    return g.make_T(R, rng.normal(scale=5.0, size=(n, 3)))


def test_make_T_and_invert_round_trip():
    T = _random_poses(50)
    assert np.allclose(T @ g.invert(T), np.eye(4), atol=1e-12)
    assert np.allclose(g.invert(T) @ T, np.eye(4), atol=1e-12)
    assert np.allclose(g.invert(g.invert(T)), T, atol=1e-12)
    assert np.allclose(g.invert(T[3]), np.linalg.inv(T[3]), atol=1e-12)
    assert g.make_T(np.eye(3)).tolist() == np.eye(4).tolist()


def test_transform_points_follows_T_a_b_convention():
    T_a_b, T_b_c = _random_poses(2, seed=1)
    p_c = np.random.default_rng(2).normal(size=(20, 3))
    p_b = g.transform_points(T_b_c, p_c)
    p_a = g.transform_points(T_a_b, p_b)
    assert np.allclose(p_a, g.transform_points(T_a_b @ T_b_c, p_c), atol=1e-12)
    homogeneous = (T_a_b @ T_b_c @ np.c_[p_c, np.ones(20)].T).T[:, :3]
    assert np.allclose(p_a, homogeneous, atol=1e-12)
    assert np.allclose(g.transform_points(g.invert(T_b_c), p_b), p_c, atol=1e-12)


def test_transform_points_keeps_float32_and_promotes_others():
    T = _random_poses(1)[0]
    p32 = np.random.default_rng(3).normal(size=(100, 3)).astype(np.float32)
    out = g.transform_points(T, p32)
    assert out.dtype == np.float32
    assert np.allclose(out, g.transform_points(T, p32.astype(np.float64)), atol=1e-4)
    assert g.transform_points(T, np.ones((4, 3), dtype=np.int32)).dtype == np.float64
    assert g.transform_points(T, np.zeros((0, 3), np.float32)).shape == (0, 3)


def test_transform_points_rejects_bad_shapes():
    with pytest.raises(g.GeometryError, match=r"expected points \(N, 3\)"):
        g.transform_points(np.eye(4), np.zeros((5, 2)))
    with pytest.raises(g.GeometryError, match=r"expected a \(4, 4\) transform"):
        g.transform_points(np.eye(3), np.zeros((5, 3)))


def test_nominal_lidar_to_camera_axis_swap():
    T = g.T_cam_lidar_nominal
    assert g.is_rigid(T)
    forward, left, up = np.eye(3)
    cam = g.transform_points(T, np.stack([forward, left, up]))
    assert np.allclose(cam, [[0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # z fwd, x right, y down
    assert not T.flags.writeable


def test_rpy_order_and_round_trip():
    a = 0.3
    c, s = np.cos(a), np.sin(a)
    assert np.allclose(g.rotation_from_rpy(a, 0, 0), [[1, 0, 0], [0, c, -s], [0, s, c]])
    assert np.allclose(g.rotation_from_rpy(0, a, 0), [[c, 0, s], [0, 1, 0], [-s, 0, c]])
    assert np.allclose(g.rotation_from_rpy(0, 0, a), [[c, -s, 0], [s, c, 0], [0, 0, 1]])
    r, p, y = 0.1, -0.4, 2.0
    expected = (
        g.rotation_from_rpy(0, 0, y) @ g.rotation_from_rpy(0, p, 0) @ g.rotation_from_rpy(r, 0, 0)
    )
    assert np.allclose(g.rotation_from_rpy(r, p, y), expected)
    rng = np.random.default_rng(4)
    rpy = rng.uniform([-np.pi, -1.5, -np.pi], [np.pi, 1.5, np.pi], size=(200, 3))
    R = g.rotation_from_rpy(rpy[:, 0], rpy[:, 1], rpy[:, 2])
    assert R.shape == (200, 3, 3)
    assert np.allclose(g.rpy_from_rotation(R), rpy, atol=1e-9)


def test_axis_angle_round_trip():
    rng = np.random.default_rng(5)
    axes = rng.normal(size=(100, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    rotvec = axes * rng.uniform(0, np.pi - 1e-3, size=(100, 1))
    R = g.rotation_from_axis_angle(rotvec)
    assert np.allclose(g.axis_angle_from_rotation(R), rotvec, atol=1e-9)
    assert np.allclose(R @ axes[:, :, None], axes[:, :, None])  # the axis is fixed


def test_exp_log_round_trip_and_small_angles():
    T = _random_poses(100, seed=6)
    assert np.allclose(g.exp_se3(g.log_se3(T)), T, atol=1e-10)
    rng = np.random.default_rng(7)
    xi = np.c_[rng.normal(size=(50, 3)), rng.normal(scale=1e-8, size=(50, 3))]
    assert np.allclose(g.log_se3(g.exp_se3(xi)), xi, atol=1e-12)
    xi = np.c_[rng.normal(size=(50, 3)), rng.normal(size=(50, 3))]
    xi[:, 3:] *= (2.5 / np.linalg.norm(xi[:, 3:], axis=1))[:, None]
    assert np.allclose(g.log_se3(g.exp_se3(xi)), xi, atol=1e-9)


def test_exp_of_pure_rotation_and_pure_translation():
    assert np.allclose(g.exp_se3([1.0, 2.0, 3.0, 0, 0, 0]), g.make_T(np.eye(3), [1, 2, 3]))
    T = g.exp_se3([0, 0, 0, 0, 0, np.pi / 2])
    assert np.allclose(T, g.make_T(g.rotation_from_rpy(0, 0, np.pi / 2)))
    # A screw motion: constant rate rotation about z while moving along x traces an arc.
    T = g.exp_se3([1.0, 0, 0, 0, 0, np.pi])
    assert np.allclose(T[:3, 3], [0.0, 2.0 / np.pi, 0.0])
    with pytest.raises(g.GeometryError, match=r"expected twists"):
        g.exp_se3(np.zeros(5))


def test_rotation_angle_and_translation_error():
    rng = np.random.default_rng(8)
    T0 = _random_poses(1, seed=9)[0]
    for trans, rot in [(0.0, 0.0), (0.05, 0.01), (1.5, 30.0), (2.0, 179.0)]:
        D = g.random_perturbation(rng, trans, rot)
        assert g.rotation_angle_deg(np.eye(4), D) == pytest.approx(rot, abs=1e-9)
        assert g.translation_error_m(np.eye(4), D) == pytest.approx(trans, abs=1e-12)
        T1 = T0 @ D
        assert g.rotation_angle_deg(T0, T1) == pytest.approx(rot, abs=1e-7)
        assert g.translation_error_m(T0, T1) == pytest.approx(
            np.linalg.norm((g.invert(T0) @ T1)[:3, 3])
        )
    assert g.rotation_angle_deg(np.eye(3), g.rotation_from_rpy(0, 0, 1e-7)) == pytest.approx(
        np.degrees(1e-7), rel=1e-6
    )
    stack = g.rotation_angle_deg(np.broadcast_to(np.eye(4), (3, 4, 4)), _random_poses(3))
    assert stack.shape == (3,)


def test_random_perturbation_directions_vary_and_validate():
    rng = np.random.default_rng(10)
    D = np.stack([g.random_perturbation(rng, 1.0, 5.0) for _ in range(20)])
    assert np.linalg.matrix_rank(D[:, :3, 3]) == 3
    assert all(g.is_rigid(d) for d in D)
    with pytest.raises(g.GeometryError, match="non-negative"):
        g.random_perturbation(rng, -1.0, 5.0)


def test_interpolate_pose_endpoints_midpoint_and_vectorised():
    T0, T1 = _random_poses(2, seed=11)
    assert np.allclose(g.interpolate_pose(T0, T1, 0.0), T0, atol=1e-12)
    assert np.allclose(g.interpolate_pose(T0, T1, 1.0), T1, atol=1e-12)
    mid = g.interpolate_pose(T0, T1, 0.5)
    assert np.allclose(mid[:3, 3], (T0[:3, 3] + T1[:3, 3]) / 2)
    total = g.rotation_angle_deg(T0, T1)
    assert g.rotation_angle_deg(T0, mid) == pytest.approx(total / 2, abs=1e-9)
    assert g.rotation_angle_deg(mid, T1) == pytest.approx(total / 2, abs=1e-9)
    alphas = np.linspace(0, 1, 7)
    Ts = g.interpolate_pose(T0, T1, alphas)
    assert Ts.shape == (7, 4, 4)
    for a, T in zip(alphas, Ts):
        assert np.allclose(T, g.interpolate_pose(T0, T1, a))
        assert g.rotation_angle_deg(T0, T) == pytest.approx(a * total, abs=1e-9)


def test_is_rigid_and_as_transform():
    T = _random_poses(1, seed=12)[0]
    assert g.is_rigid(T)
    out = g.as_transform(T.tolist(), "T_cam_lidar")
    assert out.dtype == np.float64 and np.array_equal(out, T)
    reflect = T.copy()
    reflect[:3, 0] *= -1
    scaled = T.copy()
    scaled[:3, :3] *= 1.01
    bad_row = T.copy()
    bad_row[3, 0] = 0.1
    nan = T.copy()
    nan[0, 3] = np.nan
    cases = [
        (np.eye(3), r"shape \(3, 3\)"),
        (reflect, "determinant"),
        (scaled, "not orthonormal"),
        (bad_row, "bottom row"),
        (nan, "non-finite"),
        ("not a matrix", "numeric array"),
    ]
    for x, message in cases:
        assert not g.is_rigid(x)
        with pytest.raises(g.GeometryError, match=f"T_cam_lidar: expected a rigid.*{message}"):
            g.as_transform(x, "T_cam_lidar")
    assert issubclass(g.GeometryError, RigError)


def test_skew_is_the_cross_product():
    a, b = np.random.default_rng(13).normal(size=(2, 3))
    assert np.allclose(g.skew(a) @ b, np.cross(a, b))
