"""Codec: every message round-trips; every kind of bad input raises DecodeError."""

from __future__ import annotations

import dataclasses

import msgpack
import numpy as np
import pytest

from shared import messages as m
from shared.codec import _REGISTRY, DecodeError, decode, encode, peek_type


def _sample(cls: type) -> object:
    """A valid instance of any registered message, filled field by field."""
    kwargs = {}
    for f in dataclasses.fields(cls):
        spec = f.metadata.get("array")
        if spec is not None:
            sizes = {"J": 7, "N": 5, "T": 4, "K": 3}
            shape = tuple(sizes.get(s, s) if isinstance(s, str) else s for s in spec.shape)
            kwargs[f.name] = np.arange(np.prod(shape), dtype=spec.dtype).reshape(shape)
        elif f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING:
            continue
        elif f.name in ("seq", "tick", "index", "iteration", "max_iterations"):
            kwargs[f.name] = 3
        elif f.name == "stamp":
            kwargs[f.name] = 1.5
        elif f.name == "joint_names":
            kwargs[f.name] = [f"j{i}" for i in range(7)]
        elif f.name == "error":
            kwargs[f.name] = 0.25
        else:
            kwargs[f.name] = "x"
    return cls(**kwargs)


@pytest.mark.parametrize("name", sorted(_REGISTRY))
def test_every_message_round_trips(name: str) -> None:
    cls = _REGISTRY[name]
    msg = _sample(cls)
    back = decode(encode(msg), cls)
    for f in dataclasses.fields(cls):
        a, b = getattr(msg, f.name), getattr(back, f.name)
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
        else:
            assert a == b, f.name
    assert peek_type(encode(msg)) == (cls.SCHEMA_NAME, cls.SCHEMA_VERSION)


def _cmd(position: np.ndarray) -> bytes:
    return encode(m.JointCommand(seq=1, stamp=0.0, position=position))


def _tamper(raw: bytes, **changes: object) -> bytes:
    body = msgpack.unpackb(raw)
    body.update(changes)
    return msgpack.packb(body, use_bin_type=True)


@pytest.mark.parametrize(
    ("raw", "match"),
    [
        (b"\xc1\xff garbage", "malformed"),
        (msgpack.packb([1, 2, 3]), "map"),
        (_cmd(np.zeros(6)), "J=6 but expected J=7"),
        (_cmd(np.zeros((7, 1))), "1-d array"),
        (_cmd(np.array([0, 0, 0, np.nan, 0, 0, 0.0])), "NaN or inf"),
        (_cmd(np.array([0, 0, 0, np.inf, 0, 0, 0.0])), "NaN or inf"),
        (_cmd(np.zeros(7, dtype=np.int64)), "dtype kind"),
        (_tamper(_cmd(np.zeros(7)), v=99), "version 99"),
        (_tamper(_cmd(np.zeros(7)), v=1.0), "version 1.0"),  # == 1 in Python, not a version
        (_tamper(_cmd(np.zeros(7)), v=True), "version True"),
        (_tamper(_cmd(np.zeros(7)), v="1"), "version '1'"),
        (_tamper(_cmd(np.zeros(7)), type="JointState"), "expected a JointCommand"),
        (_tamper(_cmd(np.zeros(7)), seq="one"), "seq"),
        (_tamper(_cmd(np.zeros(7)), stamp=float("nan")), "NaN"),
        (_tamper(_cmd(np.zeros(7)), extra=1), "unknown fields"),
        (
            _tamper(_cmd(np.zeros(7)), position={"nd": "<f8", "shape": [7], "data": b"\0" * 8}),
            "length",
        ),
        (
            _tamper(_cmd(np.zeros(7)), position={"nd": "object", "shape": [7], "data": b""}),
            "not allowed",
        ),
        (_tamper(_cmd(np.zeros(7)), position=[0.0] * 7), "expected an array"),
    ],
)
def test_bad_input_raises(raw: bytes, match: str) -> None:
    with pytest.raises(DecodeError, match=match):
        decode(raw, m.JointCommand, dims={"J": 7})


def test_missing_field_raises() -> None:
    body = msgpack.unpackb(_cmd(np.zeros(7)))
    del body["position"]
    with pytest.raises(DecodeError, match="missing field 'position'"):
        decode(msgpack.packb(body, use_bin_type=True), m.JointCommand)


def test_dimensions_must_agree_across_fields() -> None:
    raw = encode(
        m.GradientRequest(seq=1, stamp=0.0, command=np.zeros((5, 7)), error=np.zeros((4, 7)))
    )
    with pytest.raises(DecodeError, match="N=4 but expected N=5"):
        decode(raw, m.GradientRequest)


def test_decoded_arrays_are_writable_copies() -> None:
    back = decode(_cmd(np.ones(7)), m.JointCommand)
    back.position[0] = 5.0  # would raise on a read-only frombuffer view
    assert back.position[0] == 5.0


def test_optional_array_may_be_none() -> None:
    req = m.TrajectoryRequest(seq=1, stamp=0.0, command=np.zeros((3, 7)))
    assert decode(encode(req), m.TrajectoryRequest).start is None


def test_unregistered_type_refused() -> None:
    with pytest.raises(TypeError):
        encode(object())
