"""Codec: round trips for every registered message type, and hostile inputs."""
from __future__ import annotations

import dataclasses
import math

import msgpack
import numpy as np
import pytest

from sculptbot.runtime import messages, msgpack_views
from sculptbot.runtime.message_descriptions import json_schema
from sculptbot.runtime.messages import Header, MessageError, decode, encode
from sculptbot.interfaces import CameraFrame, CameraIntrinsics, Numbers, PointCloud, Tick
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
    # str and bytes keys do not sort together: wording the error must not raise TypeError instead
    "unknown str and bytes fields": msgpack.packb({"schema": "sculptbot.Numbers", "version": 1, "header": ["", 0, 0],
                                                   "body": {"values": {"__nd__": "float64", "shape": [0], "data": b""},
                                                            "zz": 1, b"yy": 2}}, use_bin_type=True),
}


def test_random_damage_to_any_message_raises_message_error_or_decodes():
    """Bytes flipped, cut or inserted anywhere in an example of every type: decode gives a message or a
    MessageError, never another exception (a service catches MessageError; anything else ended it)."""
    rng = np.random.default_rng(0)
    for msg in EXAMPLES:
        good = encode(msg)
        for _ in range(40):
            data = bytearray(good)
            for _ in range(int(rng.integers(1, 4))):
                i = int(rng.integers(0, len(data)))
                what = rng.integers(0, 3)
                if what == 0:
                    data[i] = int(rng.integers(0, 256))
                elif what == 1:
                    del data[i:i + int(rng.integers(1, 9))]
                else:
                    data[i:i] = bytes(rng.integers(0, 256, int(rng.integers(1, 9)), dtype=np.uint8))
            try:
                decode(bytes(data))
            except MessageError:
                pass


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


# --------------------------------------------------------------------------------- fast paths (large payloads)

def _frame(seed=0, h=480, w=640):
    rng = np.random.default_rng(seed)
    return CameraFrame(camera="cam0", frame=seed, capture_ns=1, intrinsics=CameraIntrinsics(w, h, 600., 600., 320., 240.),
                       color=rng.integers(0, 255, (h, w, 3), dtype=np.uint8),
                       depth_mm=rng.integers(0, 2000, (h, w), dtype=np.uint16)).with_header(Header("p", 3, 4))


def _reference(msg) -> bytes:
    """The wire format spelled out with msgpack.packb and copied array bytes: what the codec must produce."""
    def value(v):
        if isinstance(v, np.ndarray):
            return {"__nd__": v.dtype.name, "shape": list(v.shape), "data": np.ascontiguousarray(v).tobytes()}
        if dataclasses.is_dataclass(v):
            return {f.name: value(getattr(v, f.name)) for f in dataclasses.fields(v)}
        return v
    body = {f.name: value(getattr(msg, f.name)) for f in dataclasses.fields(msg) if f.name != "header"}
    h = msg.header
    return msgpack.packb({"schema": msg.SCHEMA, "version": msg.VERSION, "header": [h.source, h.seq, h.stamp_ns],
                          "body": body}, use_bin_type=True)


LARGE = {
    "camera frame": _frame(),
    "fortran-order colour": dataclasses.replace(_frame(), color=np.asfortranarray(_frame().color)),
    "strided depth": dataclasses.replace(_frame(), depth_mm=_frame().depth_mm[:, ::2]),
    "big cloud with colours": PointCloud(points=np.random.default_rng(1).random((30000, 3), dtype=np.float32),
                                         colors=np.zeros((30000, 3), np.uint8), source_frames={"cam0": 1},
                                         flags=["x"]).with_header(Header("q", 1, 2)),
}


@pytest.mark.parametrize("msg", LARGE.values(), ids=LARGE.keys())
def test_large_payloads_are_byte_identical_to_plain_msgpack(msg):
    wire = encode(msg)
    assert len(wire) >= messages.FAST_DECODE_BYTES
    assert wire == _reference(msg)
    assert bytes(messages.encode_into(msg)) == wire
    back = decode(wire, expect=type(msg))
    assert _equal(msg, back) and back.header == msg.header


def test_encode_into_reuses_a_buffer_of_the_right_size():
    a, b = _frame(1), _frame(2)
    buf = messages.encode_into(a)
    assert isinstance(buf, bytearray) and bytes(buf) == encode(a)
    again = messages.encode_into(b, buf)
    assert again is buf and bytes(buf) == encode(b)
    smaller = messages.encode_into(_frame(3, h=240, w=320), buf)
    assert smaller is not buf and bytes(smaller) == encode(_frame(3, h=240, w=320))
    small = messages.encode_into(Tick(count=1, value=2.0), buf)
    assert type(small) is bytes and small == encode(Tick(count=1, value=2.0))


def test_large_payload_arrays_are_read_only_views_over_the_payload():
    wire = encode(_frame())
    back = decode(wire)
    for arr in (back.color, back.depth_mm):
        assert not arr.flags.writeable and not arr.flags.owndata
        assert np.shares_memory(arr, np.frombuffer(wire, np.uint8))  # no copy of the bytes
    # A mutable buffer is not aliased: its arrays are copies, still read-only.
    mutable = bytearray(wire)
    back = decode(mutable)
    assert not back.depth_mm.flags.writeable and not np.shares_memory(back.depth_mm, np.frombuffer(mutable, np.uint8))
    np.testing.assert_array_equal(back.depth_mm, _frame().depth_mm)


def _large_raw(values_field):
    """A large Numbers payload whose array map is values_field (plus 300 KB of padding in a str elsewhere)."""
    return msgpack.packb({"schema": "sculptbot.CameraFrame", "version": 1, "header": ["a", 1, 2],
                          "body": {"camera": "x" * 300_000, "frame": 1, "capture_ns": 1,
                                   "intrinsics": {"width": 1, "height": 1, "fx": 1.0, "fy": 1.0, "cx": 0.0, "cy": 0.0},
                                   "color": {"__nd__": "uint8", "shape": [1, 1, 3], "data": b"abc"},
                                   "depth_mm": values_field}}, use_bin_type=True)


LARGE_HOSTILE = {
    "truncated by one byte": encode(_frame())[:-1],
    "truncated in the first array": encode(_frame())[:400_000],
    "truncated in the header": encode(_frame())[:40] + b"\0" * 300_000,
    "trailing bytes": encode(_frame()) + b"\0",
    "bin length past the end": encode(_frame())[:-10] + b"\xc6\xff\xff\xff\xff" + b"\0" * 5,
    "shape does not match bytes": _large_raw({"__nd__": "uint16", "shape": [3, 3], "data": b"\0" * 16}),
    "wrong dtype": _large_raw({"__nd__": "float32", "shape": [2, 2], "data": b"\0" * 16}),
    "object dtype": _large_raw({"__nd__": "object", "shape": [2], "data": b"\0" * 16}),
    "huge declared size": _large_raw({"__nd__": "uint16", "shape": [2**20, 2**20], "data": b"\0" * 8}),
    "huge declared map": encode(_frame())[:30] + b"\xdf\xff\xff\xff\xff" + b"\0" * 300_000,
    "bad utf-8": _large_raw({"__nd__": "uint16", "shape": [1, 1], "data": b"\0\0"}).replace(b"xxxx", b"\xff\xfe\xfd\xfc", 1),
    "string for array": _large_raw("nope"),
}


@pytest.mark.parametrize("payload", LARGE_HOSTILE.values(), ids=LARGE_HOSTILE.keys())
def test_hostile_large_input_raises_message_error(payload):
    assert len(payload) >= messages.FAST_DECODE_BYTES
    with pytest.raises(MessageError):
        decode(payload)


def test_large_payload_reader_agrees_with_msgpack():
    """The zero-copy reader against msgpack's unpacker, on every truncation of a message's framing and on
    random byte changes: the same value or an error from both."""
    import random

    def outcome(fn, data):
        try:
            return "ok", fn(data)
        except Exception:
            return "error", None

    def plain(data):
        return msgpack.unpackb(data, raw=False, strict_map_key=True, object_hook=messages._object_hook)

    def reader(data):
        try:
            return msgpack_views.read_msgpack(data, messages._unpack_array)
        except msgpack_views.TooComplex:
            return plain(data)

    rng = random.Random(0)
    payloads = [encode(m.with_header(Header("p", 1, 2))) for m in EXAMPLES]
    cases = [p[:cut] for p in payloads for cut in range(len(p)) if cut < 200 or cut > len(p) - 50]
    for p in payloads:
        for _ in range(100):
            q = bytearray(p)
            q[rng.randrange(len(q))] = rng.randrange(256)
            cases.append(bytes(q))
    cases += [msgpack.packb(x, use_bin_type=True) for x in [
        [1.5, -2, -33, -200, 70000, -70000, 2**40, -2**40, 2**63, True, False, None, "é" * 40, b"\0" * 300],
        {b"k": msgpack.ExtType(3, b"xy"), "t": msgpack.Timestamp(5, 6)}, list(range(5000)), [[[[]]]]]]
    cases += [b"\x91" * 900 + b"\xc0", b"\x81\x01\x02", b"\xc1", b"\xca\x3f\x80\x00\x00"]
    for data in cases:
        (got, a), (want, b) = outcome(reader, data), outcome(plain, data)
        assert got == want, data[:60]
        assert got == "error" or (a == b if data[0] == 0x91 else _equal(a, b))


def test_many_items_fall_back_to_msgpack():
    msg = PointCloud(points=np.zeros((30000, 3), np.float32), flags=[f"f{i}" for i in range(5000)])
    back = decode(encode(msg))
    assert back.flags == msg.flags and back.points.shape == (30000, 3)


def test_with_header_is_a_shallow_copy_like_replace():
    msg = PointCloud(points=np.zeros((2, 3), np.float32), flags=["a"])
    new = msg.with_header(Header("s", 2, 3))
    assert new.header == Header("s", 2, 3) and msg.header == Header()
    assert new.points is msg.points and new.flags is msg.flags
    assert _equal(new, dataclasses.replace(msg, header=Header("s", 2, 3)))


def test_every_option_a_client_sets_has_a_limit_and_the_docs_list_them():
    """What a client can set (a service's input or request type): every field has a documented upper bound."""
    from scripts.limits_doc import CLIENT_SET
    from sculptbot import interfaces as schemas
    from sculptbot.runtime.message_descriptions import limits
    from services.arm.service import ArmService
    from services.planner.service import PlannerService
    from services.world.service import WorldService
    declared = set()
    for svc in (PlannerService(), WorldService(), ArmService()):
        declared |= {i.type.__name__ for i in svc.inputs.values()}
        declared |= {q.request.__name__ for q in svc.queryables.values()}
    assert declared <= set(CLIENT_SET), declared - set(CLIENT_SET)
    for name in CLIENT_SET:
        unbounded = [f for f, limit in limits(getattr(schemas, name)) if not limit]
        assert not unbounded, f"{name}: no limit on {unbounded}"
    from scripts.limits_doc import render
    with open("docs/LIMITS.md") as f:
        assert f.read() == render(), "docs/LIMITS.md is stale: run `python -m scripts.limits_doc`"


@pytest.mark.parametrize("msg, field, why", [
    (lambda: s_.ScoreRequest(state=np.zeros((64, 3), np.float32), target=np.zeros((64, 3), np.float32),
                             actions=np.zeros((10_001, 5))), "ScoreRequest.actions", "above the limit"),
    (lambda: s_.PlanRequest(state=np.zeros((64, 3), np.float32), target=np.zeros((64, 3), np.float32), step=10**6),
     "PlanRequest.step", "outside the limits"),
    (lambda: s_.SnapshotSave(name="x" * 65), "SnapshotSave.name", "above the limit of 64"),
    (lambda: s_.PlannerChoice(planner="random", options={"blob": "x" * 5000}), "PlannerChoice.options",
     "above the limit of 4096"),
    (lambda: s_.RenderRequest(camera="c", intrinsics=CameraIntrinsics(100_000, 10, 1., 1., 1., 1.),
                              pose_world_camera=np.eye(4)), "CameraIntrinsics.width", "outside the limits [1, 4096]"),
    (lambda: s_.Tick(count=1, value=float("nan")), "Tick.value", "outside the limits"),
])
def test_a_message_above_a_limit_is_refused_naming_the_field(msg, field, why):
    with pytest.raises(MessageError) as err:
        decode(encode(msg()))
    assert field in str(err.value) and why in str(err.value), err.value


from sculptbot import interfaces as s_  # noqa: E402


def test_a_header_stamped_before_1970_or_past_2106_is_refused_on_the_wire():
    from sculptbot.runtime.messages import MAX_STAMP_NS
    for stamp in (-1, MAX_STAMP_NS + 1, 2**63 - 1):
        with pytest.raises(MessageError, match=f"stamp_ns {stamp} is not a time between 1970 and 2106"):
            decode(encode(Tick(count=1, value=0.0).with_header(Header("a", 1, stamp))))
    assert decode(encode(Tick(count=1, value=0.0).with_header(Header("a", 1, MAX_STAMP_NS)))).header.stamp_ns == MAX_STAMP_NS
