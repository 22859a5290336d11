"""Typed messages and their wire format.

Every message is a dataclass registered under a schema name and a version. On the wire it is one msgpack
map: {"schema": name, "version": v, "header": [source, seq, stamp_ns], "body": {field: value}}. Numpy arrays
travel as {"__nd__": dtype, "shape": [...], "data": bytes} and decode as read-only views over the received
bytes (numpy.frombuffer, no per-array copy).

Anything wrong with a payload (bad msgpack, unknown schema or version, a field of the wrong type, an array
whose declared shape does not match its bytes) raises MessageError, and only MessageError.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import types
import typing
from dataclasses import dataclass, field
from typing import Any, ClassVar

import msgpack
import numpy as np


class MessageError(ValueError):
    """A payload that cannot be decoded into the message it claims to be."""


# Dtypes that may cross the wire: plain numbers only, never objects or pointers.
ALLOWED_DTYPES = frozenset(
    ["bool", "uint8", "int8", "uint16", "int16", "uint32", "int32", "uint64", "int64",
     "float16", "float32", "float64"])
MAX_ARRAY_BYTES = 512 * 1024 * 1024  # refuse declared sizes beyond this before touching memory
MAX_NDIM = 8


@dataclass(frozen=True)
class Header:
    """Transport metadata: who published, its per-publisher sequence number, and when (ns since epoch)."""
    source: str = ""
    seq: int = 0
    stamp_ns: int = 0


def array_field(dtype: str | None = None, shape: tuple | None = None, **kw) -> Any:
    """A dataclass field holding a numpy array, with an optional dtype and shape (None = any size) check."""
    return field(metadata={"dtype": dtype, "shape": shape}, **kw)


_REGISTRY: dict[tuple[str, int], type] = {}


def message(schema: str, version: int = 1):
    """Class decorator: make a dataclass a wire message with a schema name and version."""
    def wrap(cls):
        cls = dataclass(cls)
        key = (schema, version)
        if key in _REGISTRY and _REGISTRY[key] is not cls:
            raise TypeError(f"message schema {schema} v{version} registered twice")
        cls.SCHEMA, cls.VERSION = schema, version
        _REGISTRY[key] = cls
        return cls
    return wrap


def registered_types() -> list[type]:
    return list(_REGISTRY.values())


def lookup(schema: str, version: int) -> type:
    try:
        return _REGISTRY[(schema, version)]
    except KeyError:
        known = sorted(v for (s, v) in _REGISTRY if s == schema)
        if known:
            raise MessageError(f"unknown version {version} of schema {schema!r} (known: {known})") from None
        raise MessageError(f"unknown schema {schema!r}") from None


@dataclass
class Message:
    """Base of all messages: the fields of the dataclass plus a keyword-only header the bus fills in."""
    SCHEMA: ClassVar[str]
    VERSION: ClassVar[int]
    header: Header = field(default_factory=Header, kw_only=True)

    def with_header(self, header: Header):
        return dataclasses.replace(self, header=header)


# ---------------------------------------------------------------------------------------------- encode

def _pack_value(value):
    if isinstance(value, np.ndarray):
        if value.dtype.name not in ALLOWED_DTYPES:
            raise MessageError(f"array dtype {value.dtype} cannot be sent")
        return {"__nd__": value.dtype.name, "shape": list(value.shape),
                # A byte view, not a copy: msgpack copies it once into the packed buffer. (A view of an
                # empty array cannot be cast.)
                "data": memoryview(np.ascontiguousarray(value)).cast("B") if value.size else b""}
    if isinstance(value, np.generic):
        return value.item()
    if dataclasses.is_dataclass(value):
        return {f.name: _pack_value(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (list, tuple)):
        return [_pack_value(v) for v in value]
    if isinstance(value, dict):
        return {k: _pack_value(v) for k, v in value.items()}
    return value


def body_of(msg) -> dict:
    return {f.name: _pack_value(getattr(msg, f.name)) for f in dataclasses.fields(msg) if f.name != "header"}


def encode(msg) -> bytes:
    """Message -> msgpack bytes."""
    if not hasattr(type(msg), "SCHEMA"):
        raise MessageError(f"{type(msg).__name__} is not a registered message")
    h = msg.header
    return msgpack.packb({"schema": msg.SCHEMA, "version": msg.VERSION,
                          "header": [h.source, h.seq, h.stamp_ns], "body": body_of(msg)},
                         use_bin_type=True)


def encode_body(msg) -> bytes:
    """The body alone: what `replay --check` compares byte for byte (the header is transport metadata)."""
    return msgpack.packb(body_of(msg), use_bin_type=True)


# ---------------------------------------------------------------------------------------------- decode

def _unpack_array(obj: dict) -> np.ndarray:
    dtype, shape, data = obj.get("__nd__"), obj.get("shape"), obj.get("data")
    if dtype not in ALLOWED_DTYPES:
        raise MessageError(f"array dtype {dtype!r} is not allowed")
    if (not isinstance(shape, list) or len(shape) > MAX_NDIM
            or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape)):
        raise MessageError(f"array shape {shape!r} is not a list of non-negative ints")
    if not isinstance(data, bytes):
        raise MessageError("array data is not bytes")
    itemsize = np.dtype(dtype).itemsize
    expected = math.prod(shape) * itemsize
    if expected > MAX_ARRAY_BYTES:
        raise MessageError(f"array declares {expected} bytes, more than the {MAX_ARRAY_BYTES} limit")
    if expected != len(data):
        raise MessageError(f"array declares shape {shape} {dtype} ({expected} bytes) but holds {len(data)} bytes")
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def _object_hook(obj: dict):
    if "__nd__" in obj:
        return _unpack_array(obj)
    return obj


def _where(cls, name) -> str:
    return f"{getattr(cls, 'SCHEMA', cls.__name__)}.{name}"


def _type_error(cls, name, expected, value) -> MessageError:
    return MessageError(f"{_where(cls, name)}: expected {expected}, got {type(value).__name__}")


def _check(cls, name: str, annotation, value, meta):
    """Check (and lightly coerce) one decoded field against its annotation."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(annotation)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _check(cls, name, arg, value, meta)
            except MessageError as exc:
                errors.append(str(exc))
        raise MessageError(errors[0] if errors else f"{_where(cls, name)}: bad value")
    if annotation is np.ndarray:
        if not isinstance(value, np.ndarray):
            raise _type_error(cls, name, "array", value)
        want_dtype, want_shape = meta.get("dtype"), meta.get("shape")
        if want_dtype and value.dtype.name != want_dtype:
            raise MessageError(f"{_where(cls, name)}: expected dtype {want_dtype}, got {value.dtype}")
        if want_shape is not None:
            if len(want_shape) != value.ndim or any(w is not None and w != n for w, n in zip(want_shape, value.shape)):
                raise MessageError(f"{_where(cls, name)}: expected shape {want_shape}, got {value.shape}")
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise _type_error(cls, name, "float", value)
        return float(value)
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise _type_error(cls, name, "int", value)
        return value
    if annotation in (str, bool, bytes):
        if type(value) is not annotation:
            raise _type_error(cls, name, annotation.__name__, value)
        return value
    if origin in (list, tuple):
        if not isinstance(value, list):
            raise _type_error(cls, name, "list", value)
        args = typing.get_args(annotation)
        if args and args[-1] is not Ellipsis and origin is list:
            value = [_check(cls, name, args[0], v, {}) for v in value]
        elif args and origin is tuple and Ellipsis not in args:
            if len(args) != len(value):
                raise MessageError(f"{_where(cls, name)}: expected {len(args)} items, got {len(value)}")
            value = [_check(cls, name, a, v, {}) for a, v in zip(args, value)]
        return tuple(value) if origin is tuple else value
    if origin is dict or annotation is dict:
        if not isinstance(value, dict):
            raise _type_error(cls, name, "map", value)
        return value
    if dataclasses.is_dataclass(annotation):
        if not isinstance(value, dict):
            raise _type_error(cls, name, annotation.__name__, value)
        return _build(annotation, value)
    if annotation is Any:
        return value
    raise MessageError(f"{_where(cls, name)}: unsupported field type {annotation!r}")


@functools.cache
def _plan(cls) -> tuple[tuple, frozenset]:
    """Per class, once: (name, annotation, metadata, required) for each body field, and all field names.
    Resolving type hints costs more than decoding a small message, so it is not done per message."""
    hints = typing.get_type_hints(cls)
    fields = tuple((f.name, hints[f.name], f.metadata,
                    f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING)
                   for f in dataclasses.fields(cls) if f.name != "header")
    return fields, frozenset(f.name for f in dataclasses.fields(cls))


def _build(cls, body: dict, header: Header | None = None):
    fields, names = _plan(cls)
    kwargs = {}
    for name, annotation, meta, required in fields:
        if name not in body:
            if required:
                raise MessageError(f"{getattr(cls, 'SCHEMA', cls.__name__)}: missing field {name!r}")
            continue
        kwargs[name] = _check(cls, name, annotation, body[name], meta)
    unknown = body.keys() - names
    if unknown:
        raise MessageError(f"{getattr(cls, 'SCHEMA', cls.__name__)}: unknown fields {sorted(unknown)}")
    if header is not None:
        kwargs["header"] = header
    return cls(**kwargs)


def _unpack(data) -> Any:
    try:
        return msgpack.unpackb(data, raw=False, object_hook=_object_hook, strict_map_key=True)
    except MessageError:
        raise
    except Exception as exc:  # msgpack raises several types for malformed input
        raise MessageError(f"malformed msgpack payload ({type(exc).__name__}: {exc})") from None


def decode(data: bytes | bytearray | memoryview, expect: type | None = None):
    """msgpack bytes -> message. With `expect`, anything else is a MessageError."""
    top = _unpack(data)
    if not isinstance(top, dict) or not {"schema", "version", "header", "body"} <= set(top):
        raise MessageError("payload is not a SculptBot message (needs schema, version, header, body)")
    schema, version, hdr, body = top["schema"], top["version"], top["header"], top["body"]
    if not isinstance(schema, str) or not isinstance(version, int) or not isinstance(body, dict):
        raise MessageError("message schema, version or body has the wrong type")
    if (not isinstance(hdr, list) or len(hdr) != 3 or not isinstance(hdr[0], str)
            or not all(isinstance(x, int) and not isinstance(x, bool) for x in hdr[1:])):
        raise MessageError(f"bad message header {hdr!r}")
    cls = lookup(schema, version)
    if expect is not None and cls is not expect:
        raise MessageError(f"expected {expect.SCHEMA} v{expect.VERSION}, got {schema} v{version}")
    return _build(cls, body, Header(*hdr))


def peek_schema(data: bytes) -> tuple[str, int, Header]:
    """Schema, version and header of a payload, without unpacking the body (no array is copied)."""
    try:
        unpacker = msgpack.Unpacker(raw=False, strict_map_key=True)
        unpacker.feed(data)
        found = {}
        for _ in range(unpacker.read_map_header()):
            key = unpacker.unpack()
            if key in ("schema", "version", "header"):
                found[key] = unpacker.unpack()
            else:
                unpacker.skip()
        return found["schema"], found["version"], Header(*found["header"])
    except Exception:
        raise MessageError("payload is not a SculptBot message") from None


# ---------------------------------------------------------------------------------------------- JSON schema

def _json_type(annotation, meta) -> dict:
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        return {"anyOf": [_json_type(a, {}) for a in typing.get_args(annotation)]}
    if annotation is type(None):
        return {"type": "null"}
    if annotation is np.ndarray:
        return {"type": "object", "description": "numpy array",
                "properties": {"__nd__": {"type": "string", "const": meta.get("dtype")} if meta.get("dtype")
                               else {"type": "string"},
                               "shape": {"type": "array", "items": {"type": "integer"}},
                               "data": {"type": "string", "contentEncoding": "binary"}}}
    simple = {float: "number", int: "integer", str: "string", bool: "boolean", bytes: "string"}
    if annotation in simple:
        return {"type": simple[annotation]}
    if origin in (list, tuple):
        args = [a for a in typing.get_args(annotation) if a is not Ellipsis]
        return {"type": "array", "items": _json_type(args[0], {}) if args else {}}
    if origin is dict or annotation is dict or annotation is Any:
        return {"type": "object"}
    if dataclasses.is_dataclass(annotation):
        return _object_schema(annotation)
    return {}


def _object_schema(cls) -> dict:
    hints = typing.get_type_hints(cls)
    return {"type": "object",
            "properties": {f.name: _json_type(hints[f.name], f.metadata)
                           for f in dataclasses.fields(cls) if f.name != "header"}}


def json_schema(cls) -> dict:
    """JSON schema of a message as it is framed on the wire (used for MCAP channel schemas)."""
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": f"{cls.SCHEMA} v{cls.VERSION}",
            "type": "object",
            "properties": {"schema": {"const": cls.SCHEMA}, "version": {"const": cls.VERSION},
                           "header": {"type": "array", "description": "[source, seq, stamp_ns]"},
                           "body": _object_schema(cls)}}
