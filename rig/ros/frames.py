"""Camera frames in a bag: `BagFrames`, the image topic of a bag with the interface of
`rig.frames.FrameFolder`, and `BagFrame`, one frame that loads its pixels from the bag.

A frame's stamp is its message's header stamp (the camera clock, as in a frames folder's
timestamps.csv); frames are in stamp order and the stamps must strictly increase. Frame i is
named `frame_{i:06d}`, the simulator's and `write_frames`' name for the i-th frame, so a
capture's frames keep their names whether they lie in a folder or in a bag. A `BagFrame` is a
small picklable record (the bag, the topic and the message's log time): a dataset worker loads
its pixels by opening the bag itself (kept open per process).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from rig.errors import CameraError, FormatError
from rig.frames import frame_index
from rig.ros.bagfile import BagFile, open_bag
from rig.ros.definitions import COMPRESSED_IMAGE, IMAGE_TYPES
from rig.ros.messages import compressed_pixels, image_pixels, stamp_ns


@dataclass(frozen=True)
class BagFrame:
    """One camera frame in a bag: its stamp (ns, camera clock), the bag, the image topic, the
    message's log time (and its place among the topic's messages of that log time), its index
    in time order, and rig.yaml's Bayer pattern for mono images."""

    timestamp_ns: int
    path: Path
    topic: str
    log_ns: int
    nth: int
    index: int
    bayer: str | None = None

    @property
    def stem(self) -> str:
        return f"frame_{self.index:06d}"

    @property
    def name(self) -> str:
        return f"{self.stem} of {self.path.name}:{self.topic}"

    @property
    def key(self) -> str:
        """Identifies the frame among every capture's frames."""
        return f"{self.path}:{self.topic}:{self.stem}"

    def image(self) -> np.ndarray:
        """(H, W, 3) RGB or (H, W) grey, uint8 or uint16 (see `rig.ros.messages`)."""
        bag = _opened(str(self.path), *_identity(self.path))
        found = None
        for k, (_, _, raw) in enumerate(bag.messages([self.topic], self.log_ns, self.log_ns + 1)):
            if k == self.nth:
                found = raw
                break
        if found is None:
            raise CameraError(f"{self.name}: no message at log time {self.log_ns} any more")
        what = f"{self.path.name}: {self.topic} {self.stem}"
        value = bag.codec(self.topic).decode(found)
        if bag.topics[self.topic].msgtype == COMPRESSED_IMAGE:
            return compressed_pixels(value, self.bayer, what)
        return image_pixels(value, self.bayer, what)


def _identity(path: Path) -> tuple[int, int]:
    st = os.stat(path)
    return st.st_mtime_ns, st.st_size


@lru_cache(maxsize=4)
def _opened(path: str, mtime_ns: int, size: int) -> BagFile:
    """An open bag per process, for loading frames one by one (a changed file reopens)."""
    return open_bag(path)


class BagFrames:
    """The frames of a bag's image topic (sensor_msgs/Image or CompressedImage), in stamp
    order, with `rig.frames.FrameFolder`'s interface. bayer: demosaic mono images with this
    pattern (bayer_* encodings name their own)."""

    def __init__(self, path: str | os.PathLike, topic: str, bayer: str | None = None) -> None:
        from rig.frames import bayer_pattern

        self.path = Path(path)
        self.topic = topic
        self.bayer = None if bayer is None else bayer_pattern(bayer)
        with open_bag(self.path) as bag:
            bag.topic(topic, IMAGE_TYPES, "image")
            c = bag.codec(topic)
            stamps, logs, nths = [], [], []
            previous, nth = None, 0
            for k, (_, log_ns, raw) in enumerate(bag.messages([topic])):
                try:
                    stamps.append(stamp_ns(c.decode(raw)["header"]))
                except FormatError as err:
                    raise FormatError(f"{self.path.name}: {topic} message {k + 1}: {err}") from None
                nth = nth + 1 if log_ns == previous else 0
                previous = log_ns
                logs.append(log_ns)
                nths.append(nth)
        t = np.asarray(stamps, np.int64)
        steps = np.diff(t)
        if np.any(steps <= 0):
            i = int(np.flatnonzero(steps <= 0)[0])
            kind = "duplicate" if steps[i] == 0 else "unsorted"
            raise CameraError(
                f"{self.path.name}: {topic}: {kind} header stamps: message {i + 2} has "
                f"{t[i + 1]} after {t[i]} (stamps must strictly increase)"
            )
        self.timestamps_ns = t
        self._logs, self._nths = logs, nths

    def __len__(self) -> int:
        return len(self.timestamps_ns)

    def frame(self, i: int) -> BagFrame:
        """The i-th frame in time order (negative indices count from the end)."""
        i = frame_index(i, len(self))
        return BagFrame(int(self.timestamps_ns[i]), self.path, self.topic, int(self._logs[i]),
                        int(self._nths[i]), i, self.bayer)  # fmt: skip

    def __iter__(self) -> Iterator[BagFrame]:
        return (self.frame(i) for i in range(len(self)))

    def load(self, i: int) -> np.ndarray:
        return self.frame(i).image()

    def check_size(self, size: tuple[int, int], what: str) -> None:
        """CameraError unless the first frame is `size` = (width, height) pixels, as
        `FrameFolder.check_size`; here the frame is decoded (a message's header is its pixels;
        compressed ones have their declared size checked before decoding)."""
        if not len(self):
            return
        h, w = self.load(0).shape[:2]
        if (w, h) != (int(size[0]), int(size[1])):
            raise CameraError(
                f"{self.path.name}: {self.topic}: the frames are {w}x{h} pixels "
                f"({self.frame(0).stem}), {what} {size[0]}x{size[1]}"
            )
