"""The Livox Tele-15: scan pattern, measurement model and packets.

Scan pattern: a Risley-prism pair, i.e. the sum of two deflection vectors rotating in opposite
directions at incommensurate rates (a rosette that never repeats), mapped onto a rounded
14.5 x 16.2 degree rectangle; six lasers fire in turn, each 0.33 degrees below the previous one,
one point every 4160 ns (240,000 points/s). About 97 % of 0.2-degree cells (all 0.3-degree cells)
of the field of view hold a point after 0.1 s.

Measurement: every point is cast from the LiDAR pose at its own time stamp (motion during the
sweep is real). A return needs enough signal, S = rho cos(incidence) exp(-alpha r) / r^2, with
the threshold and the air's extinction fitted to the specification (50 % detection at about
500 m on 80 % targets and 320 m on 10 % targets); nothing closer than 3 m. Range noise is 2 cm
(1 sigma) up to 70 m on a 10 % target and grows as the signal weakens (4 cm at 120 m). Returns
carry reflectivity 0..150 (diffuse, 150 = 100 %) or 151..255 (retro-reflectors) and tag 0x10
(return 1), a few 0x18 (intensity-noise flag, as in the real capture); no-return slots are
(0, 0, 0) with reflectivity and tag 0. Packets are data type 2, 96 points every 399,360 ns,
stamped with the time of their first point (PTP ns or the GPS UTC struct), with the status word
the real unit sends; IMU packets (type 6) at 200 Hz carry gyro (rad/s) and specific force (g).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from rig.geometry import T_cam_lidar_nominal, invert, make_T, rotation_from_rpy
from rig.livox import (
    DATA_TYPES,
    LidarStatus,
    TimestampType,
    cartesian_samples,
    encode_packets,
    imu_samples,
)
from rig.sim.presets import rng_for
from rig.sim.raycast import Caster, surface_albedo
from rig.sim.scene import Scene
from rig.sim.trajectory import Trajectory, imu_readings
from rig.timebase import ns_to_gps_stamp

POINT_INTERVAL_NS = DATA_TYPES[2].point_interval_ns  # 4160
POINTS_PER_PACKET = DATA_TYPES[2].points_per_packet  # 96
PACKET_INTERVAL_NS = POINT_INTERVAL_NS * POINTS_PER_PACKET  # 399,360
IMU_INTERVAL_NS = 5_000_000  # 200 Hz
T_LIDAR_IMU = np.eye(4)
T_LIDAR_IMU[:3, 3] = (-0.0847, -0.0425, -0.0353)  # Livox documentation

TAG_NORMAL = 0x10  # return 1, no noise flags
TAG_INTENSITY_NOISE = 0x18  # return 1, intensity-noise moderate confidence

# The real Tele-15's status word (PTP synchronised, dirty and fan warnings, system warning), and
# the same unit synchronised by PPS + GPRMC instead.
STATUS_PTP = 0x40006840
STATUS_GPS = LidarStatus(0, 0, 0, 1, 0, 1, 0, 1, 0, 0, 2, 1).to_word()


@dataclass(frozen=True)
class Tele15Model:
    """Parameters of the scan pattern and of the measurement model (angles in degrees)."""

    f1_hz: float = 263.7  # prism rotation rates (opposite senses)
    f2_hz: float = 97.1
    phase: float = 0.7  # radians, of the second prism against the first
    squircle: float = 3.0  # exponent of the rounded-rectangle outline
    half_az_deg: float = 7.25  # half the field of view, across
    half_el_deg: float = 8.1  # half the field of view, up and down
    n_lasers: int = 6  # beams fired together, stacked in elevation
    laser_step_deg: float = 0.33  # between neighbouring beams
    min_range_m: float = 3.0
    range_sigma_m: float = 0.02
    sigma_ref_signal: float = 1.29e-5  # signal of a 10 % target at 70 m: noise grows below it
    extinction_per_m: float = 0.0066  # two-way, fitted with the threshold to the spec ranges
    signal_threshold: float = 1.18e-7  # 50 % detection
    threshold_softness: float = 0.25  # in ln(signal)
    angle_sigma_deg: float = 0.01
    beam_divergence_rad: float = 0.0021  # 0.12 degrees, the wide axis
    noise_tag_rate: float = 0.0015
    false_alarm_rate: float = 1e-4

    def pattern_deg(self, t_s: np.ndarray, laser: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(azimuth, elevation) degrees of the beams fired at pattern times t_s (N,) float64
        seconds since power-on by lasers laser (N,) in 0..5. Azimuth is positive to the left."""
        p = 0.5 * np.exp(2j * np.pi * self.f1_hz * t_s) + 0.5 * np.exp(
            -2j * np.pi * self.f2_hz * t_s + 1j * self.phase
        )
        ang = np.angle(p)
        n = self.squircle
        p = p * (np.abs(np.cos(ang)) ** n + np.abs(np.sin(ang)) ** n) ** (-1.0 / n)
        spread = 0.5 * self.laser_step_deg * (self.n_lasers - 1)
        az = self.half_az_deg * p.real
        el = (self.half_el_deg - spread) * p.imag + (spread - self.laser_step_deg * laser)
        return az, el

    def directions(self, t_s: np.ndarray, laser: np.ndarray) -> np.ndarray:
        """Unit beam directions (N, 3) float64 in the LiDAR frame (x forward, y left, z up)."""
        az, el = np.radians(self.pattern_deg(t_s, laser))
        ce = np.cos(el)
        return np.stack([ce * np.cos(az), ce * np.sin(az), np.sin(el)], axis=1)

    def signal(self, range_m: np.ndarray, reflectance: np.ndarray) -> np.ndarray:
        """Relative echo strength of diffuse targets of effective reflectance rho cos(incidence)."""
        r = np.maximum(range_m, 1e-3)
        return reflectance * np.exp(-self.extinction_per_m * r) / (r * r)

    def detection_probability(self, range_m: np.ndarray, reflectance: np.ndarray) -> np.ndarray:
        s = np.maximum(self.signal(range_m, reflectance), 1e-30)
        z = (np.log(s) - np.log(self.signal_threshold)) / self.threshold_softness
        return 1.0 / (1.0 + np.exp(-np.clip(z, -50, 50)))

    def range_sigma(self, range_m: np.ndarray, reflectance: np.ndarray) -> np.ndarray:
        s = np.maximum(self.signal(range_m, reflectance), 1e-30)
        return np.minimum(
            self.range_sigma_m * np.sqrt(np.maximum(1.0, self.sigma_ref_signal / s)), 0.3
        )


@dataclass(frozen=True)
class LidarChunk:
    """Encoded packets of a stretch of time, each kind in time order.

    point_rows: (P, 1362) uint8 type-2 datagrams with their true send times point_times_ns (P,);
    imu_rows: (Q, 42) uint8 type-6 datagrams with imu_times_ns (Q,). n_returns: real returns.
    """

    point_rows: np.ndarray
    point_times_ns: np.ndarray
    imu_rows: np.ndarray
    imu_times_ns: np.ndarray
    n_returns: int


@dataclass(frozen=True)
class LidarSetup:
    """Everything the stream needs besides the scene."""

    model: Tele15Model
    T_vehicle_lidar: np.ndarray
    start_ns: int  # first packet
    end_ns: int
    power_on_ns: int  # pattern phase origin
    timestamp_type: int  # TimestampType.PTP or TimestampType.GPS
    seed: int
    chunk_packets: int = 626  # ~0.25 s


def _raw_stamps(stamps_ns: np.ndarray, timestamp_type: int) -> np.ndarray:
    if timestamp_type == TimestampType.GPS:
        return ns_to_gps_stamp(stamps_ns)
    return stamps_ns.astype(np.uint64)


def n_packets(setup: LidarSetup) -> int:
    return int((setup.end_ns - setup.start_ns) // PACKET_INTERVAL_NS)


def lidar_poses(traj: Trajectory, T_vehicle_lidar: np.ndarray, t_ns: np.ndarray):
    """`T_world_lidar` at times t_ns (N,): rotations (N, 3, 3), translations (N, 3)."""
    R_wv, p_wv = traj.poses(t_ns)
    R_vl, t_vl = T_vehicle_lidar[:3, :3], T_vehicle_lidar[:3, 3]
    R_wl = np.einsum("nij,jk->nik", R_wv, R_vl)
    p_wl = p_wv + np.einsum("nij,j->ni", R_wv, t_vl)
    return R_wl, p_wl


def measure(
    model: Tele15Model,
    caster: Caster,
    scene: Scene,
    R_wl: np.ndarray,
    p_wl: np.ndarray,
    dirs_l: np.ndarray,
    t_ns: np.ndarray,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Measure N beams: xyz (N, 3) float64 metres in the LiDAR frame at each beam's time
    ((0, 0, 0) for no return), reflectivity (N,) uint8, tag (N,) uint8."""
    n = len(t_ns)
    d_w = np.einsum("nij,nj->ni", R_wl, dirs_l)
    hits = caster.cast(p_wl.astype(np.float32), d_w.astype(np.float32), t_ns)
    r = np.where(hits.hit, hits.t, 0.0).astype(np.float64)
    footprint = (r * model.beam_divergence_rad + 0.01).astype(np.float32)
    _, nir, flags = surface_albedo(caster, hits, footprint, scene.markings)
    cos_i = np.clip(-np.einsum("ij,ij->i", hits.normal, d_w.astype(np.float32)), 0.0, 1.0)
    retro = (flags & 2).astype(bool)
    rho = np.where(retro, 3.0, nir * cos_i)
    p_det = model.detection_probability(r, rho)
    u = rng.random((n, 4))
    ok = hits.hit & (r >= model.min_range_m) & (u[:, 0] < p_det)
    sigma = model.range_sigma(r, rho)
    r_meas = r + sigma * rng.standard_normal(n)
    # the reported direction carries the encoder's small angular error
    jitter = np.radians(model.angle_sigma_deg) * rng.standard_normal((n, 3))
    d_rep = dirs_l + jitter
    d_rep /= np.linalg.norm(d_rep, axis=1, keepdims=True)
    refl_diffuse = 150.0 * nir * np.power(cos_i, 0.8) * (1.0 + 0.05 * rng.standard_normal(n))
    refl_retro = 151.0 + 104.0 * cos_i * (0.7 + 0.3 * u[:, 1])
    refl = np.clip(np.round(np.where(retro, refl_retro, refl_diffuse)), 0, 255)
    refl = np.where(retro, refl, np.minimum(refl, 150))
    # dust and electronics: rare spurious echoes in front of the true surface
    false = (u[:, 2] < model.false_alarm_rate) & ~(ok & (r < model.min_range_m + 1.0))
    far = np.where(ok, np.minimum(r, 60.0), 60.0)
    r_meas = np.where(false, model.min_range_m + (far - model.min_range_m) * u[:, 3], r_meas)
    ok = ok | false
    weak = np.clip(
        np.log(model.sigma_ref_signal / np.maximum(model.signal(r, rho), 1e-30)), 0, None
    )
    noisy = false | (u[:, 1] < model.noise_tag_rate * (1.0 + weak))
    tag = np.where(noisy, TAG_INTENSITY_NOISE, TAG_NORMAL)
    refl = np.where(false, np.minimum(refl, 4), refl)
    xyz = np.where(ok[:, None], d_rep * r_meas[:, None], 0.0)
    return xyz, np.where(ok, refl, 0).astype(np.uint8), np.where(ok, tag, 0).astype(np.uint8)


def stream(
    setup: LidarSetup, caster: Caster, scene: Scene, traj: Trajectory, rng: np.random.Generator
) -> Iterator[LidarChunk]:
    """The Tele-15's point and IMU packets from setup.start_ns to setup.end_ns, chunk by chunk."""
    model = setup.model
    total = n_packets(setup)
    status = STATUS_GPS if setup.timestamp_type == TimestampType.GPS else STATUS_PTP
    imu_rng = rng_for(setup.seed, "imu")
    gyro_bias = imu_rng.normal(0.0, 0.002, 3)
    acc_bias = imu_rng.normal(0.0, 0.008, 3)
    n_imu = int((setup.end_ns - setup.start_ns) // IMU_INTERVAL_NS)
    imu_offset = int(imu_rng.integers(0, IMU_INTERVAL_NS))
    imu_t = (
        setup.start_ns
        + imu_offset
        + IMU_INTERVAL_NS * np.arange(n_imu, dtype=np.int64)
        + np.round(imu_rng.normal(0, 20_000, n_imu)).astype(np.int64)
    )
    T_vehicle_imu = setup.T_vehicle_lidar @ T_LIDAR_IMU
    gyro_all, acc_all = imu_readings(traj, T_vehicle_imu, imu_t)
    gyro_all = gyro_all + gyro_bias + imu_rng.normal(0.0, 0.0015, gyro_all.shape)
    acc_all = acc_all + acc_bias + imu_rng.normal(0.0, 0.004, acc_all.shape)
    for k0 in range(0, total, setup.chunk_packets):
        k1 = min(total, k0 + setup.chunk_packets)
        pk = np.arange(k0, k1, dtype=np.int64)
        t_pkt = setup.start_ns + pk * PACKET_INTERVAL_NS
        t_pts = (t_pkt[:, None] + POINT_INTERVAL_NS * np.arange(POINTS_PER_PACKET)).ravel()
        laser = np.tile(np.arange(POINTS_PER_PACKET) % model.n_lasers, len(pk))
        dirs_l = model.directions((t_pts - setup.power_on_ns) * 1e-9, laser)
        R_wl, p_wl = lidar_poses(traj, setup.T_vehicle_lidar, t_pts)
        xyz, refl, tag = measure(model, caster, scene, R_wl, p_wl, dirs_l, t_pts, rng)
        samples = cartesian_samples(2, xyz, refl, tag)
        # the PTP servo nudges the clock now and then by one step of 1480 ns (drawn in GPS mode
        # too, so that both modes measure the same points; PPS-disciplined stamps are not nudged)
        servo = np.where(rng.random(len(pk)) < 0.01, rng.choice([-1480, 1480], len(pk)), 0)
        servo[1:][servo[:-1] != 0] = 0  # one nudge at a time: spacing stays within +-1480 ns
        if setup.timestamp_type != TimestampType.PTP:
            servo[:] = 0
        stamps = _raw_stamps(t_pkt + servo, setup.timestamp_type)
        rows = encode_packets(
            2, samples, stamps, status=status, timestamp_type=setup.timestamp_type
        )
        lo, hi = t_pkt[0], t_pkt[-1] + PACKET_INTERVAL_NS
        sel = (imu_t >= lo) & (imu_t < hi)
        ti = imu_t[sel]
        gyro, acc = gyro_all[sel], acc_all[sel]
        imu_rows = encode_packets(
            6,
            imu_samples(gyro.astype(np.float32), acc.astype(np.float32)),
            _raw_stamps(ti, setup.timestamp_type),
            status=status,
            timestamp_type=setup.timestamp_type,
        )
        n_ret = int(np.count_nonzero(np.any(xyz != 0.0, axis=1)))
        yield LidarChunk(rows, t_pkt, imu_rows, ti, n_ret)


def mounting(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(T_vehicle_lidar, T_vehicle_cam): the Tele-15 at the front of the roof, looking ahead and
    1.5 degrees down; the camera 10 cm to its right and a little lower, nominally aligned with it
    (axis swap) to within about a degree."""
    R_vl = rotation_from_rpy(
        rng.normal(0, 0.004), np.radians(1.5) + rng.normal(0, 0.004), rng.normal(0, 0.006)
    )
    T_vl = make_T(R_vl, [2.45 + rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), 2.12])
    wobble = rotation_from_rpy(*rng.normal(0.0, np.radians(0.6), 3))
    T_lc = invert(T_cam_lidar_nominal)
    T_lc[:3, :3] = wobble @ T_lc[:3, :3]
    T_lc[:3, 3] = (-0.04 + rng.uniform(-0.01, 0.01), -0.10 + rng.uniform(-0.01, 0.01), -0.06)
    return T_vl, T_vl @ T_lc
