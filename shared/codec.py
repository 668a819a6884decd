"""msgpack codec for flextrack messages, with validation on the way in.

A message is a dataclass decorated with `@message("Name", version)`. On the wire it is a
msgpack map `{"type": name, "v": version, <fields>}`; numpy arrays travel as
`{"nd": dtype, "shape": [...], "data": raw bytes}` (little-endian, C order).

Array fields declare their shape with symbols, e.g. `array_field(("N", "J"))`: when a
message is decoded every symbol must bind to one size across all its fields, and callers
can pin symbols (`decode(data, JointCommand, dims={"J": 7})`). Decoding also checks dtype,
finiteness and schema version, and raises `DecodeError` saying what was expected.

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

T = TypeVar("T")

_REGISTRY: dict[str, type] = {}
_ALLOWED_DTYPES = {
    "<f8": np.float64,
    "<f4": np.float32,
    "<i8": np.int64,
    "<i4": np.int32,
    "|u1": np.uint8,
}


class DecodeError(ValueError):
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
    """Serialize a registered message dataclass to msgpack bytes."""
    cls = type(msg)
    if getattr(cls, "SCHEMA_NAME", None) not in _REGISTRY:
        raise TypeError(f"{cls.__name__} is not a registered flextrack message")
    body: dict[str, Any] = {"type": cls.SCHEMA_NAME, "v": cls.SCHEMA_VERSION}
    for f in dataclasses.fields(msg):
        body[f.name] = _pack_value(getattr(msg, f.name))
    return msgpack.packb(body, use_bin_type=True)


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


def _unpack_map(data: bytes) -> dict[str, Any]:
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


def decode(data: bytes, cls: type[T], dims: dict[str, int] | None = None) -> T:
    """Parse and validate bytes as message `cls`. Raises DecodeError on anything wrong."""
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
        raise DecodeError(f"{name}: unknown fields {sorted(unknown)}")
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
