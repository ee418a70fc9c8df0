"""Fixed time windows ("sweeps") of point and IMU sample times, cut from a stream of batches.

`SweepCutter` takes the points and IMU samples of each decoded batch in file order and hands out
each window [origin + k*d, origin + (k+1)*d) once it is complete; `Recording.sweeps` drives it.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from rig.errors import FormatError
from rig.livox import ImuSamples, LidarPoints
from rig.recording.batches import RecordingStats

# A stamp this far behind the latest one is a clock reset (sensor reboot, or the PPS wrap-around of
# timestamp type 4, which jumps back by one PPS period, 0.9 to 1.1 s, less a packet spacing): the
# sweep grid restarts there rather than calling everything after it late. Well below 0.9 s, well
# above the few ms by which IMU and point stamps interleave.
CLOCK_RESET_NS = 500_000_000


@dataclass(frozen=True)
class Sweep:
    """Everything timestamped in [start_ns, end_ns): points (their sample times) and IMU samples."""

    start_ns: int
    end_ns: int
    points: LidarPoints
    imu: ImuSamples


class SweepCutter:
    """Cuts a stream of points and IMU samples into windows [g + k*d, g + (k+1)*d).

    A window is emitted once a sample two windows later has been seen, so data up to one window
    out of time order still lands in its window; older samples are dropped and counted in
    `stats.late_points` / `stats.late_imu`. start_ns: the grid origin g; None takes the first
    sample's time.
    """

    def __init__(self, duration_ns: int, start_ns: int | None, stats: RecordingStats) -> None:
        if duration_ns <= 0:
            raise FormatError(f"sweep duration must be > 0 ns, got {duration_ns}")
        self.duration_ns = int(duration_ns)
        self.origin = start_ns
        self.next_window = 0  # first window not yet emitted
        self.latest: int | None = None  # the latest sample time seen on the current grid
        self.points: list[tuple[np.ndarray, LidarPoints]] = []
        self.imu: list[tuple[np.ndarray, ImuSamples]] = []
        self.stats = stats

    def push(self, points: LidarPoints, imu: ImuSamples) -> Iterator[Sweep]:
        """Add a batch's samples; yields the windows they complete."""
        stamps = np.concatenate([points.timestamp_ns, imu.timestamp_ns])
        if not len(stamps):
            return
        if self.origin is None:
            self.origin = int(stamps.min())
        if self.latest is not None and int(stamps.min()) < self.latest - CLOCK_RESET_NS:
            yield from self._split_at_reset(self.latest, points, imu)
            return
        self.latest = max(int(stamps.max()), self.latest or int(stamps.max()))
        self._add(points, imu)
        yield from self._emit(int(self._window(self.latest)) - 1)

    def flush(self) -> Iterator[Sweep]:
        """The windows still held, at the end of the stream."""
        yield from self._emit(None)

    def _split_at_reset(self, latest: int, points: LidarPoints, imu: ImuSamples) -> Iterator[Sweep]:
        """Points and IMU after a clock reset open a new grid; before it they go to the old one."""
        before_p = points.timestamp_ns >= latest - CLOCK_RESET_NS
        before_i = imu.timestamp_ns >= latest - CLOCK_RESET_NS
        self._add(points.select(before_p), imu.select(before_i))
        yield from self._emit(None)
        rest_p, rest_i = points.select(~before_p), imu.select(~before_i)
        stamps = np.concatenate([rest_p.timestamp_ns, rest_i.timestamp_ns])
        self.origin, self.next_window, self.latest = int(stamps.min()), 0, None
        yield from self.push(rest_p, rest_i)

    def _window(self, t: np.ndarray | int) -> np.ndarray:
        assert self.origin is not None  # set by the first push
        return (np.asarray(t, np.int64) - self.origin) // self.duration_ns

    def _add(self, points: LidarPoints, imu: ImuSamples) -> None:
        wp, wi = self._window(points.timestamp_ns), self._window(imu.timestamp_ns)
        late_p, late_i = wp < self.next_window, wi < self.next_window
        if late_p.any():
            self.stats.late_points += int(late_p.sum())
            points, wp = points.select(~late_p), wp[~late_p]
        if late_i.any():
            self.stats.late_imu += int(late_i.sum())
            imu, wi = imu.select(~late_i), wi[~late_i]
        if len(points):
            self.points.append((wp, points))
        if len(imu):
            self.imu.append((wi, imu))

    def _emit(self, last_window: int | None) -> Iterator[Sweep]:
        """Emit every window up to `last_window` inclusive (all of them when None)."""
        if not self.points and not self.imu:
            return
        assert self.origin is not None  # samples are held only after the first push
        wp = np.concatenate([w for w, _ in self.points]) if self.points else np.zeros(0, np.int64)
        wi = np.concatenate([w for w, _ in self.imu]) if self.imu else np.zeros(0, np.int64)
        top = int(max(wp.max(initial=-1), wi.max(initial=-1)))
        last = top if last_window is None else min(int(last_window), top)
        if last < self.next_window:
            return
        pts = LidarPoints.concat([p for _, p in self.points])
        imu = ImuSamples.concat([s for _, s in self.imu])
        op, oi = np.argsort(wp, kind="stable"), np.argsort(wi, kind="stable")
        wp, wi, pts, imu = wp[op], wi[oi], pts.select(op), imu.select(oi)
        windows = np.union1d(wp[wp <= last], wi[wi <= last])
        for w in windows:
            p0, p1 = np.searchsorted(wp, [w, w + 1])
            i0, i1 = np.searchsorted(wi, [w, w + 1])
            start = self.origin + int(w) * self.duration_ns
            yield Sweep(
                start,
                start + self.duration_ns,
                pts.select(slice(p0, p1)),
                imu.select(slice(i0, i1)),
            )
        p_end, i_end = int(np.searchsorted(wp, last + 1)), int(np.searchsorted(wi, last + 1))
        self.points = [(wp[p_end:], pts.select(slice(p_end, None)))] if p_end < len(wp) else []
        self.imu = [(wi[i_end:], imu.select(slice(i_end, None)))] if i_end < len(wi) else []
        self.next_window = last + 1
