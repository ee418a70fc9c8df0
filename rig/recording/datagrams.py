"""Datagrams in one flat buffer (buf, offsets, lengths), and the base of the files that hold them.

Writers and readers pass datagrams as `buf[offsets[i] : offsets[i] + lengths[i]]`: one numpy
buffer and two (n,) int64 arrays, so that whole blocks are copied with a handful of numpy calls
instead of a Python loop per datagram. `DatagramFile` is what the pcap and LVX writers share: an
output written under a temporary name and renamed into place when it is complete.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Self

import numpy as np

from rig.errors import PacketError
from rig.files import OutputFile
from rig.livox import byte_window, gather_rows


def datagram_buffer(
    rows: np.ndarray | Sequence[bytes],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Datagrams as one flat uint8 buffer with offsets and lengths.

    rows: an (n, size) uint8 array (one datagram a row) or a sequence of bytes-like objects.
    """
    if isinstance(rows, np.ndarray):
        if rows.ndim != 2:
            raise PacketError(f"expected an (n, size) array of datagrams, got shape {rows.shape}")
        n, size = rows.shape
        flat = np.ascontiguousarray(rows).view(np.uint8).reshape(-1)
        return flat, np.arange(n, dtype=np.int64) * size, np.full(n, size, np.int64)
    parts = [bytes(r) for r in rows]
    lengths = np.fromiter((len(p) for p in parts), np.int64, len(parts))
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    return np.frombuffer(b"".join(parts), np.uint8), offsets, lengths


def datagram_arrays(
    buf: bytes | np.ndarray, offsets: np.ndarray, lengths: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The buffer as flat uint8 and the offsets and lengths as flat int64 arrays."""
    raw = np.frombuffer(buf, np.uint8) if not isinstance(buf, np.ndarray) else buf.reshape(-1)
    return (
        raw.view(np.uint8),
        np.asarray(offsets, np.int64).reshape(-1),
        np.asarray(lengths, np.int64).reshape(-1),
    )


def check_inside(raw: np.ndarray, offsets: np.ndarray, lengths: np.ndarray) -> None:
    """PacketError unless every datagram lies inside the buffer (n >= 1)."""
    if offsets.min() < 0 or int((offsets + lengths).max()) > raw.size:
        raise PacketError(f"datagram extends past the end of its {raw.size}-byte buffer")


def scatter_rows(out: np.ndarray, starts: np.ndarray, rows: np.ndarray) -> None:
    """Write rows (n, width) uint8 into `out` at the given byte offsets."""
    if not len(starts):
        return
    width = rows.shape[1]
    byte_window(out, width)[starts] = (
        np.ascontiguousarray(rows).view(np.dtype((np.void, width))).reshape(-1)
    )


def prefixed_datagrams(
    prefix: np.ndarray, raw: np.ndarray, offsets: np.ndarray, lengths: np.ndarray
) -> np.ndarray:
    """Each datagram after its row of `prefix` ((n, k) uint8: a record header), back to back,
    as one (sum(k + lengths),) uint8 array. n >= 1."""
    n, k = prefix.shape
    sizes = lengths + k
    out = np.empty(int(sizes.sum()), np.uint8)
    if (lengths == lengths[0]).all():  # the usual case: one data type, one size
        size = int(lengths[0])
        rows = out.reshape(n, k + size)
        rows[:, :k] = prefix
        if size:
            rows[:, k:] = gather_rows(raw, offsets, size)
        return out
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    scatter_rows(out, starts, prefix)
    for size in np.unique(lengths).tolist():
        if size:
            sel = np.flatnonzero(lengths == size)
            scatter_rows(out, starts[sel] + k, gather_rows(raw, offsets[sel], size))
    return out


class DatagramFile(OutputFile):
    """A file of datagrams written under a temporary name and renamed to `path` by `close()`.

    `abort()`, or leaving a `with` block on an exception, removes the temporary file and leaves
    `path` untouched. `count`: datagrams written so far.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        super().__init__(path)
        self.count = 0

    def __enter__(self) -> Self:
        return self

    def commit(self) -> None:
        """Write what is still held back and rename the temporary file to `path`."""
        if self.done:
            return
        try:
            self._flush()
        except BaseException:
            self.discard()
            raise
        super().commit()

    def close(self) -> None:
        """Finish the file (`commit`)."""
        self.commit()

    def abort(self) -> None:
        """Drop the temporary file; `path` is left untouched (`discard`)."""
        self.discard()

    def _flush(self) -> None:
        """Write what the format holds back until the end (LVX: the open frame)."""

    def _write(self, data: bytes | np.ndarray) -> None:
        # ndarray.data: the array's memory as a memoryview, written without a copy.
        self.file.write(data.data if isinstance(data, np.ndarray) else data)
