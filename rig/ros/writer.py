"""`BagWriter`: a ROS 1 `.bag`, a ROS 2 bag folder (sqlite3 or MCAP storage) or a bare `.mcap`
file (ros2msg schemas, CDR messages), written atomically.

The container is written by rosbags (ROS 1, ROS 2) or the mcap package (bare MCAP) under a
temporary name beside the output and renamed when it is complete, so a failed or interrupted
write leaves no partial bag. Messages are encoded by `rig.ros.codec` (point arrays in one numpy
step); each topic's log times must not decrease.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from rig.errors import FormatError
from rig.files import OutputError, OutputFile, temp_path
from rig.ros.codec import Codec, codec
from rig.ros.definitions import known_types

BAG_KINDS = ("rosbag1", "rosbag2", "mcap")
STORAGES = ("sqlite3", "mcap")


def bag_kind(path: str | os.PathLike) -> str | None:
    """The bag an output path asks for: .bag -> "rosbag1", .mcap -> "mcap", a name without a
    suffix -> "rosbag2" (a folder); None for other suffixes."""
    suffix = Path(path).suffix.lower()
    return {".bag": "rosbag1", ".mcap": "mcap", "": "rosbag2"}.get(suffix)


class BagWriter:
    """A bag being written (see the module docstring). kind: one of `BAG_KINDS`; storage: a ROS
    2 folder's storage, "sqlite3" or "mcap". Use as a context manager: a clean exit renames it
    into place, an exception removes it."""

    def __init__(self, path: str | os.PathLike, kind: str, storage: str = "sqlite3") -> None:
        from rosbags.typesys import Stores, get_typestore

        if kind not in BAG_KINDS:
            raise FormatError(f"expected a bag kind of {', '.join(BAG_KINDS)}, got {kind!r}")
        if storage not in STORAGES:
            raise FormatError(f"expected a ROS 2 storage of {', '.join(STORAGES)}, got {storage!r}")
        self.path = Path(path)
        self.kind = kind
        self.ros1 = kind == "rosbag1"
        self.storage = storage
        self.store = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        self.store.register(known_types(self.ros1))
        self._topics: dict[str, tuple[Any, Codec]] = {}
        self._last: dict[str, int] = {}
        self._writer: Any = None
        self._out: OutputFile | None = None
        self._tmp = temp_path(self.path)
        self.counts: dict[str, int] = {}

    def __enter__(self) -> BagWriter:
        if not self.path.parent.is_dir():
            raise FormatError(f"{self.path}: its folder {self.path.parent} does not exist")
        if self.kind == "mcap":
            from mcap.writer import CompressionType, Writer

            self._out = OutputFile(self.path).__enter__()
            self._writer = Writer(self._out.file, compression=CompressionType.ZSTD)
            self._writer.start(profile="ros2", library="lead-toolkit")
        elif self.kind == "rosbag1":
            from rosbags.rosbag1 import Writer as Writer1

            self._discard_temp()
            self._writer = Writer1(self._tmp)
            self._writer.open()
        else:
            from rosbags.rosbag2 import StoragePlugin
            from rosbags.rosbag2 import Writer as Writer2

            self._discard_temp()
            self._tmp.mkdir()
            plugin = StoragePlugin.MCAP if self.storage == "mcap" else StoragePlugin.SQLITE3
            self._writer = Writer2(self._tmp / self.path.name, version=9, storage_plugin=plugin)
            try:
                with _full_database(self.path):
                    self._writer.open()
            except BaseException:
                self._discard_temp()
                raise
        return self

    def add_topic(self, topic: str, msgtype: str) -> None:
        """Register a topic of a message type (`package/msg/Name`, a standard one or a Livox /
        nmea_msgs one)."""
        if topic in self._topics:
            raise FormatError(f"topic {topic} is added twice")
        enc = "ros1" if self.ros1 else "cdr"
        c = codec(self.store, msgtype, enc)
        if self.kind == "mcap":
            text = self.store.generate_msgdef(msgtype, ros_version=2)[0]
            schema = self._writer.register_schema(msgtype, "ros2msg", text.encode())
            handle = self._writer.register_channel(topic, "cdr", schema)
        else:
            handle = self._writer.add_connection(topic, msgtype, typestore=self.store)
        self._topics[topic] = (handle, c)
        self.counts[topic] = 0

    def write(self, topic: str, log_ns: int, value: dict[str, Any]) -> None:
        """Write one message (a value for the topic's codec) at log time `log_ns`."""
        handle, c = self._topics[topic]
        last = self._last.get(topic)
        if last is not None and log_ns < last:
            raise FormatError(f"topic {topic}: log time {log_ns} is before the previous {last}")
        self._last[topic] = log_ns
        data = c.encode(value)
        if self.kind == "mcap":
            self._writer.add_message(handle, log_time=log_ns, data=data, publish_time=log_ns,
                                     sequence=self.counts[topic])  # fmt: skip
        else:
            self._writer.write(handle, log_ns, data)
        self.counts[topic] += 1

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None = None, *_: object
    ) -> None:
        if exc_type is not None:
            self._abort()
            if _disk_full(exc):
                raise _full_disk_error(self.path) from exc
            return
        try:
            with _full_database(self.path):
                self._finish()
        except BaseException:
            self._abort()
            raise

    def _finish(self) -> None:
        if self.kind == "mcap":
            self._writer.finish()
            assert self._out is not None
            self._out.__exit__(None)
        elif self.kind == "rosbag1":
            self._writer.close()
            os.replace(self._tmp, self.path)
        else:
            self._writer.close()
            if self.path.exists():
                shutil.rmtree(self.path) if self.path.is_dir() else self.path.unlink()
            (self._tmp / self.path.name).rename(self.path)
            self._tmp.rmdir()

    def _abort(self) -> None:
        if self.kind == "mcap":
            if self._out is not None:
                self._out.__exit__(RuntimeError)
            return
        with contextlib.suppress(Exception):  # release the file; it is removed below anyway
            self._writer.close()
        self._discard_temp()

    def _discard_temp(self) -> None:
        if self._tmp.is_dir():
            shutil.rmtree(self._tmp, ignore_errors=True)
        else:
            self._tmp.unlink(missing_ok=True)


def _disk_full(err: BaseException | None) -> bool:
    """sqlite's "database or disk is full" (a ROS 2 bag's storage), raised by rosbags' writer."""
    import sqlite3

    return isinstance(err, sqlite3.Error) and getattr(err, "sqlite_errorcode", None) == (
        sqlite3.SQLITE_FULL
    )


def _full_disk_error(path: Path) -> OutputError:
    """The OutputError of a full disk naming the bag, as every other writer's."""
    return OutputError.of(path, OSError(errno.ENOSPC, os.strerror(errno.ENOSPC)))


@contextlib.contextmanager
def _full_database(path: Path) -> Iterator[None]:
    """A full disk under sqlite as `_full_disk_error`."""
    try:
        yield
    except Exception as err:
        if not _disk_full(err):
            raise
        raise _full_disk_error(path) from err
