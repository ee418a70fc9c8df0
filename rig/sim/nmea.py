"""The GNSS receiver's log: one $GPRMC sentence per UTC second along the drive, written through
`rig.nmea.format_rmc`, with the receiver's metre-level position noise.

The street is placed on the globe at a seed-dependent origin and heading; world x points along
`heading_deg` (clockwise from north), world y to its left.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rig.nmea import format_rmc
from rig.sim.trajectory import Trajectory

EARTH_RADIUS_M = 6_378_137.0
KNOTS_PER_MPS = 1.0 / 0.514444


@dataclass(frozen=True)
class GeoOrigin:
    lat_deg: float
    lon_deg: float
    heading_deg: float  # bearing of world +x, clockwise from north

    @staticmethod
    def random(rng: np.random.Generator) -> GeoOrigin:
        return GeoOrigin(
            float(rng.uniform(47.9, 48.3)),
            float(rng.uniform(11.3, 11.8)),
            float(rng.uniform(0, 360)),
        )

    def to_latlon(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h = np.radians(self.heading_deg)
        east = xy[:, 0] * np.sin(h) - xy[:, 1] * np.cos(h)
        north = xy[:, 0] * np.cos(h) + xy[:, 1] * np.sin(h)
        lat = self.lat_deg + np.degrees(north / EARTH_RADIUS_M)
        lon = self.lon_deg + np.degrees(east / (EARTH_RADIUS_M * np.cos(np.radians(self.lat_deg))))
        return lat, lon


def rmc_log(traj: Trajectory, origin: GeoOrigin, rng: np.random.Generator) -> str:
    """The NMEA log text (CRLF line ends): a fix at each whole UTC second of the drive."""
    first = -(-traj.t0_ns // 1_000_000_000) * 1_000_000_000
    t = np.arange(first, traj.end_ns + 1, 1_000_000_000, dtype=np.int64)
    xyz, rpy = traj.sample(t)
    # the receiver's error wanders slowly: a smoothed random walk of about a metre
    walk = np.cumsum(rng.normal(0.0, 0.3, (len(t), 2)), axis=0)
    xy = xyz[:, :2] + 0.6 * walk / np.sqrt(1.0 + np.arange(len(t)))[:, None]
    lat, lon = origin.to_latlon(xy)
    k = np.clip(((t - traj.t0_ns) // 1_000_000).astype(np.int64), 0, len(traj.speed) - 1)
    speed = traj.speed[k] * KNOTS_PER_MPS
    course = (origin.heading_deg - np.degrees(rpy[:, 2])) % 360.0
    lines = [
        format_rmc(int(ti), float(la), float(lo), float(sp), float(co))
        for ti, la, lo, sp, co in zip(t, lat, lon, speed, course)
    ]
    return "".join(line + "\r\n" for line in lines)
