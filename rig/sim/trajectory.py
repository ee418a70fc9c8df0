"""The vehicle's drive: a smooth speed profile along the street with full stops at the stations,
a gentle lateral weave (mild yaw), pitch and roll from braking and cornering, and a little road
vibration while rolling. Static while stopped: the station windows are exactly still.

Times are int64 ns on the LiDAR clock (PTP, i.e. UTC); poses are `T_world_vehicle` (see
`rig.geometry` for the frames). The motion is tabulated on a 1 ms grid and interpolated
linearly, which is smooth far below any sensor's noise.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from rig.geometry import make_T, rotation_from_rpy

GRID_NS = 1_000_000
GRAVITY = 9.80665
MAX_ACCEL = 2.0  # m/s^2, peak of the smooth speed ramps


@dataclass(frozen=True)
class Stop:
    """A full stop: the vehicle is exactly still for t in [start_ns, end_ns]."""

    x_m: float
    start_ns: int
    end_ns: int


@dataclass(frozen=True)
class Trajectory:
    """The tabulated drive. Arrays are (K,) on the grid t0_ns + k * GRID_NS.

    xyz: (K, 3) metres, world; rpy: (K, 3) radians (roll, pitch, yaw) of `T_world_vehicle`;
    speed: (K,) m/s along the path.
    """

    t0_ns: int
    xyz: np.ndarray
    rpy: np.ndarray
    speed: np.ndarray
    stops: tuple[Stop, ...]

    @property
    def end_ns(self) -> int:
        return self.t0_ns + (len(self.speed) - 1) * GRID_NS

    @property
    def grid_ns(self) -> np.ndarray:
        return self.t0_ns + GRID_NS * np.arange(len(self.speed), dtype=np.int64)

    def _k(self, t_ns) -> np.ndarray:
        return (np.asarray(t_ns, np.int64) - self.t0_ns).astype(np.float64) / GRID_NS

    def sample(self, t_ns) -> tuple[np.ndarray, np.ndarray]:
        """(xyz (N, 3), rpy (N, 3)) at times t_ns (N,), linearly interpolated (clamped)."""
        k = np.atleast_1d(self._k(t_ns))
        grid = np.arange(len(self.speed), dtype=np.float64)
        xyz = np.stack([np.interp(k, grid, self.xyz[:, i]) for i in range(3)], axis=1)
        rpy = np.stack([np.interp(k, grid, self.rpy[:, i]) for i in range(3)], axis=1)
        return xyz, rpy

    @functools.cached_property
    def rotations(self) -> np.ndarray:
        """(K, 3, 3) `R_world_vehicle` on the grid."""
        return rotation_from_rpy(self.rpy[:, 0], self.rpy[:, 1], self.rpy[:, 2])

    def poses(self, t_ns) -> tuple[np.ndarray, np.ndarray]:
        """`T_world_vehicle` at times t_ns (N,): rotations (N, 3, 3) and translations (N, 3).

        Rotations are interpolated element-wise between the 1 ms grid samples: the vehicle turns
        by at most ~1e-4 rad in 1 ms, so the result is orthonormal to ~1e-9.
        """
        k = np.clip(np.atleast_1d(self._k(t_ns)), 0.0, len(self.speed) - 1.0)
        i = np.minimum(k.astype(np.int64), len(self.speed) - 2)
        a = (k - i)[:, None, None]
        R = self.rotations[i] * (1.0 - a) + self.rotations[i + 1] * a
        xyz, _ = self.sample(t_ns)
        return R, xyz

    def T_world_vehicle(self, t_ns: int) -> np.ndarray:
        R, p = self.poses(np.array([t_ns]))
        return make_T(R[0], p[0])


def _ramp(v0: float, v1: float, duration: float, t: np.ndarray) -> np.ndarray:
    """Speed going smoothly (raised cosine, zero acceleration at both ends) from v0 to v1."""
    return v0 + (v1 - v0) * 0.5 * (1.0 - np.cos(np.pi * np.clip(t / duration, 0.0, 1.0)))


def _segment(distance: float, cruise: float) -> list[tuple[float, float, float]]:
    """Speed phases (v_start, v_end, duration) of a drive of `distance` metres from rest to rest."""
    if distance <= 0:
        return []
    ramp_time = lambda v: np.pi * v / (2.0 * MAX_ACCEL)  # noqa: E731 - peak accel = MAX_ACCEL
    v = cruise
    if v * ramp_time(v) > distance:  # too short to reach cruising speed
        v = float(np.sqrt(2.0 * MAX_ACCEL * distance / np.pi))
    tr = ramp_time(v)
    cruise_time = (distance - v * tr) / v
    return [(0.0, v, tr), (v, v, cruise_time), (v, 0.0, tr)]


def plan_drive(
    rng: np.random.Generator,
    t0_ns: int,
    *,
    lead_in_m: float,
    station_gap_m: float,
    lead_out_m: float,
    n_stations: int,
    dwell_s: float,
    cruise_mps: float,
    lane_y: float,
) -> Trajectory:
    """Drive from x = 0: `lead_in_m` to the first station, `station_gap_m` between stations,
    `lead_out_m` after the last, standing still `dwell_s` at each station."""
    phases: list[tuple[float, float, float]] = []
    stop_phase: list[int] = []
    distances = [lead_in_m] + [station_gap_m] * (n_stations - 1)
    for k in range(n_stations):
        phases += _segment(distances[k], cruise_mps * rng.uniform(0.9, 1.1))
        stop_phase.append(len(phases))
        phases.append((0.0, 0.0, dwell_s))
    phases += _segment(lead_out_m, cruise_mps)
    phases.append((0.0, 0.0, 0.05))
    # tabulate speed on the grid; every phase boundary is rounded to the grid
    n_steps = [max(1, round(d * 1e9 / GRID_NS)) for _, _, d in phases]
    speed, accel = [np.zeros(1)], [np.zeros(1)]
    for (v0, v1, _), n in zip(phases, n_steps):
        t = np.arange(1, n + 1) * (GRID_NS * 1e-9)
        duration = n * GRID_NS * 1e-9
        speed.append(_ramp(v0, v1, duration, t))
        # the ramp's exact derivative: zero at both ends, so stops are still to the last sample
        accel.append((v1 - v0) * np.pi / (2.0 * duration) * np.sin(np.pi * t / duration))
    v = np.concatenate(speed)
    a = np.concatenate(accel)
    dt = GRID_NS * 1e-9
    s = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * dt)])
    starts = np.concatenate([[0], np.cumsum(n_steps)])
    stops = tuple(
        Stop(
            x_m=float(s[starts[i] + 1]),
            start_ns=int(t0_ns + starts[i] * GRID_NS),
            end_ns=int(t0_ns + starts[i + 1] * GRID_NS),
        )
        for i in stop_phase
    )
    xyz, rpy = _pose_along(rng, s, v, a, lane_y)
    return Trajectory(int(t0_ns), xyz, rpy, v, stops)


def _pose_along(rng, s: np.ndarray, v: np.ndarray, a_long: np.ndarray, lane_y: float):
    """Poses along the arc length s(t): lateral weave, attitude from the accelerations, and road
    vibration scaled by speed (zero when stopped)."""
    amp, wavelength, phase = (
        rng.uniform(0.12, 0.3),
        rng.uniform(35.0, 70.0),
        rng.uniform(0, 2 * np.pi),
    )
    k = 2 * np.pi / wavelength
    y = lane_y + amp * (np.sin(k * s + phase) - np.sin(phase))
    dy = amp * k * np.cos(k * s + phase)
    ddy = -amp * k * k * np.sin(k * s + phase)
    yaw = np.arctan(dy)
    a_lat = v * v * ddy / (1.0 + dy * dy) ** 1.5
    rolling = np.clip(v / 3.0, 0.0, 1.0)
    bumps = sum(
        a * np.sin(2 * np.pi * s / lam + p)
        for a, lam, p in zip(rng.uniform(0.001, 0.003, 3), (0.9, 2.3, 5.7), rng.uniform(0, 6, 3))
    )
    pitch = -0.011 * a_long + 0.0015 * rolling * np.sin(2 * np.pi * s / 3.1)
    roll = -0.008 * a_lat + 0.001 * rolling * np.sin(2 * np.pi * s / 4.3 + 1.0)
    z = rolling * bumps
    xyz = np.stack([s, y, z], axis=1)
    return xyz, np.stack([roll, pitch, yaw], axis=1)


def imu_readings(
    traj: Trajectory, T_vehicle_imu: np.ndarray, t_ns: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Ideal IMU readings at times t_ns (N,): gyro (N, 3) rad/s and specific force (N, 3) in g
    (gravity included: (0, 0, 1) when level and still), in the IMU's axes."""
    R_wv = traj.rotations
    dt = GRID_NS * 1e-9
    R_vi, p_vi = T_vehicle_imu[:3, :3], T_vehicle_imu[:3, 3]
    p_imu = traj.xyz + R_wv @ p_vi
    acc_world = np.gradient(np.gradient(p_imu, dt, axis=0), dt, axis=0)
    acc_world[:, 2] += GRAVITY
    R_wi = R_wv @ R_vi
    f_imu = np.einsum("kji,kj->ki", R_wi, acc_world) / GRAVITY
    # body rates from consecutive rotations: R_k^T R_{k+1} = exp(omega dt)
    rel = np.einsum("kji,kjl->kil", R_wi[:-1], R_wi[1:])
    vee = np.stack(
        [rel[:, 2, 1] - rel[:, 1, 2], rel[:, 0, 2] - rel[:, 2, 0], rel[:, 1, 0] - rel[:, 0, 1]], 1
    )
    omega = np.concatenate([vee, vee[-1:]]) / (2.0 * dt)
    k = (np.asarray(t_ns, np.int64) - traj.t0_ns).astype(np.float64) / GRID_NS
    grid = np.arange(len(traj.speed), dtype=np.float64)
    gyro = np.stack([np.interp(k, grid, omega[:, i]) for i in range(3)], axis=1)
    acc = np.stack([np.interp(k, grid, f_imu[:, i]) for i in range(3)], axis=1)
    return gyro, acc
