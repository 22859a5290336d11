"""Hostile payloads for `sculptbot chaos`: for one message type, malformed ones (not msgpack, not a message,
another schema, a bad header, missing fields) and typed ones that are valid msgpack envelopes of the right
schema with one field made hostile at a time (NaN and infinity, past its limit, the wrong type, the wrong
shape or dtype, an empty array). Built from the type's dataclass fields and limits (sculptbot/runtime/messages.py),
so a new message type is fuzzed without anyone writing cases for it.
"""
from __future__ import annotations

import dataclasses
import typing

import msgpack
import numpy as np

from sculptbot.runtime.messages import INT64


def _nd(a: np.ndarray) -> dict:
    return {"__nd__": a.dtype.name, "shape": list(a.shape), "data": a.tobytes()}


def _plausible(annotation, meta: dict):
    """A value of the field's type that passes its checks, as a body value."""
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    if args and typing.get_origin(annotation) is not dict:
        annotation = args[0]
    if annotation is np.ndarray:
        shape = [d if d is not None else 64 for d in (meta.get("shape") or (64,))]
        return _nd(np.zeros(shape, np.dtype(meta.get("dtype") or "float64")))
    if annotation is int:
        lo, hi = meta.get("range", (0, 1))
        return max(lo, min(hi, 1))
    if annotation is float:
        lo, hi = meta.get("range", (0.0, 1.0))
        return max(lo, min(hi, 0.5))
    if annotation is str:
        return "cam0"
    if annotation is bool:
        return True
    if annotation is bytes:
        return b"\x00"
    if dataclasses.is_dataclass(annotation):
        return plausible_body(annotation)
    if typing.get_origin(annotation) in (list, tuple):
        return []
    return {}


def plausible_body(cls) -> dict:
    hints = typing.get_type_hints(cls)
    return {f.name: _plausible(hints[f.name], f.metadata) for f in dataclasses.fields(cls) if f.name != "header"}


def _hostile_values(annotation, meta: dict) -> list[tuple[str, object]]:
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    if args and typing.get_origin(annotation) is not dict:
        annotation = args[0]
    if annotation is np.ndarray:
        dtype = np.dtype(meta.get("dtype") or "float64")
        shape = [d if d is not None else 64 for d in (meta.get("shape") or (64,))]
        out = [("empty array", _nd(np.zeros([0] + shape[1:], dtype))),
               ("wrong dtype", _nd(np.zeros(shape, np.int8 if dtype != np.int8 else np.float32))),
               ("wrong rank", _nd(np.zeros(shape + [2], dtype))),
               ("bytes that do not fit the shape", {"__nd__": dtype.name, "shape": shape, "data": b"\x00" * 3})]
        if dtype.kind == "f":
            out.append(("NaN and infinity", _nd(np.full(shape, np.nan, dtype) * np.array(np.inf, dtype))))
        limit = meta.get("max_shape")
        if limit and limit[0] is not None and limit[0] * int(np.prod(shape[1:])) * dtype.itemsize < 16e6:
            out.append(("one row past the limit", _nd(np.zeros([limit[0] + 1] + shape[1:], dtype))))
        return out
    if annotation in (int, float):
        lo, hi = meta.get("range", INT64 if annotation is int else (-1e308, 1e308))
        out = [("a string", "1")]
        if annotation is float:
            out += [("past the upper limit", hi * 10 + 1), ("below the lower limit", lo * 10 - 1),
                    ("NaN", float("nan")), ("infinity", float("inf"))]
        else:  # msgpack carries integers from -2**63 to 2**64 - 1
            out += [(why, v) for why, v in (("past the upper limit", hi + 1), ("below the lower limit", lo - 1))
                    if -(2**63) <= v <= 2**64 - 1]
            out += [("2**64 - 1", 2**64 - 1), ("a bool", True)]
        return out
    if annotation is str:
        return [("100000 characters", "x" * 100_000), ("an int", 7), ("bytes", b"\xff\xfe")]
    if dataclasses.is_dataclass(annotation):
        return [("not a map", [1, 2, 3])] + [
            (f"{name}: {why}", {**plausible_body(annotation), name: value})
            for name, value_list in _nested(annotation) for why, value in value_list]
    if typing.get_origin(annotation) is dict or annotation is dict:
        deep: dict = {}
        node = deep
        for _ in range(100):
            node["k"] = {}
            node = node["k"]
        return [("100 levels deep", deep), ("a 10 MB string inside", {"k": "x" * 10_000_000}), ("a list", [1])]
    return [("null", None)]


def _nested(cls):
    hints = typing.get_type_hints(cls)
    return [(f.name, _hostile_values(hints[f.name], f.metadata)) for f in dataclasses.fields(cls)]


def payloads(cls) -> list[tuple[str, bytes]]:
    """(description, payload) pairs, malformed first, then one hostile field at a time."""
    def envelope(body, schema=cls.SCHEMA, version=cls.VERSION, header=("fuzz", 1, 1)):
        return msgpack.packb({"schema": schema, "version": version, "header": list(header), "body": body},
                             use_bin_type=True)
    body = plausible_body(cls)
    out = [("empty payload", b""), ("random bytes", np.random.default_rng(0).bytes(256)),
           ("msgpack, not a message", msgpack.packb([1, 2, 3])),
           ("an unknown schema", envelope(body, schema="fuzz.Nothing")),
           ("an unknown version", envelope(body, version=999)),
           ("a bad header", envelope(body, header=("fuzz", "one", None))),
           ("a forged cause", envelope(body, header=("fuzz", 1, 1, [0, "x"]))),
           ]
    if any(f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
           for f in dataclasses.fields(cls) if f.name != "header"):
        out.append(("no body fields", envelope({})))  # (with every field defaulted it is a valid message)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name == "header":
            continue
        for why, value in _hostile_values(hints[f.name], f.metadata):
            out.append((f"{f.name}: {why}", envelope({**body, f.name: value})))
    return out
