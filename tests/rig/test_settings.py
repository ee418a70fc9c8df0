"""rig.settings: strict YAML, one error format, bounded alias expansion."""

from __future__ import annotations

import time

import pytest
from pydantic import BaseModel, ConfigDict

from rig.errors import RigError
from rig.settings import (
    MAX_YAML_NODES,
    dump_yaml,
    load_settings,
    parse_yaml,
    read_mapping,
    read_yaml,
)


class _Inner(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    rate: float = 1.0


class _Settings(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    name: str = "x"
    inner: _Inner = _Inner()


def _bomb(levels: int = 9) -> str:
    lines = ['a0: &a0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for i in range(1, levels):
        lines.append(f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]")
    return "\n".join(lines) + "\n"


def test_an_alias_bomb_is_refused_before_it_expands():
    text = _bomb()
    assert len(text) < 700  # 9^9 strings once expanded
    t0 = time.perf_counter()
    with pytest.raises(RigError, match=f"more than {MAX_YAML_NODES:,} nodes") as err:
        parse_yaml(text, "bomb.yaml", RigError)
    assert time.perf_counter() - t0 < 5  # not a timing assertion: a guard against hanging
    assert "lol" not in str(err.value)


def test_aliases_within_bounds_still_work():
    data = parse_yaml("base: &b {rate: 2.0}\ncopy: *b\n", "ok.yaml", RigError)
    assert data == {"base": {"rate": 2.0}, "copy": {"rate": 2.0}}


def test_a_recursive_alias_is_refused():
    with pytest.raises(RigError, match="recursive alias"):
        parse_yaml("a: &a [1, *a]\n", "loop.yaml", RigError)


def test_one_error_format_naming_every_bad_key(tmp_path):
    p = tmp_path / "s.yaml"
    p.write_text("name: [1]\ninner: {rate: fast, extra: 1}\ntypo: 2\n")
    with pytest.raises(RigError) as err:
        load_settings(p, _Settings, RigError)
    msg = str(err.value)
    assert msg.startswith(f"{p}: ")
    assert "name: " in msg and "inner.rate: " in msg
    assert "inner.extra: unknown key" in msg and "typo: unknown key" in msg
    assert "\n" not in msg


def test_file_problems_are_one_line_errors(tmp_path):
    with pytest.raises(RigError, match="no such file"):
        read_yaml(tmp_path / "absent.yaml", RigError)
    with pytest.raises(RigError, match="expected a file, got a directory"):
        read_yaml(tmp_path, RigError)
    (tmp_path / "bin.yaml").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(RigError, match="cannot be read"):
        read_yaml(tmp_path / "bin.yaml", RigError)
    (tmp_path / "bad.yaml").write_text("a: [1, 2\n")
    with pytest.raises(RigError, match="not valid YAML") as err:
        read_yaml(tmp_path / "bad.yaml", RigError)
    assert "\n" not in str(err.value)
    (tmp_path / "list.yaml").write_text("- 1\n")
    with pytest.raises(RigError, match="expected a mapping of settings, got list"):
        read_mapping(tmp_path / "list.yaml", RigError)
    (tmp_path / "empty.yaml").write_text("")
    assert read_mapping(tmp_path / "empty.yaml", RigError) == {}


def test_dump_keeps_key_order_and_short_lists_inline():
    text = dump_yaml({"b": 1, "a": [1, 2, 3], "m": [[1, 0], [0, 1]]})
    assert text.splitlines()[:2] == ["b: 1", "a: [1, 2, 3]"]
    assert parse_yaml(text, "t", RigError) == {"b": 1, "a": [1, 2, 3], "m": [[1, 0], [0, 1]]}
