"""ROS 1 and CDR (ROS 2) serialisation of messages, driven by their field definitions, with
arrays decoded as numpy arrays in one step.

`codec(store, msgtype, encoding)` compiles a message type of a rosbags typestore into a `Codec`
whose `decode(raw)` gives nested dicts: primitives as Python numbers, strings as str, primitive
arrays and sequences as numpy arrays (a view of the message bytes), and a sequence of plain
structs (every field a fixed-size primitive, such as Livox's CustomPoint) as one numpy record
array viewed straight out of the bytes. `encode(value)` is the inverse.

The two encodings differ in three ways. ROS 1 packs every field with no padding, strings are a
u32 length and the bytes. CDR (ROS 2) starts with a 4-byte encapsulation header (byte 1: 1 for
little-endian), aligns each primitive to its own size relative to the end of that header, and a
string's length counts a trailing NUL. So a CustomPoint (u32, 3 x f32, 3 x u8) takes 19 bytes in
ROS 1 and 20 in CDR, the next point's u32 being aligned to 4.

Malformed input raises FormatError: a length that runs past the message, a bad encapsulation
header, bytes left over, a string that is not UTF-8.
"""

from __future__ import annotations

import itertools
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

from rig.errors import FormatError

# rosbags' node types
_BASE, _NAME, _ARRAY, _SEQUENCE = 1, 2, 3, 4

# primitive name -> (struct character, numpy kind, size)
_PRIMITIVES: dict[str, tuple[str, str, int]] = {
    "bool": ("?", "?", 1),
    "byte": ("B", "u1", 1),
    "char": ("B", "u1", 1),
    "octet": ("B", "u1", 1),
    "int8": ("b", "i1", 1),
    "uint8": ("B", "u1", 1),
    "int16": ("h", "i2", 2),
    "uint16": ("H", "u2", 2),
    "int32": ("i", "i4", 4),
    "uint32": ("I", "u4", 4),
    "int64": ("q", "i8", 8),
    "uint64": ("Q", "u8", 8),
    "float32": ("f", "f4", 4),
    "float64": ("d", "f8", 8),
}
CDR_HEADER = 4
MAX_ALIGN = 8
MAX_FIXED_ARRAY = 1 << 16  # elements; ROS's own fixed arrays hold at most 36 (covariances)


# --- the compiled type tree ---------------------------------------------------------------------


@dataclass(frozen=True)
class Prim:
    name: str
    char: str
    kind: str
    size: int


@dataclass(frozen=True)
class Str:
    pass


@dataclass(frozen=True)
class Msg:
    msgtype: str
    fields: tuple[tuple[str, Any], ...]  # (name, node)


@dataclass(frozen=True)
class Array:  # fixed length
    elem: Any
    length: int


@dataclass(frozen=True)
class Seq:  # u32 length, then the elements
    elem: Any


def _compile(store, node: int, desc: Any, seen: tuple[str, ...]) -> Any:
    if node == _BASE:
        name = desc[0]
        if name == "string":
            return Str()
        if name not in _PRIMITIVES:
            raise FormatError(f"unsupported field type {name!r} (wstring, wchar, fixed, float128)")
        return Prim(name, *_PRIMITIVES[name])
    if node == _NAME:
        return _compile_msg(store, desc, seen)
    if node in (_ARRAY, _SEQUENCE):
        (enode, edesc), length = desc
        elem = _compile(store, enode, edesc, seen)
        if node == _ARRAY and not 0 < int(length) <= MAX_FIXED_ARRAY:
            # a fixed array is planned as one struct of all its elements, before any message
            raise FormatError(
                f"a fixed array of {length} elements (at most {MAX_FIXED_ARRAY:,} are read)"
            )
        return Array(elem, int(length)) if node == _ARRAY else Seq(elem)
    raise FormatError(f"unknown field node type {node!r}")


def _compile_msg(store, msgtype: str, seen: tuple[str, ...] = ()) -> Msg:
    if msgtype in seen:
        raise FormatError(f"message type {msgtype} contains itself")
    try:
        fields = store.fielddefs[msgtype][1]
    except KeyError:
        raise FormatError(f"unknown message type {msgtype}") from None
    return Msg(
        msgtype,
        tuple((n, _compile(store, nd, d, (*seen, msgtype))) for n, (nd, d) in fields),
    )


def _flat(node: Any) -> list[Prim] | None:
    """The primitives of a fixed-size node in serialisation order; None if its size varies."""
    if isinstance(node, Prim):
        return [node]
    if isinstance(node, Array):
        inner = _flat(node.elem)
        return None if inner is None else inner * node.length
    if isinstance(node, Msg):
        out: list[Prim] = []
        for _, f in node.fields:
            inner = _flat(f)
            if inner is None:
                return None
            out += inner
        return out
    return None


def _align(pos: int, size: int, cdr: bool) -> int:
    return pos + (-pos % size) if cdr else pos


# --- runs of fixed-size fields: one struct call each ---------------------------------------------


class _Run:
    """Consecutive fixed-size fields of a message, read or written with one struct call. The
    layout of CDR padding depends on where the run starts (mod 8): one Struct per start."""

    __slots__ = ("_structs", "names", "nodes", "prims", "steps")

    def __init__(self, fields: list[tuple[str, Any]]) -> None:
        self.names = tuple(n for n, _ in fields)
        self.nodes = tuple(f for _, f in fields)
        prims: list[Prim] = []
        for f in self.nodes:
            prims += _flat(f) or []
        self.prims = tuple(prims)
        self._structs: dict[tuple[int, bool, str], struct.Struct] = {}
        # (name, primitives it takes, how to build its value: None for a primitive)
        self.steps = tuple((n, len(_flat(f) or []), _builder(f)) for n, f in fields)

    def values(self, flat: tuple) -> dict[str, Any]:
        """The run's field values from the flat tuple of its primitives."""
        out: dict[str, Any] = {}
        i = 0
        for name, width, build in self.steps:
            out[name] = flat[i] if build is None else build(flat[i : i + width])
            i += width
        return out

    def layout(self, start_mod: int, cdr: bool, order: str) -> struct.Struct:
        key = (start_mod, cdr, order)
        s = self._structs.get(key)
        if s is None:
            fmt, pos = order, start_mod
            for p in self.prims:
                pad = -pos % p.size if cdr else 0
                fmt += "x" * pad + p.char
                pos += pad + p.size
            s = self._structs[key] = struct.Struct(fmt)
        return s


def _builder(node: Any) -> Any:
    """A function from a fixed node's primitives (a tuple) to its value; None for a primitive.
    Messages of primitives and primitive arrays, the common cases, take one call."""
    if isinstance(node, Prim):
        return None
    if isinstance(node, Array) and isinstance(node.elem, Prim):
        dtype = np.dtype(node.elem.kind)
        return lambda flat: np.array(flat, dtype)
    if isinstance(node, Msg) and all(isinstance(f, Prim) for _, f in node.fields):
        names = tuple(n for n, _ in node.fields)
        return lambda flat: dict(zip(names, flat))
    return lambda flat: _build(node, flat, 0)[0]


def _build(node: Any, flat: tuple, i: int) -> tuple[Any, int]:
    """The value of a fixed node from the flat tuple of its primitives, from index i."""
    if isinstance(node, Prim):
        return flat[i], i + 1
    if isinstance(node, Array):
        if isinstance(node.elem, Prim):
            end = i + node.length
            return np.array(flat[i:end], np.dtype(node.elem.kind)), end
        items = []
        for _ in range(node.length):
            v, i = _build(node.elem, flat, i)
            items.append(v)
        return items, i
    out = {}
    for name, f in node.fields:
        out[name], i = _build(f, flat, i)
    return out, i


def _flatten(node: Any, value: Any, out: list) -> None:
    if isinstance(node, Prim):
        out.append(value)
    elif isinstance(node, Array):
        items = list(np.asarray(value).tolist()) if isinstance(node.elem, Prim) else list(value)
        if len(items) != node.length:
            raise FormatError(f"expected {node.length} array elements, got {len(items)}")
        for v in items:
            _flatten(node.elem, v, out)
    else:
        for name, f in node.fields:
            _flatten(f, value[name], out)


# --- struct sequences: numpy record arrays -------------------------------------------------------


@dataclass(frozen=True)
class StructLayout:
    """A sequence element of fixed-size primitives as a numpy dtype: `dtype` (itemsize: one
    element without trailing padding), `stride` between elements, and the alignment the first
    element starts at."""

    dtype: np.dtype
    stride: int
    first_align: int


def _struct_layout(node: Any, start_mod: int, cdr: bool, order: str) -> StructLayout | None:
    """The layout of a sequence of `node` whose first element starts at `start_mod` (mod 8), or
    None when the elements do not all share one layout (then they are read one by one)."""
    prims = _flat(node)
    if prims is None:
        return None
    names = _field_names(node, "")
    first = prims[0].size
    starts, layouts = [], []
    pos = _align(start_mod, first, cdr)
    for _ in range(MAX_ALIGN + 1):
        starts.append(pos)
        offs, p = [], pos
        for prim in prims:
            p = _align(p, prim.size, cdr)
            offs.append(p - pos)
            p += prim.size
        layouts.append((tuple(offs), p - pos))
        pos = _align(p, first, cdr)
    strides = {b - a for a, b in itertools.pairwise(starts)}
    if len(strides) != 1 or len(set(layouts)) != 1:
        return None
    offsets, itemsize = layouts[0]
    dtype = np.dtype(
        {
            "names": names,
            "formats": [
                np.dtype(order + p.kind) if p.size > 1 else np.dtype(p.kind) for p in prims
            ],
            "offsets": list(offsets),
            "itemsize": itemsize,
        }
    )
    return StructLayout(dtype, strides.pop(), first)


def _field_names(node: Any, prefix: str) -> list[str]:
    if isinstance(node, Prim):
        return [prefix or "value"]
    if isinstance(node, Array):
        return [n for k in range(node.length) for n in _field_names(node.elem, f"{prefix}[{k}]")]
    out = []
    for name, f in node.fields:
        out += _field_names(f, f"{prefix}.{name}" if prefix else name)
    return out


# --- the codec -----------------------------------------------------------------------------------


class _Reader:
    __slots__ = ("buf", "cdr", "end", "order", "origin", "pos", "raw")

    def __init__(self, raw: bytes | memoryview, cdr: bool) -> None:
        self.raw = raw
        self.buf = memoryview(raw).cast("B")
        self.cdr = cdr
        self.end = len(self.buf)
        if cdr:
            if self.end < CDR_HEADER or self.buf[0] != 0 or self.buf[1] not in (0, 1):
                head = bytes(self.buf[:4]).hex(" ")
                raise FormatError(f"expected a CDR message (00 01 or 00 00 ...), got {head!r}")
            self.order = "<" if self.buf[1] == 1 else ">"
            self.origin = CDR_HEADER
        else:
            self.order, self.origin = "<", 0
        self.pos = 0  # relative to origin

    def need(self, n: int, what: str) -> int:
        """The absolute offset of the next n bytes; FormatError when the message is shorter."""
        at = self.origin + self.pos
        if n < 0 or at + n > self.end:
            raise FormatError(
                f"{what} needs {n} bytes at byte {at}, the {self.end}-byte message ends first"
            )
        return at

    def align(self, size: int) -> None:
        if self.cdr:
            self.pos += -self.pos % size

    def u32(self, what: str) -> int:
        self.align(4)
        at = self.need(4, what)
        self.pos += 4
        return int.from_bytes(self.buf[at : at + 4], "little" if self.order == "<" else "big")


class Codec:
    """decode / encode of one message type in one encoding ("ros1" or "cdr")."""

    def __init__(self, root: Msg, encoding: str) -> None:
        if encoding not in ("ros1", "cdr"):
            raise FormatError(f"expected the ros1 or cdr encoding, got {encoding!r}")
        self.root = root
        self.msgtype = root.msgtype
        self.encoding = encoding
        self.cdr = encoding == "cdr"
        self._plans: dict[int, list] = {}

    # decoding

    def decode(self, raw: bytes | memoryview) -> dict[str, Any]:
        """The message as nested dicts (see the module docstring); FormatError if malformed,
        including bytes left over past its last field (CDR may pad up to 3 bytes)."""
        r = _Reader(raw, self.cdr)
        value = self._msg(self.root, r)
        left = r.end - r.origin - r.pos
        if left > (3 if self.cdr else 0):
            raise FormatError(f"{self.msgtype}: {left} bytes left over after the last field")
        return value

    def _plan(self, node: Msg) -> list:
        """The fields of a message grouped into runs of fixed-size fields and single others."""
        plan = self._plans.get(id(node))
        if plan is None:
            plan, run = [], []
            for name, f in node.fields:
                if _flat(f) is not None:
                    run.append((name, f))
                    continue
                if run:
                    plan.append(_Run(run))
                    run = []
                plan.append((name, f))
            if run:
                plan.append(_Run(run))
            self._plans[id(node)] = plan
        return plan

    def _msg(self, node: Msg, r: _Reader) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for step in self._plan(node):
            if isinstance(step, _Run):
                s = step.layout(r.pos % MAX_ALIGN, self.cdr, r.order)
                at = r.need(s.size, f"{self.msgtype}.{step.names[0]}")
                r.pos += s.size
                out.update(step.values(s.unpack_from(r.buf, at)))
            else:
                name, f = step
                out[name] = self._value(f, r, f"{self.msgtype}.{name}")
        return out

    def _value(self, node: Any, r: _Reader, what: str) -> Any:
        if isinstance(node, Str):
            return self._str(r, what)
        if isinstance(node, Msg):
            return self._msg(node, r)
        if isinstance(node, Array | Seq):
            n = node.length if isinstance(node, Array) else r.u32(what)
            return self._items(node.elem, n, r, what)
        return self._fixed(node, r, what)

    def _fixed(self, node: Any, r: _Reader, what: str) -> Any:
        s = _Run([("value", node)]).layout(r.pos % MAX_ALIGN, self.cdr, r.order)
        at = r.need(s.size, what)
        r.pos += s.size
        return _build(node, s.unpack_from(r.buf, at), 0)[0]

    def _str(self, r: _Reader, what: str) -> str:
        n = r.u32(what)
        at = r.need(n, what)
        r.pos += n
        data = bytes(r.buf[at : at + n])
        if self.cdr:
            if not n or data[-1] != 0:
                raise FormatError(f"{what}: a CDR string must end in NUL")
            data = data[:-1]
        try:
            return data.decode("utf-8")
        except UnicodeDecodeError as err:
            raise FormatError(f"{what}: not UTF-8 text ({err.reason} at {err.start})") from None

    def _items(self, elem: Any, n: int, r: _Reader, what: str) -> Any:
        if isinstance(elem, Prim):
            r.align(elem.size)
            at = r.need(n * elem.size, f"{what} ({n} x {elem.name})")
            r.pos += n * elem.size
            dtype = np.dtype(r.order + elem.kind) if elem.size > 1 else np.dtype(elem.kind)
            return np.frombuffer(r.raw, dtype, n, at)
        layout = _struct_layout(elem, r.pos % MAX_ALIGN, self.cdr, r.order) if n else None
        if layout is not None:
            r.align(layout.first_align)
            size = (n - 1) * layout.stride + layout.dtype.itemsize
            at = r.need(size, f"{what} ({n} x {layout.dtype.itemsize}-byte elements)")
            r.pos += size
            return np.ndarray((n,), layout.dtype, r.raw, at, (layout.stride,))
        # Guard the loop below: every element takes at least one byte.
        r.need(n, f"{what} ({n} elements)")
        return [self._value(elem, r, what) for _ in range(n)]

    # encoding

    def encode(self, value: dict[str, Any]) -> bytes:
        """The message bytes of `value` (nested dicts as `decode` gives; a struct sequence may be
        any numpy record array with the element's field names)."""
        w = _Writer(self.cdr)
        try:
            self._put_msg(self.root, value, w)
        except struct.error as err:  # a value beyond its field's type (a stamp past 2038, ...)
            raise FormatError(
                f"{self.root.msgtype}: a value does not fit its field ({err})"
            ) from None
        return bytes(w.out)

    def _put_msg(self, node: Msg, value: dict[str, Any], w: _Writer) -> None:
        for step in self._plan(node):
            if isinstance(step, _Run):
                flat: list = []
                for name, f in zip(step.names, step.nodes):
                    _flatten(f, value[name], flat)
                w.out += step.layout(w.pos % MAX_ALIGN, self.cdr, "<").pack(*flat)
            else:
                name, f = step
                self._put(f, value[name], w)

    def _put(self, node: Any, value: Any, w: _Writer) -> None:
        if isinstance(node, Str):
            data = str(value).encode("utf-8") + (b"\0" if self.cdr else b"")
            w.u32(len(data))
            w.out += data
        elif isinstance(node, Msg):
            self._put_msg(node, value, w)
        elif isinstance(node, Array | Seq):
            if isinstance(node, Seq):
                w.u32(len(value))
            elif len(value) != node.length:
                raise FormatError(f"expected {node.length} array elements, got {len(value)}")
            self._put_items(node.elem, value, w)
        else:
            flat: list = []
            _flatten(node, value, flat)
            w.out += _Run([("value", node)]).layout(w.pos % MAX_ALIGN, self.cdr, "<").pack(*flat)

    def _put_items(self, elem: Any, value: Any, w: _Writer) -> None:
        if isinstance(elem, Prim):
            w.align(elem.size)
            w.out += np.ascontiguousarray(value, np.dtype("<" + elem.kind)).tobytes()
            return
        n = len(value)
        layout = _struct_layout(elem, w.pos % MAX_ALIGN, self.cdr, "<") if n else None
        if layout is None:
            for v in value:
                self._put(elem, v, w)
            return
        w.align(layout.first_align)
        names = layout.dtype.names or ()
        fields: Any = layout.dtype.fields
        spec: Any = {
            "names": list(names),
            "formats": [fields[k][0] for k in names],
            "offsets": [fields[k][1] for k in names],
            "itemsize": layout.stride,
        }
        padded = np.dtype(spec)
        out = np.zeros(n, padded)
        for k in names:
            out[k] = value[k]
        w.out += out.tobytes()[: (n - 1) * layout.stride + layout.dtype.itemsize]


class _Writer:
    __slots__ = ("cdr", "out")

    def __init__(self, cdr: bool) -> None:
        self.cdr = cdr
        self.out = bytearray(b"\x00\x01\x00\x00" if cdr else b"")

    @property
    def pos(self) -> int:
        return len(self.out) - (CDR_HEADER if self.cdr else 0)

    def align(self, size: int) -> None:
        if self.cdr:
            self.out += bytes(-self.pos % size)

    def u32(self, n: int) -> None:
        self.align(4)
        self.out += int(n).to_bytes(4, "little")


def codec(store, msgtype: str, encoding: str) -> Codec:
    """The codec of `msgtype` in a rosbags typestore, for "ros1" or "cdr"; FormatError for a type
    the store does not hold."""
    return Codec(_compile_msg(store, msgtype), encoding)
