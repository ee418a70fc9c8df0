"""rig.files: every output appears whole or not at all."""

from __future__ import annotations

import pytest

from rig.files import (
    OutputError,
    OutputFile,
    OutputFolder,
    atomic_write,
    remove_stale_temporaries,
    temp_path,
)


def test_output_file_appears_only_on_commit(tmp_path):
    target = tmp_path / "out.bin"
    with OutputFile(target) as out:
        out.file.write(b"abc")
        assert not target.exists() and temp_path(target).exists()
    assert target.read_bytes() == b"abc"
    assert not temp_path(target).exists()


def test_output_file_leaves_the_old_file_on_error(tmp_path):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError), OutputFile(target) as out:
        out.file.write(b"new, half written")
        raise RuntimeError("stop")
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.bin"]


def test_an_unwritable_target_names_the_target_not_the_temporary(tmp_path):
    (tmp_path / "file").write_text("a file, not a folder")
    with pytest.raises(OutputError, match=r"cannot write .*file/out\.bin") as err:
        OutputFile(tmp_path / "file" / "out.bin")
    assert ".tmp-" not in str(err.value)
    assert isinstance(err.value, OSError)
    with pytest.raises(OutputError):
        atomic_write(tmp_path / "file" / "deeper" / "out.bin", b"x")


def test_atomic_write_creates_its_folder(tmp_path):
    p = atomic_write(tmp_path / "a" / "b" / "c.txt", b"hello", fsync=True)
    assert p.read_bytes() == b"hello"


def test_output_folder_swaps_in_whole_or_not_at_all(tmp_path):
    dest = tmp_path / "qa"
    dest.mkdir()
    (dest / "old.png").write_bytes(b"old")
    with pytest.raises(ValueError), OutputFolder(dest) as tmp:
        (tmp / "new.png").write_bytes(b"new")
        raise ValueError("fail half way")
    assert sorted(p.name for p in dest.iterdir()) == ["old.png"]
    with OutputFolder(dest) as tmp:
        (tmp / "new.png").write_bytes(b"new")
    assert sorted(p.name for p in dest.iterdir()) == ["new.png"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["qa"]


def test_stale_temporaries_are_swept(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / ".x.tif.tmp-4242").write_bytes(b"half")
    (tmp_path / "sub" / "x.tif").write_bytes(b"whole")
    assert remove_stale_temporaries(tmp_path) == 1
    assert [p.name for p in (tmp_path / "sub").iterdir()] == ["x.tif"]
