"""A bag opened for reading: ROS 1 `.bag`, a ROS 2 bag folder (sqlite3 or MCAP storage) or its
`.db3`, or a bare `.mcap` file, behind one interface.

`open_bag(path)` recognises the container by its first bytes (a folder by its metadata.yaml),
never by its suffix, and returns a `BagFile`: its topics (type, message count, encoding) and its
messages as raw bytes in log-time order, which `BagFile.codec(topic)` decodes. ROS 1 and ROS 2
bags are read with rosbags, bare MCAP files with the mcap package (which also reads MCAP files
holding ROS 1 messages, as `mcap convert` writes them).

Whatever goes wrong inside the container libraries (a truncated file, an index that points
elsewhere, a bad compression block) comes out as one FormatError naming the file.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rig.errors import FormatError, LeadError
from rig.ros.codec import Codec, codec
from rig.ros.definitions import normalise, parse_definition, type_store

ROSBAG1_MAGIC = b"#ROSBAG V2.0\n"
MCAP_MAGIC = b"\x89MCAP0\r\n"
SQLITE_MAGIC = b"SQLite format 3\x00"
BAG_FORMATS = ("rosbag1", "rosbag2", "mcap")


def bag_format(path: str | os.PathLike) -> str | None:
    """ "rosbag1", "rosbag2" or "mcap" from the file's first bytes (a folder: from its
    metadata.yaml); None for anything else."""
    p = Path(path)
    if p.is_dir():
        return "rosbag2" if (p / "metadata.yaml").is_file() else None
    if p.name == "metadata.yaml" and p.is_file():
        return "rosbag2"
    with open(p, "rb") as f:
        head = f.read(16)
    if head.startswith(ROSBAG1_MAGIC):
        return "rosbag1"
    if head.startswith(MCAP_MAGIC):
        return "mcap"
    if head.startswith(SQLITE_MAGIC):
        return "rosbag2"
    return None


def is_bag(path: str | os.PathLike) -> bool:
    """Whether `path` is a bag (see `bag_format`); False when it does not exist."""
    p = Path(path)
    return p.exists() and bag_format(p) is not None


@dataclass(frozen=True)
class Topic:
    """One topic of a bag. msgtype: `package/msg/Name`; encoding: "ros1" or "cdr"; definition:
    the text the bag carries ("" when it carries none); idl: the text is IDL, not .msg."""

    name: str
    msgtype: str
    count: int
    encoding: str
    definition: str = ""
    idl: bool = False


def check_records(path: Path, fmt: str) -> None:
    """Walk a ROS 1 bag's or an MCAP file's top-level records by their lengths alone (a read of
    a few bytes per record) and refuse a length that runs past the end of the file: the
    container libraries read a record of its stated length in one call, so a lying length
    would allocate up to 4 GiB (ROS 1) or more (MCAP) before failing."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        if fmt == "rosbag1":
            pos = len(ROSBAG1_MAGIC)
            while pos < size:
                for _ in range(2):  # the header, then the data
                    f.seek(pos)
                    head = f.read(4)
                    n = int.from_bytes(head, "little") if len(head) == 4 else size
                    if pos + 4 + n > size:
                        raise FormatError(
                            f"{path.name}: the record at byte {pos} claims {n} bytes, the file "
                            f"ends {size - pos - 4} bytes later (truncated or corrupt)"
                        )
                    pos += 4 + n
        else:
            pos, end = len(MCAP_MAGIC), size - len(MCAP_MAGIC)
            while pos < end:
                f.seek(pos)
                head = f.read(9)
                n = int.from_bytes(head[1:], "little") if len(head) == 9 else size
                if pos + 9 + n > end:
                    raise FormatError(
                        f"{path.name}: the MCAP record at byte {pos} claims {n} bytes, the file "
                        f"ends {end - pos - 9} bytes later (truncated or corrupt)"
                    )
                pos += 9 + n


class _CappedFile(io.BufferedReader):
    """A file whose reads never ask for more than what is left: rosbags and mcap read a record
    or a length-prefixed field of its stated length in one call, and a length from corrupt data
    would otherwise allocate gigabytes before the read comes up short."""

    def __init__(self, path: Path) -> None:
        super().__init__(io.FileIO(path, "rb"))
        self._size = os.fstat(self.fileno()).st_size

    def read(self, size: int | None = -1) -> bytes:
        if size is not None and size > 0:
            size = min(size, max(0, self._size - self.tell()))
        return super().read(size)


class _CappedPath(type(Path())):  # type: ignore[misc]
    """A path whose open() for reading gives a `_CappedFile` (what rosbags' readers open)."""

    def open(self, mode: str = "r", *args: Any, **kwargs: Any) -> Any:
        if mode == "rb":
            return _CappedFile(Path(self))
        return super().open(mode, *args, **kwargs)


def _rosbag2_folder(path: Path) -> Any:
    """rosbags' ROS 2 folder reader, its MCAP storage files read through `_CappedFile`."""
    from rosbags.rosbag2.reader import DirectoryReader
    from rosbags.rosbag2.storage_mcap import McapReader

    class CappedMcap(McapReader):
        def __init__(self, p: Any) -> None:
            super().__init__(_CappedPath(p))

    folder = DirectoryReader(path)
    folder.STORAGE_PLUGINS = {**DirectoryReader.STORAGE_PLUGINS, "mcap": CappedMcap}
    return folder


def _machine_failure(err: BaseException) -> bool:
    """The machine failed the read (out of memory, an OS error with its errno: EIO, EMFILE,
    ...), as opposed to the libraries' complaints about corrupt content."""
    return isinstance(err, MemoryError) or (isinstance(err, OSError) and err.errno is not None)


def _fail(path: Path, err: BaseException) -> FormatError:
    text = " ".join(str(err).split()) or "no detail"
    return FormatError(f"{path.name}: unreadable bag ({type(err).__name__}: {text})")


class BagFile:
    """An opened bag (see the module docstring). format: "rosbag1", "rosbag2" or "mcap";
    version: the container's version ("2.0"; "9, mcap storage"; "ros2 profile");
    start_ns / end_ns: the first and last log times (0 for an empty bag)."""

    def __init__(self, path: Path, fmt: str) -> None:
        self.path = path
        self.format = fmt
        self.version = ""
        self.topics: dict[str, Topic] = {}
        self.start_ns = self.end_ns = 0
        self._stores: dict[tuple[str, ...], Any] = {}
        self._handle: Any = None
        self._file: Any = None
        self._connections: dict[str, list[Any]] = {}
        try:
            self._open()
        except LeadError:
            self.close()
            raise
        except Exception as err:  # the container libraries raise many kinds on corrupt input
            self.close()
            if _machine_failure(err):
                raise
            raise _fail(path, err) from None

    # opening

    def _open(self) -> None:
        if self.format in ("rosbag1", "mcap"):
            check_records(self.path, self.format)
        elif self.path.is_dir():
            for storage in sorted(self.path.glob("*.mcap")):
                check_records(storage, "mcap")
        if self.format == "mcap":
            self._open_mcap()
        else:
            self._open_rosbags()

    def _open_rosbags(self) -> None:
        if self.format == "rosbag1":
            from rosbags.rosbag1 import Reader as Reader1

            reader: Any = Reader1(self.path)
            reader.path = _CappedPath(self.path)
            reader.open()
            self.version = "2.0"
        else:
            path = self.path.parent if self.path.name == "metadata.yaml" else self.path
            if path.is_dir():
                # read through the one settings loader first: alias expansion is bounded there
                from rig.settings import read_yaml  # pydantic and yaml: only for ROS 2 folders

                meta = read_yaml(path / "metadata.yaml", FormatError)
                reader = _rosbag2_folder(path)
                reader.open()
                self.version = _rosbag2_version(meta)
            else:  # a bare .db3, whatever its suffix
                from rosbags.rosbag2.storage_sqlite3 import Sqlite3Reader

                reader = Sqlite3Reader(path)
                reader.open()
                self.version = "sqlite3 file"
        self._handle = reader
        connections = list(reader.connections)
        for c in connections:
            self._connections.setdefault(c.topic, []).append(c)
        for name, conns in self._connections.items():
            types = {normalise(c.msgtype) for c in conns}
            if len(types) > 1:
                raise FormatError(
                    f"{self.path.name}: topic {name} has several types {sorted(types)}"
                )
            c = conns[0]
            fmt = getattr(getattr(c, "msgdef", None), "format", None)
            data = getattr(getattr(c, "msgdef", None), "data", "") or ""
            ext = getattr(c, "ext", None)
            encoding = "ros1" if self.format == "rosbag1" else "cdr"
            serial = getattr(ext, "serialization_format", "cdr")
            if encoding == "cdr" and serial != "cdr":
                raise FormatError(
                    f"{self.path.name}: topic {name} is serialised as {serial!r}, expected cdr"
                )
            self.topics[name] = Topic(
                name,
                normalise(c.msgtype),
                sum(int(x.msgcount) for x in conns),
                encoding,
                data if fmt is not None and getattr(fmt, "name", "") != "NONE" else "",
                getattr(fmt, "name", "") == "IDL",
            )
        if self.format == "rosbag1":
            if sum(t.count for t in self.topics.values()):
                self.start_ns, self.end_ns = int(reader.start_time), int(reader.end_time)
        else:
            meta = reader.metadata
            if meta.message_count:
                self.start_ns, self.end_ns = int(meta.start_time), int(meta.end_time)

    def _open_mcap(self) -> None:
        from mcap.reader import SeekingReader

        # kept open for the bag's life; capped: a string length inside a record is read as is
        self._file = _CappedFile(self.path)
        # no record may be longer than the file: a lying length fails before it allocates
        reader = SeekingReader(self._file, record_size_limit=self.path.stat().st_size)
        self._handle = reader
        header = reader.get_header()
        self.version = f"{header.profile or 'no'} profile"
        summary = reader.get_summary()
        if summary is None:
            raise FormatError(
                f"{self.path.name}: MCAP file without a summary section (not closed properly?); "
                "recover it with `mcap recover`"
            )
        counts = summary.statistics.channel_message_counts if summary.statistics else {}
        for channel in summary.channels.values():
            schema = summary.schemas.get(channel.schema_id)
            if schema is None:
                raise FormatError(f"{self.path.name}: topic {channel.topic} has no schema")
            enc = channel.message_encoding
            if enc not in ("ros1", "cdr"):
                continue  # protobuf, JSON, ...: not ROS messages, listed by `topics_of_other`
            text = schema.data.decode("utf-8", "replace")
            topic = Topic(
                channel.topic,
                normalise(schema.name),
                int(counts.get(channel.id, 0)),
                enc,
                text,
                schema.encoding in ("ros2idl", "omgidl"),
            )
            old = self.topics.get(channel.topic)
            if old is not None and old.msgtype != topic.msgtype:
                raise FormatError(
                    f"{self.path.name}: topic {channel.topic} has several types "
                    f"{sorted({old.msgtype, topic.msgtype})}"
                )
            if old is not None:
                topic = dataclasses.replace(topic, count=old.count + topic.count)
            self.topics[channel.topic] = topic
        if summary.statistics and summary.statistics.message_count:
            self.start_ns = int(summary.statistics.message_start_time)
            self.end_ns = int(summary.statistics.message_end_time)

    # types

    def topic(self, name: str, expected: tuple[str, ...], what: str) -> Topic:
        """The topic `name`, which must exist and be of one of the `expected` types; FormatError
        naming the bag's topics (of those types) otherwise."""
        found = self.topics.get(name)
        if found is None:
            fitting = [t.name for t in self.topics.values() if t.msgtype in expected]
            have = f"its {what} topics: {', '.join(fitting)}" if fitting else f"no {what} topic"
            raise FormatError(f"{self.path.name}: no topic {name} ({have})")
        if found.msgtype not in expected:
            raise FormatError(
                f"{self.path.name}: topic {name} is {found.msgtype}, expected "
                f"{' or '.join(expected)}"
            )
        return found

    def codec(self, topic: str) -> Codec:
        """The codec of a topic's messages, from the definitions the bag carries (the known ones
        where it carries none)."""
        t = self.topics[topic]
        carried: dict = {}
        if t.definition:
            carried = parse_definition(t.definition, t.msgtype, t.idl)
        key = (t.msgtype, t.encoding, t.definition)
        store = self._stores.get(key)
        if store is None:
            store = self._stores[key] = type_store(carried, [t.msgtype], t.encoding == "ros1")
        return codec(store, t.msgtype, t.encoding)

    def log_spans(self) -> dict[str, tuple[int, int]] | None:
        """(first, last) log time of every topic with messages, from the index alone (ROS 1
        bags); None where only reading the messages tells."""
        if self.format != "rosbag1":
            return None
        out: dict[str, tuple[int, int]] = {}
        for topic, conns in self._connections.items():
            times = [
                (int(entries[0].time), int(entries[-1].time))
                for c in conns
                if (entries := self._handle.indexes.get(c.id))
            ]
            if times:
                out[topic] = (min(t[0] for t in times), max(t[1] for t in times))
        return out

    # messages

    def messages(
        self, topics: list[str], start: int | None = None, stop: int | None = None
    ) -> Iterator[tuple[str, int, memoryview | bytes]]:
        """(topic, log time ns, raw message) of the given topics in log-time order, with log
        times in [start, stop) when given. FormatError when the container breaks."""
        try:
            source = self._mcap_messages if self.format == "mcap" else self._rosbags_messages
            yield from source(topics, start, stop)
        except LeadError:
            raise
        except Exception as err:
            if _machine_failure(err):
                raise
            raise _fail(self.path, err) from None

    def _rosbags_messages(
        self, topics: list[str], start: int | None, stop: int | None
    ) -> Iterator[tuple[str, int, memoryview | bytes]]:
        conns = [c for t in topics for c in self._connections.get(t, [])]
        if not conns:
            return
        for conn, t, raw in self._handle.messages(conns, start, stop):
            yield conn.topic, int(t), raw

    def _mcap_messages(
        self, topics: list[str], start: int | None, stop: int | None
    ) -> Iterator[tuple[str, int, memoryview | bytes]]:
        if not topics:
            return
        for _, channel, message in self._handle.iter_messages(
            topics=topics, start_time=start, end_time=stop, log_time_order=True
        ):
            yield channel.topic, int(message.log_time), message.data

    def close(self) -> None:
        handle, self._handle = self._handle, None
        if handle is not None and self.format != "mcap":
            # a half-opened reader may fail to close: nothing is left to release then
            with contextlib.suppress(Exception):
                handle.close()
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> BagFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _rosbag2_version(meta: Any) -> str:
    """The version and storage a ROS 2 bag's metadata.yaml (parsed) names."""
    try:
        info = meta["rosbag2_bagfile_information"]
        return f"{info['version']}, {info['storage_identifier']} storage"
    except Exception:  # rosbags has read it already; the version is only for the summary
        return "unknown"


def open_bag(path: str | os.PathLike) -> BagFile:
    """Open a bag by its content; FormatError when `path` is not one."""
    p = Path(path)
    if not p.exists():
        raise FormatError(f"{p}: no such file or folder")
    fmt = bag_format(p)
    if fmt is None:
        raise FormatError(
            f"expected a ROS 1 bag, a ROS 2 bag folder or an MCAP file, got {p.name!r}"
        )
    return BagFile(p, fmt)
