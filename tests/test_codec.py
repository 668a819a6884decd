"""Codec: every message round-trips; every kind of bad input raises DecodeError."""

from __future__ import annotations

import dataclasses

import msgpack
import numpy as np
import pytest

from shared import codec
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


# --- caps before decoding (issue 25): a hostile payload is refused before it is unpacked ----


def _refusal(raw: bytes, cls: type, dims: dict | None = None) -> tuple[str, float, float]:
    """The DecodeError's text, its seconds and the MB allocated while refusing `raw`."""
    import time
    import tracemalloc

    tracemalloc.start()
    t0 = time.perf_counter()
    try:
        with pytest.raises(DecodeError) as err:
            decode(raw, cls, dims)
        seconds = time.perf_counter() - t0
        peak = tracemalloc.get_traced_memory()[1] / 1e6
    finally:
        tracemalloc.stop()
    return str(err.value), seconds, peak


def test_a_25_mb_map_is_refused_by_its_size_before_decoding() -> None:
    raw = msgpack.packb({str(i): i for i in range(2_000_000)})
    assert len(raw) > 20e6
    for cls in (m.JointCommand, m.IlcRequest, m.InfoRequest):
        text, seconds, peak = _refusal(raw, cls, {"J": 7})
        assert "over its cap" in text and cls.SCHEMA_NAME in text
        assert seconds < 0.01 and peak < 1.0  # microseconds, and nothing copied


def test_a_100_mb_payload_is_refused_without_a_copy() -> None:
    raw = b"\xc6" + (100_000_000).to_bytes(4, "big") + bytes(100_000_000)  # one bin of 100 MB
    text, seconds, peak = _refusal(raw, m.FilterRequest, {"J": 7})
    assert "over its cap" in text and seconds < 0.01 and peak < 1.0


def test_many_small_objects_under_the_cap_are_refused_by_count() -> None:
    raw = msgpack.packb({"type": "IlcRequest", "v": 1, "x": [[0] * 10] * 100_000})
    assert len(raw) < codec.max_bytes(m.IlcRequest, {"J": 7})
    text, seconds, peak = _refusal(raw, m.IlcRequest, {"J": 7})
    assert f"more than {codec.MAX_OBJECTS} msgpack objects" in text
    assert seconds < 0.25 and peak < 1.0  # ~2 ms quiet; the 2-core host is often loaded


@pytest.mark.parametrize("depth", [codec.MAX_DEPTH + 1, 900, 100_000])
def test_deep_nesting_is_refused_by_depth(depth: int) -> None:
    head = msgpack.packb({"type": "IlcRequest", "v": 1, "x": None})[:-1]  # "x": to be filled
    text, seconds, peak = _refusal(head + b"\x91" * depth + b"\xc0", m.IlcRequest, {"J": 7})
    assert f"nests deeper than {codec.MAX_DEPTH} levels" in text
    assert seconds < 0.01 and peak < 1.0


def test_a_container_announcing_more_items_than_bytes_is_refused() -> None:
    raw = b"\xdf\xff\xff\xff\xff" + b"\x00" * 10  # map32 of 4 billion entries
    assert "items announced" in _refusal(raw, m.JointState)[0]


def test_legal_messages_stay_well_under_their_cap() -> None:
    for name, cls in _REGISTRY.items():
        raw = encode(_sample(cls))
        assert len(raw) < codec.max_bytes(cls, {"J": 7}) / 2, name
        codec._check_structure(raw)
    at_cap = m.IlcRequest(
        seq=1, stamp=0.0, desired=np.zeros((20_000, 7)), initial=np.zeros((20_000, 7))
    )
    assert decode(encode(at_cap), m.IlcRequest, {"J": 7}).desired.shape == (20_000, 7)


def test_encode_refuses_a_message_no_receiver_would_take() -> None:
    with pytest.raises(ValueError, match="over its cap"):
        encode(m.JointState(seq=1, stamp=0.0, tick=0, position=np.zeros(7), velocity=np.zeros(7),
                            applied=np.zeros(7), commander="x" * 100_000))  # fmt: skip


def test_a_refusal_names_a_few_unknown_fields_and_counts_the_rest() -> None:
    raw = _tamper(_cmd(np.zeros(7)), **{f"k{i:04d}": 0 for i in range(2000)})
    with pytest.raises(DecodeError) as err:
        decode(raw, m.JointCommand, dims={"J": 7})
    text = str(err.value)
    assert "'k0000'" in text and "and 1995 more" in text and len(text) < 200
