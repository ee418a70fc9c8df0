"""The toolkit's one way of writing outputs: a file or folder is written under a temporary name
beside its target and renamed into place at the end, so a reader never sees a partial output and
a failed or interrupted write leaves the target as it was.

    with OutputFile(path) as out: out.file.write(...)     a file written in pieces
    atomic_write(path, data)                              a file written at once
    with OutputFolder(path) as tmp: ...                   a folder filled, then swapped in
    with NewEntries(folder) as guard: ...                 a refused run leaves `folder` as found

Temporaries are named `.<name>.tmp-<pid>`; `remove_stale_temporaries` sweeps the ones a killed
writer left behind.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import time
from pathlib import Path

from rig.errors import RigError

TEMP_MARK = ".tmp-"


class OutputError(RigError, OSError):
    """An output that cannot be written (missing folder, a file where a folder should be, no
    permission, a full disk). Also an OSError with the cause's `errno` and the target as
    `filename`, for callers that catch those (the shell tells a full disk from a bad path)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""

    @classmethod
    def of(cls, path: str | os.PathLike, err: OSError) -> OutputError:
        """The OutputError of a failed write of `path`."""
        out = cls(f"cannot write {path}: {err.strerror or err}")
        out.errno, out.strerror, out.filename = err.errno, err.strerror, str(path)
        return out


def temp_path(path: str | os.PathLike) -> Path:
    """The temporary name under which `path` is written (same folder, so the rename is atomic)."""
    p = Path(path)
    return p.with_name(f".{p.name}{TEMP_MARK}{os.getpid()}")


class OutputFile:
    """A file written under a temporary name in the target's folder and renamed at the end.

    Usage: `with OutputFile(path) as out: out.file.write(...)`. On a clean exit the temporary
    file replaces `path`; on an exception (or `discard()`) it is removed. `fsync` flushes the
    data to the disk before the rename (a power cut then leaves the old file or the new one).
    An OSError of the block without a file name (a failed write to `file`: a full disk, a
    read-only one) comes out as an `OutputError` naming `path`.
    """

    def __init__(self, path: str | os.PathLike, *, fsync: bool = False) -> None:
        self.path = Path(path)
        self.temp_path = temp_path(self.path)
        self.fsync = fsync
        try:
            self.file = open(self.temp_path, "wb")  # noqa: SIM115 - closed in commit/discard
        except OSError as err:
            # Name the path the caller asked for, not the temporary name.
            raise OutputError.of(self.path, err) from err
        self.done = False

    def commit(self) -> None:
        if self.done:
            return
        self.done = True
        try:
            if self.fsync:
                self.file.flush()
                os.fsync(self.file.fileno())
            self.file.close()
            os.replace(self.temp_path, self.path)
        except OSError as err:
            self._remove()
            raise OutputError.of(self.path, err) from err
        except BaseException:
            self._remove()
            raise

    def discard(self) -> None:
        if self.done:
            return
        self.done = True
        with contextlib.suppress(OSError):
            self.file.close()
        self._remove()

    def _remove(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.temp_path)

    def __enter__(self) -> OutputFile:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None = None, *_: object
    ) -> None:
        if exc_type is None:
            self.commit()
            return
        self.discard()
        if isinstance(exc, OSError) and not isinstance(exc, OutputError) and not exc.filename:
            raise OutputError.of(self.path, exc) from exc


def atomic_write(path: str | os.PathLike, data: bytes, *, fsync: bool = True) -> Path:
    """Write `data` to `path` (creating its folder) so that `path` is either absent, its old
    content, or complete."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutputError.of(path, err) from err
    with OutputFile(path, fsync=fsync) as out:
        out.file.write(data)
    return path


class NewEntries:
    """Leaves `folder` as it was found when the block fails: on an Exception the entries
    created in it since the start (and the folder itself, if the block created it) are
    removed. `keep()` ends the guard once the outputs are worth keeping (a run that can be
    resumed). A Ctrl-C (KeyboardInterrupt) keeps them: an interrupted run resumes.
    Entries that were there before are left alone, changed or not."""

    def __init__(self, folder: str | os.PathLike) -> None:
        self.folder = Path(folder)
        self.existed = self.folder.is_dir()
        self.before = set(os.listdir(self.folder)) if self.existed else set()
        self.active = True

    def keep(self) -> None:
        self.active = False

    def __enter__(self) -> NewEntries:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, *_: object
    ) -> None:
        if exc_type is None or not self.active or not issubclass(exc_type, Exception):
            return
        if not self.existed:
            shutil.rmtree(self.folder, ignore_errors=True)
            return
        with contextlib.suppress(OSError):
            for name in set(os.listdir(self.folder)) - self.before:
                entry = self.folder / name
                if entry.is_dir() and not entry.is_symlink():
                    shutil.rmtree(entry, ignore_errors=True)
                else:
                    entry.unlink(missing_ok=True)


def remove_stale_temporaries(root: str | os.PathLike) -> int:
    """Delete the temporary files a killed writer left under `root`; returns how many."""
    n = 0
    for p in Path(root).rglob(f".*{TEMP_MARK}*"):
        if p.is_file():
            p.unlink(missing_ok=True)
            n += 1
    return n


class OutputFolder:
    """A folder filled under a temporary name beside `path` and swapped in at the end.

    Usage: `with OutputFolder(path) as tmp: write into tmp`. On a clean exit `tmp` replaces
    `path` (an existing `path` is moved aside first and deleted after); on an exception the
    temporary folder is deleted and `path` is untouched.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.temp_path = temp_path(self.path)

    def __enter__(self) -> Path:
        shutil.rmtree(self.temp_path, ignore_errors=True)
        try:
            self.temp_path.mkdir()
        except OSError as err:
            raise OutputError.of(self.path, err) from err
        return self.temp_path

    def __exit__(self, exc_type: type[BaseException] | None, *_: object) -> None:
        if exc_type is not None:
            shutil.rmtree(self.temp_path, ignore_errors=True)
            return
        try:
            replace_folder(self.temp_path, self.path)
        except OSError as err:
            shutil.rmtree(self.temp_path, ignore_errors=True)
            raise OutputError.of(self.path, err) from err


def replace_folder(new: Path, dest: Path) -> None:
    """Put folder `new` at `dest`, replacing what is there: the old folder is renamed aside
    first, so `dest` is never a mix of the two."""
    old = None
    if dest.exists():
        old = dest.with_name(f".{dest.name}-old-{time.time_ns()}")
        dest.rename(old)
    new.rename(dest)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
