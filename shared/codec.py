"""msgpack codec for flextrack messages, with validation on the way in.

A message is a dataclass decorated with `@message("Name", version)`. On the wire it is a
msgpack map `{"type": name, "v": version, <fields>}`; numpy arrays travel as
`{"nd": dtype, "shape": [...], "data": raw bytes}` (little-endian, C order).

Array fields declare their shape with symbols, e.g. `array_field(("N", "J"))`: when a
message is decoded every symbol must bind to one size across all its fields, and callers
can pin symbols (`decode(data, JointCommand, dims={"J": 7})`). Decoding also checks dtype,
finiteness and schema version, and raises `DecodeError` saying what was expected.

Before anything is unpacked, the raw payload is held against its type's largest legal size
(`max_bytes`: the array fields at the largest shapes the symbols may take, `SYMBOL_BOUNDS` or
the caller's pinned dims, plus a fixed allowance per other field), then its msgpack headers are
walked without building anything (`_check_structure`: at most `MAX_DEPTH` levels of nesting and
`MAX_OBJECTS` objects). A 100 MB payload or a map of 2 million entries is refused in
microseconds and leaves memory where it was.

    >>> raw = encode(JointCommand(seq=1, stamp=0.0, position=np.zeros(7)))
    >>> decode(raw, JointCommand, dims={"J": 7}).seq
    1
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types
import typing
from collections.abc import Callable
from typing import Any, TypeVar

import msgpack
import numpy as np

from shared.errors import FlextrackError

T = TypeVar("T")

_REGISTRY: dict[str, type] = {}
_ALLOWED_DTYPES = {
    "<f8": np.float64,
    "<f4": np.float32,
    "<i8": np.int64,
    "<i4": np.int32,
    "|u1": np.uint8,
}


# The largest legal size of each shape symbol on the wire when the receiver has not pinned it:
# J joints (Baxter 7; the standard driver's two arms 14), N samples (the robot takes 10,000
# ticks per trajectory, inference 20,000 samples per request; 30,000 leaves room for a larger
# --max-samples within shared.transport.MAX_MESSAGE_BYTES).
SYMBOL_BOUNDS = {"J": 32, "N": 30_000}
NUMBER_BYTES = 16  # an int, float or bool field on the wire, with its key
TEXT_BYTES = 16 * 1024  # a str or bytes field (ids, names, an error message)
CONTAINER_BYTES = 64 * 1024  # a list or dict field (joint names, parameters, models)
ARRAY_OVERHEAD = 128  # an array's {nd, shape, data} map around its raw bytes
MAX_DEPTH = 16  # nesting levels a message may use (theirs: 5 at most)
MAX_OBJECTS = 4096  # msgpack objects in one message (the emulator's RobotInfo: ~300)


class DecodeError(FlextrackError, ValueError):
    """Bytes that are not a valid message of the expected type and version."""


@dataclasses.dataclass(frozen=True)
class ArraySpec:
    shape: tuple[str | int, ...]
    dtype: str = "<f8"
    finite: bool = True


def array_field(
    shape: tuple[str | int, ...], dtype: str = "<f8", *, finite: bool = True, optional: bool = False
) -> Any:
    """A numpy array field with a symbolic shape; `optional` fields may be None."""
    meta = {"array": ArraySpec(tuple(shape), dtype, finite), "optional": optional}
    if optional:
        return dataclasses.field(default=None, metadata=meta)
    return dataclasses.field(metadata=meta)


def message(name: str, version: int) -> Callable[[type[T]], type[T]]:
    """Register a dataclass as a wire message with a schema name and version."""

    def wrap(cls: type[T]) -> type[T]:
        if name in _REGISTRY and _REGISTRY[name] is not cls:
            raise RuntimeError(f"message name {name!r} registered twice")
        cls.SCHEMA_NAME = name  # type: ignore[attr-defined]
        cls.SCHEMA_VERSION = version  # type: ignore[attr-defined]
        _REGISTRY[name] = cls
        return cls

    return wrap


def _pack_value(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        arr = np.ascontiguousarray(value)
        dt = arr.dtype.newbyteorder("<") if arr.dtype.byteorder == ">" else arr.dtype
        arr = arr.astype(dt, copy=False)
        return {"nd": arr.dtype.str, "shape": list(arr.shape), "data": arr.tobytes()}
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {k: _pack_value(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_pack_value(v) for v in value]
    return value


def encode(msg: Any) -> bytes:
    """Serialize a registered message dataclass to msgpack bytes. Raises ValueError for a
    message over its type's cap (`max_bytes`): every receiver would refuse it."""
    cls = type(msg)
    if getattr(cls, "SCHEMA_NAME", None) not in _REGISTRY:
        raise TypeError(f"{cls.__name__} is not a registered flextrack message")
    body: dict[str, Any] = {"type": cls.SCHEMA_NAME, "v": cls.SCHEMA_VERSION}
    for f in dataclasses.fields(msg):
        body[f.name] = _pack_value(getattr(msg, f.name))
    raw = msgpack.packb(body, use_bin_type=True)
    if len(raw) > max_bytes(cls):
        raise ValueError(
            f"{cls.SCHEMA_NAME} of {len(raw)} bytes is over its cap of {max_bytes(cls)} bytes"
        )
    return raw


def _field_bytes(f: dataclasses.Field, hint: Any, dims: dict[str, int]) -> int:
    spec = f.metadata.get("array")
    if spec is not None:
        elems = math.prod(
            s if isinstance(s, int) else dims.get(s, SYMBOL_BOUNDS.get(s, 0)) for s in spec.shape
        )
        return ARRAY_OVERHEAD + len(f.name) + 8 * elems  # 8: the widest allowed dtype
    origin = typing.get_origin(hint)
    kinds = typing.get_args(hint) if origin in (typing.Union, types.UnionType) else (hint,)
    bases = {typing.get_origin(t) or t for t in kinds}
    if bases & {list, tuple, dict}:
        return CONTAINER_BYTES
    if bases & {str, bytes}:
        return TEXT_BYTES
    return NUMBER_BYTES + len(f.name)


@functools.cache
def _max_bytes(cls: type, dims: tuple[tuple[str, int], ...]) -> int:
    hints, fields = _schema(cls)
    pinned = {k: min(v, SYMBOL_BOUNDS.get(k, v)) for k, v in dims}
    return 64 + sum(_field_bytes(f, hints[name], pinned) for name, f in fields.items())


def max_bytes(cls: type, dims: dict[str, int] | None = None) -> int:
    """The largest legal encoding of message `cls`, given the receiver's pinned `dims`
    (`SYMBOL_BOUNDS` for the others): the per-key cap a payload is held against before
    anything is decoded."""
    return _max_bytes(cls, tuple(sorted((dims or {}).items())))


def _unpack_array(name: str, raw: Any, spec: ArraySpec, dims: dict[str, int]) -> np.ndarray:
    if not isinstance(raw, dict) or set(raw) != {"nd", "shape", "data"}:
        raise DecodeError(
            f"field {name!r}: expected an array {{nd, shape, data}}, got {type(raw).__name__}"
        )
    dtype = raw["nd"]
    if dtype not in _ALLOWED_DTYPES:
        raise DecodeError(
            f"field {name!r}: dtype {dtype!r} not allowed (one of {sorted(_ALLOWED_DTYPES)})"
        )
    shape = raw["shape"]
    if not isinstance(shape, list) or not all(isinstance(s, int) and s >= 0 for s in shape):
        raise DecodeError(f"field {name!r}: bad shape {shape!r}")
    if len(shape) != len(spec.shape):
        raise DecodeError(
            f"field {name!r}: expected {len(spec.shape)}-d array {spec.shape}, "
            f"got shape {tuple(shape)}"
        )
    for sym, size in zip(spec.shape, shape, strict=True):
        if isinstance(sym, int):
            if size != sym:
                raise DecodeError(
                    f"field {name!r}: expected shape {spec.shape}, got {tuple(shape)}"
                )
        elif dims.setdefault(sym, size) != size:
            raise DecodeError(
                f"field {name!r}: dimension {sym}={size} but expected {sym}={dims[sym]}"
            )
    data = raw["data"]
    if not isinstance(data, bytes) or len(data) != math.prod(shape) * np.dtype(dtype).itemsize:
        raise DecodeError(
            f"field {name!r}: data length does not match shape {tuple(shape)} {dtype}"
        )
    arr = np.frombuffer(data, dtype=dtype).reshape(shape)
    want = np.dtype(spec.dtype)
    if arr.dtype.kind != want.kind:
        raise DecodeError(
            f"field {name!r}: expected dtype kind {want.kind!r} ({spec.dtype}), got {dtype}"
        )
    arr = arr.astype(want)  # also copies: the result is writable and owns its memory
    if spec.finite and arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise DecodeError(f"field {name!r}: contains NaN or inf")
    return arr


def _check_scalar(name: str, value: Any, hint: Any) -> Any:
    origin = typing.get_origin(hint)
    allowed = typing.get_args(hint) if origin in (typing.Union, types.UnionType) else (hint,)
    if value is None and type(None) in allowed:
        return None
    for t in allowed:
        base = typing.get_origin(t) or t
        if base is float and isinstance(value, int | float) and not isinstance(value, bool):
            if not math.isfinite(float(value)):
                raise DecodeError(f"field {name!r}: NaN or inf")
            return float(value)
        if base is int and isinstance(value, int) and not isinstance(value, bool):
            return value
        if base in (bool, str, bytes) and isinstance(value, base):
            return value
        if base in (list, tuple) and isinstance(value, list):
            return tuple(value) if base is tuple else value
        if base is dict and isinstance(value, dict):
            return value
    raise DecodeError(f"field {name!r}: expected {hint}, got {type(value).__name__}")


def peek_type(data: bytes) -> tuple[str, int]:
    """(schema name, version) of raw bytes without full validation."""
    body = _unpack_map(data)
    return body.get("type", "?"), body.get("v", -1)


def _header_table() -> tuple[tuple[int, int, int], ...]:
    """For each msgpack header byte: (kind, a, b). _SKIP: a bytes follow; _ITEMS: a container
    of a items; _SIZED: str/bin/ext, its length in the next a bytes, then b more; _COUNTED: a
    container, its count in the next a bytes, b items per count; _BAD: not msgpack."""
    table = [(_BAD, 0, 0)] * 256
    for h in [*range(0x00, 0x80), *range(0xE0, 0x100)]:
        table[h] = (_SKIP, 0, 0)  # fixint
    for h in range(0x80, 0x90):
        table[h] = (_ITEMS, 2 * (h & 0x0F), 0)  # fixmap: a key and a value per entry
    for h in range(0x90, 0xA0):
        table[h] = (_ITEMS, h & 0x0F, 0)  # fixarray
    for h in range(0xA0, 0xC0):
        table[h] = (_SKIP, h & 0x1F, 0)  # fixstr
    fixed = (0, 0, 0, 4, 8, 1, 2, 4, 8, 1, 2, 4, 8, 2, 3, 5, 9, 17)  # nil, bools, numbers, fixext
    for h, n in zip(bytes.fromhex("c0c2c3cacbcccdcecfd0d1d2d3d4d5d6d7d8"), fixed, strict=True):
        table[h] = (_SKIP, n, 0)
    for h, n in zip(bytes.fromhex("c4c5c6d9dadb"), (1, 2, 4, 1, 2, 4), strict=True):
        table[h] = (_SIZED, n, 0)  # bin, str
    for h, n in zip(bytes.fromhex("c7c8c9"), (1, 2, 4), strict=True):
        table[h] = (_SIZED, n, 1)  # ext: a type byte after the length
    for h, n, per in ((0xDC, 2, 1), (0xDD, 4, 1), (0xDE, 2, 2), (0xDF, 4, 2)):
        table[h] = (_COUNTED, n, per)  # array16/32, map16/32
    return tuple(table)


_BAD, _SKIP, _ITEMS, _SIZED, _COUNTED = range(5)
_HEADERS = _header_table()


def _check_structure(
    data: bytes, max_depth: int = MAX_DEPTH, max_objects: int = MAX_OBJECTS
) -> None:
    """Walk the msgpack headers of `data` without building any object: refuse nesting deeper
    than `max_depth`, more than `max_objects` objects, or a container announcing more items
    than there are bytes left. A fraction of a microsecond per object, stopping at the first
    limit: a hostile payload is refused before the unpacker allocates anything."""
    pos, end, objects = 0, len(data), 0
    open_items = [1]  # items still to read in each open container; the outermost is the body
    while open_items:
        if open_items[-1] == 0:
            open_items.pop()
            continue
        open_items[-1] -= 1
        objects += 1
        if pos >= end or objects > max_objects:
            if pos >= end:
                raise DecodeError(f"malformed msgpack: truncated at offset {pos}")
            raise DecodeError(f"payload has more than {max_objects} msgpack objects")
        kind, a, b = _HEADERS[data[pos]]
        pos += 1
        if kind == _SKIP:
            pos += a
            continue
        if kind in (_SIZED, _COUNTED):
            n = int.from_bytes(data[pos : pos + a], "big")
            pos += a
            if kind == _SIZED:
                pos += n + b
                continue
            a = n * b
        elif kind == _BAD:
            raise DecodeError(f"malformed msgpack: byte 0x{data[pos - 1]:02x} at offset {pos - 1}")
        if a:
            if a > end - pos:
                raise DecodeError(f"malformed msgpack: {a} items announced in {end - pos} bytes")
            if len(open_items) >= max_depth:
                raise DecodeError(f"payload nests deeper than {max_depth} levels")
            open_items.append(a)


def _unpack_map(data: bytes) -> dict[str, Any]:
    _check_structure(data)
    try:
        body = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as exc:
        raise DecodeError(f"malformed msgpack: {exc}") from exc
    if not isinstance(body, dict):
        raise DecodeError(f"expected a msgpack map, got {type(body).__name__}")
    return body


@functools.cache
def _schema(cls: type) -> tuple[dict[str, Any], dict[str, dataclasses.Field]]:
    """Type hints and fields of a message class, once: get_type_hints re-evaluates every
    annotation string, which was most of decode's time (profiled under a 5000 msg/s flood)."""
    return typing.get_type_hints(cls), {f.name: f for f in dataclasses.fields(cls)}


def check_size(size: int, cls: type, dims: dict[str, int] | None = None) -> None:
    """Refuse a payload of `size` bytes over the cap of message `cls` (see `max_bytes`)."""
    cap = max_bytes(cls, dims)
    if size > cap:
        raise DecodeError(
            f"{cls.SCHEMA_NAME} payload of {size} bytes is over its cap of {cap} bytes"  # type: ignore[attr-defined]
        )


def decode(data: bytes, cls: type[T], dims: dict[str, int] | None = None) -> T:
    """Parse and validate bytes as message `cls`. Raises DecodeError on anything wrong,
    first of all a payload over the type's cap, before any of it is unpacked."""
    check_size(len(data), cls, dims)
    body = _unpack_map(bytes(data))
    name, version = body.pop("type", None), body.pop("v", None)
    want_name, want_version = cls.SCHEMA_NAME, cls.SCHEMA_VERSION  # type: ignore[attr-defined]
    if name != want_name:
        raise DecodeError(f"expected a {want_name} message, got {name!r}")
    # type(...) is int: 1.0 and True compare equal to 1 but are not a schema version
    if type(version) is not int or version != want_version:
        raise DecodeError(
            f"{name} schema version {version!r} unsupported (this build speaks v{want_version})"
        )
    hints, fields = _schema(cls)
    bound = dict(dims or {})
    kwargs: dict[str, Any] = {}
    unknown = set(body) - set(fields)
    if unknown:
        shown = sorted(map(str, unknown))
        more = f" and {len(shown) - 5} more" if len(shown) > 5 else ""
        raise DecodeError(f"{name}: unknown fields {shown[:5]}{more}")
    for fname, f in fields.items():
        if fname not in body:
            if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING:
                continue
            raise DecodeError(f"{name}: missing field {fname!r}")
        value = body[fname]
        spec = f.metadata.get("array")
        if spec is not None:
            if value is None and f.metadata.get("optional"):
                kwargs[fname] = None
            else:
                kwargs[fname] = _unpack_array(fname, value, spec, bound)
        else:
            kwargs[fname] = _check_scalar(fname, value, hints[fname])
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise DecodeError(f"{name}: {exc}") from exc
