"""Rigid transforms (SE(3)) over numpy, and the frame conventions of the whole toolkit.

Conventions (written down here once; every other module refers to this docstring):

Transforms
    `T_a_b` is a (4, 4) float64 homogeneous matrix that maps the coordinates of a point given in
    frame b into frame a: `p_a = T_a_b @ p_b` (column vectors, `p` homogeneous). Hence
    `T_a_c = T_a_b @ T_b_c` (inner names cancel) and `invert(T_a_b) == T_b_a`. Equivalently, the
    columns of `T_a_b[:3, :3]` are frame b's axes expressed in frame a and `T_a_b[:3, 3]` is frame
    b's origin in frame a, so `T_world_vehicle` is also "the pose of the vehicle in the world".
    Rotations alone are (3, 3) `R_a_b` with the same meaning. Stacks are (..., 4, 4).

Frames of the rig
    lidar   The Livox Tele-15 point frame exactly as the sensor reports it: x forward (along the
            optical axis of the 14.5 x 16.2 degree field of view), y left, z up; metres.
    imu     The Livox built-in IMU. Its axes are the lidar's; its origin sits at
            (-84.7, -42.5, -35.3) mm in the lidar frame (Livox documentation).
    cam     The camera in the OpenCV optical convention: x right, y down, z forward (out of the
            lens), origin at the projection centre; metres. Pixels: u along x, v along y, pixel
            centres at integer coordinates (OpenCV), see `rig.camera`.
    tls     The Riegl VZ-2000 scanner's own frame (its SOCS/PRCS as exported); metres. Only
            rigid transforms relate it to the other frames (`T_lidar_tls` comes from ICP).
    vehicle The body frame of the moving platform carrying the rig: x forward, y left, z up (the
            same axis convention as the lidar); the sensors are bolted to it by fixed
            `T_vehicle_lidar`, `T_vehicle_cam`.
    world   A fixed, gravity-aligned frame (z up) in which a simulator places the scene and in
            which the trajectory is given as `T_world_vehicle(t)`.

    The camera-from-lidar extrinsic is `T_cam_lidar` (`p_cam = T_cam_lidar @ p_lidar`).
    `T_cam_lidar_nominal` is the pure axis swap between the two conventions (lidar x forward
    becomes camera z forward, lidar y left becomes camera -x, lidar z up becomes camera -y), the
    usual starting guess before calibration.

Angles
    Radians everywhere in the API, except in the names ending `_deg`. Roll, pitch and yaw are the
    rotations about the x, y and z axes of the parent frame, applied in that order (roll first):
    `R = Rz(yaw) @ Ry(pitch) @ Rx(roll)` (extrinsic x-y-z, i.e. intrinsic z-y'-x'' Tait-Bryan).
    A rotation vector (axis-angle) is `angle * unit_axis`.

Twists
    `exp_se3` / `log_se3` use 6-vectors `xi = (rho, phi)`: `phi` (last three) is the rotation
    vector, `rho` (first three) the translational part with `t = J(phi) @ rho`, J the left
    Jacobian of SO(3) (the Barfoot / Sophus ordering, translation first).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from rig.errors import RigError


class GeometryError(RigError):
    """A transform or rotation that is not what it should be (shape, finite values, rigidity)."""


# lidar x forward -> cam z; lidar y left -> cam -x; lidar z up -> cam -y.
_R_CAM_LIDAR_NOMINAL = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
T_cam_lidar_nominal = np.eye(4)
T_cam_lidar_nominal[:3, :3] = _R_CAM_LIDAR_NOMINAL
T_cam_lidar_nominal.setflags(write=False)

_SMALL_ANGLE = 1e-6


def make_T(R: npt.ArrayLike, t: npt.ArrayLike | None = None) -> np.ndarray:
    """Build a (..., 4, 4) float64 transform from rotations (..., 3, 3) and translations (..., 3)."""
    R = np.asarray(R, dtype=np.float64)
    t = np.zeros(R.shape[:-1]) if t is None else np.asarray(t, dtype=np.float64)
    shape = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros((*shape, 4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transform(s) (..., 4, 4), exact (transpose, not a general inverse)."""
    T = np.asarray(T, dtype=np.float64)
    R_t = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_T(R_t, -np.einsum("...ij,...j->...i", R_t, T[..., :3, 3]))


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Map points (N, 3) (or (..., 3)) from frame b into frame a with `T_a_b` (4, 4).

    float32 input stays float32 (the product runs in float32: LiDAR clouds are large and their
    millimetre precision is far above float32's); anything else comes back float64.
    """
    T = np.asarray(T)
    if T.shape != (4, 4):
        raise GeometryError(f"transform_points: expected a (4, 4) transform, got shape {T.shape}")
    points = np.asarray(points)
    if points.shape[-1:] != (3,):
        raise GeometryError(f"transform_points: expected points (N, 3), got shape {points.shape}")
    dtype = np.dtype(np.float32 if points.dtype == np.float32 else np.float64)
    R = T[:3, :3].astype(dtype)
    t = T[:3, 3].astype(dtype)
    return points.astype(dtype, copy=False) @ R.T + t


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices (..., 3, 3) of vectors (..., 3): `skew(a) @ b == cross(a, b)`."""
    v = np.asarray(v, dtype=np.float64)
    K = np.zeros((*v.shape[:-1], 3, 3))
    K[..., 0, 1], K[..., 0, 2] = -v[..., 2], v[..., 1]
    K[..., 1, 0], K[..., 1, 2] = v[..., 2], -v[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -v[..., 1], v[..., 0]
    return K


def rotation_from_rpy(roll, pitch, yaw) -> np.ndarray:
    """`Rz(yaw) @ Ry(pitch) @ Rx(roll)` (radians; scalars or equal-shape arrays) -> (..., 3, 3)."""
    angles = np.stack(np.broadcast_arrays(*(np.asarray(a, np.float64) for a in (roll, pitch, yaw))))
    flat = np.moveaxis(angles, 0, -1).reshape(-1, 3)
    # scipy's lower-case "xyz" is extrinsic: x first about the fixed axes, which is our roll-pitch-yaw.
    R = Rotation.from_euler("xyz", flat).as_matrix()
    return R.reshape(*angles.shape[1:], 3, 3)


def rpy_from_rotation(R: np.ndarray) -> np.ndarray:
    """Inverse of `rotation_from_rpy`: (..., 3, 3) -> (..., 3) as (roll, pitch, yaw), radians.

    Pitch lies in [-pi/2, pi/2]; roll and yaw in (-pi, pi]. At pitch = +-pi/2 (gimbal lock) the
    split between roll and yaw is arbitrary but the rotation is reproduced.
    """
    R = np.asarray(R, dtype=np.float64)
    flat = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_euler("xyz")
    return flat.reshape(*R.shape[:-2], 3)


def rotation_from_axis_angle(rotvec: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) (angle * unit axis, radians) -> rotations (..., 3, 3)."""
    rotvec = np.asarray(rotvec, dtype=np.float64)
    R = Rotation.from_rotvec(rotvec.reshape(-1, 3)).as_matrix()
    return R.reshape(*rotvec.shape[:-1], 3, 3)


def axis_angle_from_rotation(R: np.ndarray) -> np.ndarray:
    """Rotations (..., 3, 3) -> rotation vectors (..., 3) with angle in [0, pi]."""
    R = np.asarray(R, dtype=np.float64)
    rotvec = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec()
    return rotvec.reshape(*R.shape[:-2], 3)


def _left_jacobian(phi: np.ndarray) -> np.ndarray:
    """Left Jacobian of SO(3), (..., 3) -> (..., 3, 3), with a series near zero angle."""
    theta = np.linalg.norm(phi, axis=-1)[..., None, None]
    K = skew(phi)
    small = theta < _SMALL_ANGLE
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    b = np.where(small, 1.0 / 6.0 - theta**2 / 120.0, (safe - np.sin(safe)) / safe**3)
    return np.eye(3) + a * K + b * (K @ K)


def exp_se3(xi: np.ndarray) -> np.ndarray:
    """Twists (..., 6) = (rho, phi) -> transforms (..., 4, 4) (see the module docstring)."""
    xi = np.asarray(xi, dtype=np.float64)
    if xi.shape[-1:] != (6,):
        raise GeometryError(f"exp_se3: expected twists (..., 6), got shape {xi.shape}")
    rho, phi = xi[..., :3], xi[..., 3:]
    t = np.einsum("...ij,...j->...i", _left_jacobian(phi), rho)
    return make_T(rotation_from_axis_angle(phi), t)


def log_se3(T: np.ndarray) -> np.ndarray:
    """Transforms (..., 4, 4) -> twists (..., 6) = (rho, phi), rotation angle in [0, pi]."""
    T = np.asarray(T, dtype=np.float64)
    phi = axis_angle_from_rotation(T[..., :3, :3])
    # J is invertible for angles below 2 pi, and the rotation vector's angle is at most pi.
    rho = np.linalg.solve(_left_jacobian(phi), T[..., :3, 3][..., None])[..., 0]
    return np.concatenate([rho, phi], axis=-1)


def _rotation_part(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    return T[..., :3, :3] if T.shape[-2:] == (4, 4) else T


def rotation_angle_deg(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray | float:
    """Angle (degrees) of the rotation between two poses (or rotations), i.e. of `R_a^T R_b`.

    Accepts (..., 4, 4) transforms or (..., 3, 3) rotations; uses atan2 so that small angles keep
    their precision (arccos of the trace loses it below ~1e-4 rad).
    """
    R = np.swapaxes(_rotation_part(T_a), -1, -2) @ _rotation_part(T_b)
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    vee = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1
    )
    sin = np.linalg.norm(vee, axis=-1) / 2.0
    angle = np.degrees(np.arctan2(sin, cos))
    return float(angle) if np.ndim(angle) == 0 else angle


def translation_error_m(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray | float:
    """Distance (metres) between the translations of two poses: `|t_a - t_b|`.

    This is also the translation norm of `invert(T_a) @ T_b` (the relative pose).
    """
    T_a, T_b = np.asarray(T_a, np.float64), np.asarray(T_b, np.float64)
    d = np.linalg.norm(T_a[..., :3, 3] - T_b[..., :3, 3], axis=-1)
    return float(d) if np.ndim(d) == 0 else d


def interpolate_pose(T0: np.ndarray, T1: np.ndarray, alpha) -> np.ndarray:
    """Poses between `T0` (alpha = 0) and `T1` (alpha = 1): rotation slerp, translation lerp.

    `alpha` is a scalar (returns (4, 4)) or an array of shape (K,) (returns (K, 4, 4)); values
    outside [0, 1] extrapolate along the same constant-rate motion.
    """
    T0, T1 = as_transform(T0, "T0"), as_transform(T1, "T1")
    a = np.asarray(alpha, dtype=np.float64)
    flat = a.reshape(-1)
    delta = axis_angle_from_rotation(T0[:3, :3].T @ T1[:3, :3])
    R = T0[:3, :3] @ rotation_from_axis_angle(flat[:, None] * delta)
    t = (1.0 - flat)[:, None] * T0[:3, 3] + flat[:, None] * T1[:3, 3]
    T = make_T(R, t)
    return T[0] if a.ndim == 0 else T.reshape(*a.shape, 4, 4)


def _random_unit(rng: np.random.Generator) -> np.ndarray:
    while True:
        v = rng.normal(size=3)
        n = np.linalg.norm(v)
        if n > 1e-9:
            return v / n


def random_perturbation(rng: np.random.Generator, trans_m: float, rot_deg: float) -> np.ndarray:
    """A transform whose translation has norm exactly `trans_m` (metres) and whose rotation has
    angle exactly `rot_deg` (degrees), both along uniformly random directions."""
    if not (np.isfinite(trans_m) and np.isfinite(rot_deg)) or trans_m < 0 or rot_deg < 0:
        raise GeometryError(
            f"random_perturbation: expected finite non-negative sizes, got {trans_m} m, {rot_deg} deg"
        )
    R = rotation_from_axis_angle(np.radians(rot_deg) * _random_unit(rng))
    return make_T(R, trans_m * _random_unit(rng))


def is_rigid(T, tol: float = 1e-6) -> bool:
    """True if `T` is a finite (4, 4) rigid transform: orthonormal rotation with det +1 and the
    bottom row (0, 0, 0, 1), each within `tol`."""
    return _rigidity_problem(T, tol) is None


def _rigidity_problem(T, tol: float) -> str | None:
    try:
        T = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError):
        return "not a numeric array"
    if T.shape != (4, 4):
        return f"shape {T.shape}, expected (4, 4)"
    if not np.all(np.isfinite(T)):
        return "non-finite values"
    if np.max(np.abs(T[3] - [0.0, 0.0, 0.0, 1.0])) > tol:
        return f"bottom row {T[3].tolist()}, expected [0, 0, 0, 1]"
    R = T[:3, :3]
    err = np.max(np.abs(R.T @ R - np.eye(3)))
    if err > tol:
        return f"rotation part not orthonormal (max |R^T R - I| = {err:.3g} > {tol:g})"
    det = np.linalg.det(R)
    if abs(det - 1.0) > tol:
        return f"rotation part has determinant {det:.6g}, expected +1 (a reflection?)"
    return None


def as_transform(x, name: str = "transform", tol: float = 1e-6) -> np.ndarray:
    """Validate `x` (array-like, e.g. nested lists from YAML) as a rigid (4, 4) transform and
    return it as a fresh float64 array; raise GeometryError naming `name` otherwise."""
    problem = _rigidity_problem(x, tol)
    if problem is not None:
        raise GeometryError(f"{name}: expected a rigid (4, 4) transform, got {problem}")
    return np.array(x, dtype=np.float64)
