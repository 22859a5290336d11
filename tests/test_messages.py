"""Codec: round trips for every registered message type, and hostile inputs."""
from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from sculptbot import messages
from sculptbot.messages import Header, MessageError, decode, encode, json_schema
from sculptbot.schemas import CameraFrame, CameraIntrinsics, Numbers, PointCloud, Tick
from tests.examples import EXAMPLES


def _equal(a, b) -> bool:
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
    if hasattr(a, "__dataclass_fields__"):
        return type(a) is type(b) and all(_equal(getattr(a, f), getattr(b, f)) for f in a.__dataclass_fields__)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    return a == b


def test_every_registered_type_has_an_example():
    missing = {t.SCHEMA for t in messages.registered_types()} - {type(m).SCHEMA for m in EXAMPLES}
    assert not missing, f"add examples to tests/examples.py for {sorted(missing)}"


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda m: type(m).SCHEMA)
def test_round_trip(msg):
    msg = msg.with_header(Header("pub1", 7, 123456789))
    back = decode(encode(msg), expect=type(msg))
    assert back.header == Header("pub1", 7, 123456789)
    assert _equal(msg, back)
    json_schema(type(msg))  # every type has a channel schema


def test_arrays_decode_as_read_only_views():
    depth = np.arange(480 * 640, dtype=np.uint16).reshape(480, 640)
    frame = CameraFrame(camera="c", frame=1, capture_ns=1, intrinsics=CameraIntrinsics(640, 480, 1., 1., 1., 1.),
                        color=np.zeros((480, 640, 3), np.uint8), depth_mm=depth)
    back = decode(encode(frame))
    assert not back.depth_mm.flags.writeable and not back.depth_mm.flags.owndata
    np.testing.assert_array_equal(back.depth_mm, depth)


def _raw(schema="sculptbot.Numbers", version=1, header=("a", 1, 2), body=None):
    body = {"values": {"__nd__": "float64", "shape": [2], "data": np.zeros(2).tobytes()}} if body is None else body
    return msgpack.packb({"schema": schema, "version": version, "header": list(header), "body": body})


HOSTILE = {
    "empty": b"",
    "not msgpack": b"\xc1\xc1\xc1",
    "truncated": encode(Numbers(values=np.arange(100.0)))[:-7],
    "not a map": msgpack.packb([1, 2, 3]),
    "unknown schema": _raw(schema="nope.Nothing"),
    "unknown version": _raw(version=99),
    "bad header": _raw(header=("a", "one", 2)),
    "missing field": _raw(body={}),
    "unknown field": _raw(body={"values": {"__nd__": "float64", "shape": [0], "data": b""}, "extra": 1}),
    "wrong dtype": _raw(body={"values": {"__nd__": "float32", "shape": [2], "data": b"\0" * 8}}),
    "object dtype": _raw(body={"values": {"__nd__": "object", "shape": [1], "data": b"\0" * 8}}),
    "shape does not match bytes": _raw(body={"values": {"__nd__": "float64", "shape": [3], "data": b"\0" * 16}}),
    "huge declared size": _raw(body={"values": {"__nd__": "float64", "shape": [2**40], "data": b"\0" * 8}}),
    "negative shape": _raw(body={"values": {"__nd__": "float64", "shape": [-1], "data": b""}}),
    "wrong ndim": _raw(body={"values": {"__nd__": "float64", "shape": [1, 1], "data": b"\0" * 8}}),
    "string for array": _raw(body={"values": "hello"}),
}


@pytest.mark.parametrize("payload", HOSTILE.values(), ids=HOSTILE.keys())
def test_hostile_input_raises_message_error(payload):
    with pytest.raises(MessageError):
        decode(payload)


def test_wrong_type_expected():
    with pytest.raises(MessageError, match="expected sculptbot.Tick"):
        decode(encode(Numbers(values=np.zeros(1))), expect=Tick)


def test_field_type_checked():
    with pytest.raises(MessageError, match="expected int"):
        decode(_raw(schema="sculptbot.Tick", body={"count": "3", "value": 1.0}))


def test_unsendable_dtype_refused_at_encode():
    with pytest.raises(MessageError):
        encode(PointCloud(points=np.array([[object(), 1, 2]], dtype=object)))


def test_empty_arrays_round_trip():
    cloud = decode(encode(PointCloud(points=np.zeros((0, 3), np.float32), status="error: nothing")))
    assert cloud.points.shape == (0, 3) and cloud.status == "error: nothing"
