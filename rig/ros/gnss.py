"""GNSS in a bag: the speed track of an nmea_msgs/Sentence or sensor_msgs/NavSatFix topic.

Sentences are read like an NMEA log (`rig.nmea.speed_track`: RMC fixes, their own UTC time and
speed over ground). A NavSatFix carries no speed: it is the distance between the fixes about a
second before and after each fix over their time apart (positions on a local plane around the
first fix; a 2 s baseline keeps metre-level position noise well below a metre per second), at
the fix's header stamp. Fixes without a fix status are skipped and counted.
"""

from __future__ import annotations

import os

import numpy as np

from rig.errors import FormatError
from rig.nmea import SpeedTrack, speed_track
from rig.ros.bagfile import open_bag
from rig.ros.definitions import GNSS_TYPES, NMEA_SENTENCE
from rig.ros.messages import navsat_fix

EARTH_RADIUS_M = 6_371_008.8
SPEED_BASELINE_NS = 1_000_000_000  # each side of a fix


def bag_speed_track(path: str | os.PathLike, topic: str) -> SpeedTrack:
    """The speed track of a bag's GNSS topic (see the module docstring)."""
    with open_bag(path) as bag:
        kind = bag.topic(topic, GNSS_TYPES, "GNSS").msgtype
        c = bag.codec(topic)
        values = []
        for k, (_, _, raw) in enumerate(bag.messages([topic])):
            try:
                values.append(c.decode(raw))
            except FormatError as err:
                raise FormatError(f"{bag.path.name}: {topic} message {k + 1}: {err}") from None
    if kind == NMEA_SENTENCE:
        return speed_track(str(v["sentence"]) for v in values)
    fixes = [navsat_fix(v) for v in values]
    ok = [f for f in fixes if f[3]]
    return fix_speed_track(
        np.array([f[0] for f in ok], np.int64),
        np.array([f[1] for f in ok], np.float64),
        np.array([f[2] for f in ok], np.float64),
        skipped=len(fixes) - len(ok),
    )


def fix_speed_track(
    t_ns: np.ndarray, lat_deg: np.ndarray, lon_deg: np.ndarray, skipped: int = 0
) -> SpeedTrack:
    """Speed over ground from positions: (N,) ns, degrees -> SpeedTrack (ordered, a repeated
    time keeps its first fix)."""
    order = np.argsort(t_ns, kind="stable")
    t, lat, lon = t_ns[order], lat_deg[order], lon_deg[order]
    keep = np.ones(len(t), bool)
    keep[1:] = t[1:] != t[:-1]
    skipped += int((~keep).sum())
    t, lat, lon = t[keep], lat[keep], lon[keep]
    if len(t) < 2:
        return SpeedTrack(t, np.zeros(len(t)), skipped)
    lat0 = np.radians(lat[0])
    x = np.radians(lon - lon[0]) * EARTH_RADIUS_M * np.cos(lat0)
    y = np.radians(lat - lat[0]) * EARTH_RADIUS_M
    before = np.clip(np.searchsorted(t, t - SPEED_BASELINE_NS, side="left"), 0, len(t) - 1)
    after = np.clip(np.searchsorted(t, t + SPEED_BASELINE_NS, side="right") - 1, 0, len(t) - 1)
    same = after == before
    after[same] = np.minimum(before[same] + 1, len(t) - 1)
    before[same] = after[same] - 1
    dt = (t[after] - t[before]).astype(np.float64) * 1e-9
    speed = np.hypot(x[after] - x[before], y[after] - y[before]) / dt
    return SpeedTrack(t, speed, skipped)
