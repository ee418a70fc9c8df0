"""Associate camera frames with the LiDAR points of a time window around each frame's stamp.

Clocks: frame stamps are on the camera clock, point stamps on the LiDAR clock (both integer ns).
`clock_offset_ns` is the known offset **camera clock minus LiDAR clock**: an instant stamped t_l
by the LiDAR is stamped t_c = t_l + clock_offset_ns by the camera. So a frame stamped t_c is
looked up at LiDAR time t = t_c - clock_offset_ns. (A camera whose clock runs 2 ms ahead of the
LiDAR's has clock_offset_ns = +2_000_000.)

Window: `window_ns` = w takes the points stamped in [t - w // 2, t + w - w // 2) (w wide, centred
on t); a pair (before, after) takes [t - before, t + after). Half-open, so back-to-back windows
never share a point.

Every frame gets a verdict rather than silently empty data: `ok` says whether some point lies
within `max_offset_ns` of t; `nearest_dt_ns` is that nearest point's stamp minus t (NaN when
there are no points at all); `covered` says whether the LiDAR data spans the whole window
(first point <= window start and last point >= window end - 1 ns), False for frames at the
edges of a recording whose window is only partly filled.

Two forms give identical answers: `associate` over one sorted array of point stamps (index
ranges, vectorised), and `associate_stream` over time-ordered chunks of points (LidarPoints per
frame, memory bounded by one window plus one chunk); `points_for_frames` runs the latter over a
`rig.recording.Recording`.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from rig.errors import SyncError
from rig.livox import LidarPoints


def _window(window_ns) -> tuple[int, int]:
    """(before, after) in ns from an int width or a pair."""
    if isinstance(window_ns, tuple | list):
        if len(window_ns) != 2:
            raise SyncError(f"window_ns: expected a width or (before, after), got {window_ns!r}")
        before, after = (int(v) for v in window_ns)
    else:
        width = int(window_ns)
        before, after = width // 2, width - width // 2
    if before < 0 or after < 0 or before + after <= 0:
        raise SyncError(
            f"window_ns: expected a non-empty window, got before={before}, after={after}"
        )
    return before, after


def _stamps(x, what: str) -> np.ndarray:
    a = np.asarray(x)
    if a.ndim != 1 or not (np.issubdtype(a.dtype, np.integer) or a.size == 0):
        raise SyncError(f"{what}: expected a 1-D integer array of ns, got {a.dtype} {a.shape}")
    return a.astype(np.int64, copy=False)


def _check_offset(max_offset_ns) -> int:
    value = int(max_offset_ns)
    if value < 0:
        raise SyncError(f"max_offset_ns must be >= 0, got {value}")
    return value


@dataclass(frozen=True)
class Association:
    """Per frame, (F,) each: the points of its window and how well they cover it (see the
    module docstring)."""

    start: np.ndarray  # index range [start, end) into the sorted points
    end: np.ndarray
    lidar_time_ns: np.ndarray  # the LiDAR-clock time looked up: frame stamp - clock offset
    ok: np.ndarray  # bool: some point within max_offset_ns of that time
    nearest_dt_ns: np.ndarray  # the nearest point's stamp minus that time (NaN: no points)
    covered: np.ndarray  # bool: the LiDAR data spans the whole window

    def __len__(self) -> int:
        return len(self.start)

    @property
    def missing(self) -> np.ndarray:
        """Indices of the frames with no LiDAR point within the maximum offset."""
        return np.flatnonzero(~self.ok)

    @property
    def counts(self) -> np.ndarray:
        """Number of points in each frame's window, (F,) int64."""
        return self.end - self.start

    def points(self, i: int, points: LidarPoints) -> LidarPoints:
        """The window of frame i out of the (sorted) points the association was made on."""
        return points.select(slice(int(self.start[i]), int(self.end[i])))


def associate(
    frame_stamps_ns,
    point_stamps_ns,
    window_ns,
    max_offset_ns: int,
    clock_offset_ns: int = 0,
) -> Association:
    """Index ranges of each frame's window into sorted point stamps (N,) int64 (LiDAR clock).

    Frame stamps (F,) int64 are on the camera clock, in any order. SyncError if the point
    stamps are not sorted (non-decreasing) or the window / offset is invalid.
    """
    frames = _stamps(frame_stamps_ns, "frame_stamps_ns")
    points = _stamps(point_stamps_ns, "point_stamps_ns")
    before, after = _window(window_ns)
    max_offset = _check_offset(max_offset_ns)
    if points.size > 1 and np.any(np.diff(points) < 0):
        i = int(np.flatnonzero(np.diff(points) < 0)[0])
        raise SyncError(
            f"point_stamps_ns must be sorted: point {i + 1} ({points[i + 1]}) comes after "
            f"{points[i]}"
        )
    t = frames - np.int64(clock_offset_ns)
    start = np.searchsorted(points, t - before, side="left")
    end = np.searchsorted(points, t + after, side="left")
    nearest = _nearest_dt(points, t)
    return Association(
        start.astype(np.int64),
        end.astype(np.int64),
        t,
        np.abs(nearest) <= max_offset,
        nearest,
        _covered(points, t - before, t + after),
    )


def _nearest_dt(points: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Signed (point - t) of the nearest point stamp per t, float64 ns; NaN without points."""
    if points.size == 0:
        return np.full(t.shape, np.nan)
    j = np.searchsorted(points, t, side="left")
    after = points[np.minimum(j, points.size - 1)] - t
    prior = points[np.maximum(j - 1, 0)] - t
    after = np.where(j < points.size, after, np.iinfo(np.int64).max)
    prior = np.where(j > 0, prior, np.iinfo(np.int64).min + 1)
    # Ties go to the earlier point, as in a sorted scan.
    return np.where(-prior <= after, prior, after).astype(np.float64)


def _covered(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    if points.size == 0:
        return np.zeros(lo.shape, bool)
    return (points[0] <= lo) & (points[-1] >= hi - 1)


@dataclass(frozen=True)
class FramePoints:
    """One frame's LiDAR window from the streaming form: `index` into the frame stamps, the
    frame's camera stamp, the LiDAR time looked up, its points (sorted by time) and the verdicts
    (see the module docstring)."""

    index: int
    timestamp_ns: int
    lidar_time_ns: int
    points: LidarPoints
    ok: bool
    nearest_dt_ns: float
    covered: bool


class _Buffer:
    """Time-sorted points not yet needed by any later frame, plus what was dropped before them."""

    def __init__(self) -> None:
        self.parts: list[LidarPoints] = []
        self.first: int | None = None  # first stamp ever seen
        self.latest: int | None = None  # latest stamp seen
        self.last_dropped: int | None = None  # latest stamp dropped from the front

    def push(self, chunk: LidarPoints) -> None:
        if not len(chunk):
            return
        stamps = chunk.timestamp_ns
        if np.any(np.diff(stamps) < 0):
            chunk = chunk.select(np.argsort(stamps, kind="stable"))
            stamps = chunk.timestamp_ns
        if self.latest is not None and int(stamps[0]) < self.latest:
            raise SyncError(
                f"LiDAR chunks out of time order: a chunk starts at {int(stamps[0])} ns, before "
                f"the {self.latest} ns already seen (clock reset?)"
            )
        self.first = int(stamps[0]) if self.first is None else self.first
        self.latest = int(stamps[-1])
        self.parts.append(chunk)

    def points(self) -> LidarPoints:
        if len(self.parts) != 1:
            self.parts = [LidarPoints.concat(self.parts)]
        return self.parts[0]

    def drop_before(self, t: int) -> None:
        pts = self.points()
        k = int(np.searchsorted(pts.timestamp_ns, t, side="left"))
        if k:
            self.last_dropped = int(pts.timestamp_ns[k - 1])
            self.parts = [pts.select(slice(k, None))]


def associate_stream(
    frame_stamps_ns,
    chunks: Iterable[LidarPoints],
    window_ns,
    max_offset_ns: int,
    clock_offset_ns: int = 0,
) -> Iterator[FramePoints]:
    """Yield each frame's window of points, in frame order, from chunks of points in time order.

    Frame stamps (F,) must be non-decreasing (camera clock). Chunks may be unsorted inside
    (they are sorted) but must not overlap in time: a chunk starting before the latest stamp
    already seen raises SyncError. Memory holds one window plus one chunk; chunks after the
    last frame's window are not read.
    """
    frames = _stamps(frame_stamps_ns, "frame_stamps_ns")
    if frames.size > 1 and np.any(np.diff(frames) < 0):
        raise SyncError("frame_stamps_ns must be sorted for the streaming association")
    before, after = _window(window_ns)
    max_offset = _check_offset(max_offset_ns)
    times = frames - np.int64(clock_offset_ns)
    buf = _Buffer()
    source = iter(chunks)
    exhausted = False
    for i, t in enumerate(times.tolist()):
        # All points below the window's end (and one at or after t) must have arrived.
        while not exhausted and (buf.latest is None or buf.latest < t + after):
            chunk = next(source, None)
            if chunk is None:
                exhausted = True
            else:
                buf.push(chunk)
                buf.drop_before(t - before)
        yield _frame_points(i, int(frames[i]), t, buf, before, after, max_offset)
        if i + 1 < len(times):
            buf.drop_before(int(times[i + 1]) - before)


def _frame_points(i, stamp, t, buf: _Buffer, before, after, max_offset) -> FramePoints:
    pts = buf.points()
    stamps = pts.timestamp_ns
    lo, hi = np.searchsorted(stamps, [t - before, t + after], side="left")
    # The nearest point is in the buffer, or is the latest point dropped before it.
    candidates = stamps if buf.last_dropped is None else np.r_[buf.last_dropped, stamps]
    nearest = float(_nearest_dt(candidates, np.array([t], np.int64))[0])
    covered = buf.first is not None and buf.first <= t - before and buf.latest >= t + after - 1
    return FramePoints(
        index=i,
        timestamp_ns=stamp,
        lidar_time_ns=t,
        points=pts.select(slice(int(lo), int(hi))),
        ok=bool(abs(nearest) <= max_offset),
        nearest_dt_ns=nearest,
        covered=bool(covered),
    )


def points_for_frames(
    recording,
    frame_stamps_ns,
    window_ns,
    max_offset_ns: int,
    clock_offset_ns: int = 0,
    *,
    sweep_ns: int = 50_000_000,
    valid_only: bool = True,
) -> Iterator[FramePoints]:
    """`associate_stream` over a `rig.recording.Recording`, read as sweeps of `sweep_ns`.

    `valid_only` drops no-return slots (xyz = 0) before association, so they neither fill
    windows nor count as LiDAR data for `ok`.
    """

    def chunks() -> Iterator[LidarPoints]:
        for sweep in recording.sweeps(sweep_ns):
            pts = sweep.points
            yield pts.select(pts.valid) if valid_only else pts

    yield from associate_stream(
        frame_stamps_ns, chunks(), window_ns, max_offset_ns, clock_offset_ns
    )
