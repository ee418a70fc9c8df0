"""The toolkit's one way of reading settings and descriptions: strict YAML into pydantic models,
with one error format (`<source>: <key.path>: <problem>; ...`) whatever the file.

YAML is composed into its node graph first and its size with every alias expanded is checked
before any Python object is built, so a few hundred bytes of nested aliases (a "billion laughs"
file) are refused at once instead of growing to gigabytes.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ValidationError

from rig.errors import LeadError

M = TypeVar("M", bound=BaseModel)

# Nodes a document may expand to (scalars, sequences and mappings, aliases counted each time
# they are used): far above any rig.yaml or config, far below what exhausts memory.
MAX_YAML_NODES = 1_000_000

_Loader: type = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _expanded_size(node: yaml.Node, limit: int) -> int:
    """Nodes of the document with every alias expanded, counting stops past `limit`."""
    sizes: dict[int, int] = {}
    active: set[int] = set()

    def size(n: yaml.Node) -> int:
        key = id(n)
        if key in sizes:
            return sizes[key]
        if key in active:
            raise ValueError("a recursive alias (a node that contains itself)")
        total = 1
        if isinstance(n, yaml.SequenceNode | yaml.MappingNode):
            active.add(key)
            children = (
                n.value if isinstance(n, yaml.SequenceNode) else [c for kv in n.value for c in kv]
            )
            for child in children:
                total += size(child)
                if total > limit:
                    break
            active.discard(key)
        sizes[key] = total
        return total

    return size(node)


def parse_yaml(text: str, source: str, error: type[LeadError]) -> Any:
    """One YAML document as Python data (None when empty); `error` naming `source` when it is
    not valid YAML or expands past `MAX_YAML_NODES` nodes."""
    loader = _Loader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        try:
            n = _expanded_size(node, MAX_YAML_NODES)
        except ValueError as err:
            raise error(f"{source}: not valid settings YAML: {err}") from None
        if n > MAX_YAML_NODES:
            raise error(
                f"{source}: the YAML expands to more than {MAX_YAML_NODES:,} nodes (nested "
                "aliases?); settings files are far smaller"
            )
        return loader.construct_document(node)
    except yaml.YAMLError as err:
        raise error(f"{source}: not valid YAML: {_one_line(err)}") from None
    finally:
        loader.dispose()


def read_yaml(path: str | os.PathLike, error: type[LeadError]) -> Any:
    """A YAML file as Python data (`parse_yaml`); `error` when it is missing or not text."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"{p}: no such file") from None
    except IsADirectoryError:
        raise error(f"{p}: expected a file, got a directory") from None
    except UnicodeDecodeError:
        raise error(f"{p}: cannot be read: not UTF-8 text") from None
    except OSError as err:
        raise error(f"{p}: cannot be read: {err.strerror or err}") from None
    return parse_yaml(text, str(p), error)


def as_mapping(data: Any, source: str, error: type[LeadError]) -> dict[str, Any]:
    """`data` as a mapping of settings ({} for an empty document)."""
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise error(f"{source}: expected a mapping of settings, got {type(data).__name__}")
    return data


def read_mapping(path: str | os.PathLike, error: type[LeadError]) -> dict[str, Any]:
    """A YAML file of settings as a mapping ({} when empty)."""
    return as_mapping(read_yaml(path, error), str(path), error)


def validation_message(err: ValidationError) -> str:
    """Every problem pydantic found, as `key.path: problem` joined by '; ' (one line)."""
    parts = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "(top level)"
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "extra_forbidden":
            msg = "unknown key"
        parts.append(f"{loc}: {_one_line(msg)}")
    return "; ".join(parts)


def validate(model: type[M], data: Any, source: str, error: type[LeadError]) -> M:
    """`data` validated into `model`; `error` naming `source` and each bad key otherwise."""
    try:
        return model.model_validate(data)
    except ValidationError as err:
        raise error(f"{source}: {validation_message(err)}") from None


def load_settings(path: str | os.PathLike, model: type[M], error: type[LeadError]) -> M:
    """A YAML file validated into `model` (a mapping at the top)."""
    return validate(model, read_mapping(path, error), str(path), error)


class FlowListDumper(yaml.SafeDumper):
    """Writes lists of scalars on one line (`[1, 2, 3]`) and everything else in block style."""


def _flow_list(dumper: yaml.SafeDumper, data: list) -> yaml.Node:
    flow = all(not isinstance(x, list | dict) for x in data)
    return dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=flow)


FlowListDumper.add_representer(list, _flow_list)


def dump_yaml(data: Any) -> str:
    """YAML text of plain data, keys in their given order, short lists inline."""
    return yaml.dump(data, Dumper=FlowListDumper, sort_keys=False, width=100)
