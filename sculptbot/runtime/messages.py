"""Typed messages and their wire format.

Every message is a dataclass registered under a schema name and a version. On the wire it is one msgpack
map: {"schema": name, "version": v, "header": [source, seq, stamp_ns(, cause)], "body": {field: value}}. Numpy arrays
travel as {"__nd__": dtype, "shape": [...], "data": bytes} and decode as read-only views over the received
bytes (numpy.frombuffer, no per-array copy).

Anything wrong with a payload (bad msgpack, unknown schema or version, a field of the wrong type, an array
whose declared shape does not match its bytes) raises MessageError, and only MessageError.

Speed (the codec is most of what the bus layer adds per message, see BENCHMARKS.md): per class, the field
names and a checker per field are worked out once; msgpack Packers are reused (one per thread); a message
with a large top-level array (>= BIG_ARRAY_BYTES) is framed piece by piece so that the array's bytes are
copied exactly once, into the payload (msgpack.packb would copy them two or three times); a large payload
(>= FAST_DECODE_BYTES, given as `bytes`) is parsed by a small msgpack reader (msgpack_views.py) that leaves array data in
place (msgpack would copy each bin out first) and hands numpy views over the payload. Both fast paths give
byte-for-byte the same payloads and the same messages as the plain msgpack paths, and MessageError for the
same inputs (tests/test_messages.py checks both against msgpack).
"""
from __future__ import annotations

import dataclasses
import functools
import io
import math
import struct
import threading
import types
import typing
from dataclasses import dataclass, field
from typing import Any, ClassVar

import msgpack
import numpy as np

from sculptbot.runtime.msgpack_views import TooComplex, read_msgpack


class MessageError(ValueError):
    """A payload that cannot be decoded into the message it claims to be."""


# Dtypes that may cross the wire: plain numbers only, never objects or pointers.
ALLOWED_DTYPES = frozenset(
    ["bool", "uint8", "int8", "uint16", "int16", "uint32", "int32", "uint64", "int64",
     "float16", "float32", "float64"])
MAX_ARRAY_BYTES = 512 * 1024 * 1024  # refuse declared sizes beyond this before touching memory
MAX_NDIM = 8
BIG_ARRAY_BYTES = 32 * 1024     # a top-level array this big is framed without msgpack's copies
FAST_DECODE_BYTES = 256 * 1024  # a payload this big is parsed without copying its bins out

_DTYPES = {name: np.dtype(name) for name in ALLOWED_DTYPES}   # name -> dtype (native byte order)
_NAME_OF = {dt: name for name, dt in _DTYPES.items()}          # dtype -> name; dtype.name costs ~1.7 us


@dataclass(frozen=True)
class Header:
    """Transport metadata: who published, its per-publisher sequence number, and when (ns since epoch).

    `cause`, set on what a service emits (outputs and query replies, see service.Runner), says what led to it:
    [n, events], n counting the instance's emissions (1, 2, ...) and events the inputs it handled since its
    previous emission, in order, as runs [port, source, first_seq, last_seq] (port: an input name, "?name" for
    a query on queryable `name`, "@start", "@tick"). It is what lets `replay --check` feed a service exactly
    the inputs it handled live. Empty for everything else (then the wire header has three elements)."""
    source: str = ""
    seq: int = 0
    stamp_ns: int = 0
    cause: Any = ()


def array_field(dtype: str | None = None, shape: tuple | None = None, max_shape: tuple | None = None, **kw) -> Any:
    """A dataclass field holding a numpy array, with an optional dtype and shape (None = any size) check, and
    for arrays a client sizes, upper bounds per dimension (max_shape, None = unbounded)."""
    return field(metadata={"dtype": dtype, "shape": shape, "max_shape": max_shape}, **kw)


# Limits on what a message may carry (the wire rejects more, with a MessageError naming the field and the
# limit, before any handler runs; docs/LIMITS.md lists them all, see message_descriptions.limits).
INT64 = (-(2**63), 2**63 - 1)


def bounded(lo, hi, default=dataclasses.MISSING, **kw) -> Any:
    """An int or float field limited to [lo, hi] (required unless a default is given)."""
    return field(default=default, metadata={"range": (lo, hi)}, **kw)


def text(max_len: int, default=dataclasses.MISSING, **kw) -> Any:
    """A str field of at most max_len characters (required unless a default is given)."""
    return field(default=default, metadata={"max_len": max_len}, **kw)


def mapping(max_bytes: int = 4096, **kw) -> Any:
    """A dict field (default None) whose msgpack encoding takes at most max_bytes."""
    kw.setdefault("default", None)
    return field(metadata={"max_bytes": max_bytes}, **kw)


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
    load_message_types()
    return list(_REGISTRY.values())


_plugins_loaded = False


def load_message_types() -> None:
    """Import every module registered in the "sculptbot.messages" entry-point group (pyproject.toml): the
    runtime decodes any payload without importing the layers above it (sculptbot.interfaces registers its
    types this way, as another package can)."""
    global _plugins_loaded
    if _plugins_loaded:
        return
    _plugins_loaded = True
    from importlib.metadata import entry_points
    for ep in entry_points(group="sculptbot.messages"):
        ep.load()


def lookup(schema: str, version: int) -> type:
    try:
        return _REGISTRY[(schema, version)]
    except KeyError:
        if not _plugins_loaded:
            load_message_types()
            return lookup(schema, version)
        known = sorted(v for (s, v) in _REGISTRY if s == schema)
        if known:
            raise MessageError(f"unknown version {version} of schema {schema!r} (known: {known})") from None
        raise MessageError(f"unknown schema {schema!r}") from None


@functools.cache
def _plain_fields(cls) -> bool:
    """True when a shallow copy of the instance dict is exactly what dataclasses.replace would build: every
    field is an init field, no __post_init__ or InitVar runs, and instances have a __dict__."""
    return (dataclasses.is_dataclass(cls) and not hasattr(cls, "__post_init__") and "__slots__" not in cls.__dict__
            and all(f.init for f in dataclasses.fields(cls))
            and all(f._field_type is not getattr(dataclasses, "_FIELD_INITVAR", None)
                    for f in cls.__dataclass_fields__.values()))


def new_header(source, seq, stamp_ns, cause=()) -> Header:
    h = object.__new__(Header)  # a frozen dataclass: __init__ goes through object.__setattr__ four times
    h.__dict__.update(source=source, seq=seq, stamp_ns=stamp_ns, cause=cause)
    return h


def _valid_cause(cause) -> bool:
    """[n >= 1, [[port, source, first, last], ...]] with str port and source, ints first <= last."""
    if not (isinstance(cause, list) and len(cause) == 2 and type(cause[0]) is int and cause[0] >= 1
            and isinstance(cause[1], list)):
        return False
    return all(isinstance(r, list) and len(r) == 4 and type(r[0]) is str and type(r[1]) is str
               and type(r[2]) is int and type(r[3]) is int and r[2] <= r[3] for r in cause[1])


MAX_STAMP_NS = 2**32 * 10**9 - 1   # 2106: Foxglove's and ROS's times hold the seconds in 32 bits unsigned


def check_header(hdr) -> Header:
    """The Header of a wire header list; MessageError when it is malformed, or its stamp is before 1970 or
    past MAX_STAMP_NS (no clock makes one, and the viewer's channels refuse it)."""
    if (not isinstance(hdr, list) or len(hdr) not in (3, 4) or not isinstance(hdr[0], str)
            or not all(isinstance(x, int) and not isinstance(x, bool) for x in hdr[1:3])
            or (len(hdr) == 4 and not _valid_cause(hdr[3]))):
        raise MessageError(f"bad message header {hdr!r}")
    if not 0 <= hdr[2] <= MAX_STAMP_NS:
        raise MessageError(f"bad message header: stamp_ns {hdr[2]} is not a time between 1970 and 2106")
    return new_header(*hdr)


@dataclass
class Message:
    """Base of all messages: the fields of the dataclass plus a keyword-only header the bus fills in."""
    SCHEMA: ClassVar[str]
    VERSION: ClassVar[int]
    header: Header = field(default_factory=Header, kw_only=True)

    def with_header(self, header: Header):
        """A copy with another header (the same field values, not copied: as dataclasses.replace)."""
        cls = type(self)
        if not _plain_fields(cls):
            return dataclasses.replace(self, header=header)
        new = object.__new__(cls)
        d = new.__dict__
        d.update(self.__dict__)
        d["header"] = header
        return new


# ---------------------------------------------------------------------------------------------- encode

_PLAIN = frozenset([str, int, float, bool, bytes, type(None)])
_local = threading.local()


def _packer() -> msgpack.Packer:
    """This thread's reusable Packer (a Packer is not thread-safe; making one per call costs ~0.3 us)."""
    try:
        return _local.packer
    except AttributeError:
        p = _local.packer = msgpack.Packer(use_bin_type=True)
        return p


def _dtype_name(value: np.ndarray) -> str:
    name = _NAME_OF.get(value.dtype)
    if name is None:  # other spellings and byte orders: as before, by name
        name = value.dtype.name
        if name not in ALLOWED_DTYPES:
            raise MessageError(f"array dtype {value.dtype} cannot be sent")
    return name


def _array_bytes(value: np.ndarray):
    """The array's bytes as a flat byte view, not a copy (a view of an empty array cannot be cast)."""
    if not value.size:
        return b""
    if not value.flags.c_contiguous:
        value = np.ascontiguousarray(value)
    return memoryview(value).cast("B")


def _pack_array(value: np.ndarray) -> dict:
    # msgpack copies the byte view once into the packed buffer (large top-level arrays avoid even that).
    return {"__nd__": _dtype_name(value), "shape": list(value.shape), "data": _array_bytes(value)}


@functools.cache
def _field_names(cls) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls) if f.name != "header")


def _pack_value(value):
    t = type(value)
    if t in _PLAIN:
        return value
    if isinstance(value, np.ndarray):
        return _pack_array(value)
    if isinstance(value, np.generic):
        return value.item()
    if dataclasses.is_dataclass(value):
        if isinstance(value, type):
            return {f.name: _pack_value(getattr(value, f.name)) for f in dataclasses.fields(value)}
        return {name: _pack_value(getattr(value, name)) for name in _all_field_names(t)}
    if isinstance(value, (list, tuple)):
        return [_pack_value(v) for v in value]
    if isinstance(value, dict):
        return {k: _pack_value(v) for k, v in value.items()}
    return value


@functools.cache
def _all_field_names(cls) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls))


def body_of(msg) -> dict:
    return {name: _pack_value(getattr(msg, name)) for name in _field_names(type(msg))}


def _map_header(n: int) -> bytes:
    return bytes([0x80 | n]) if n < 16 else b"\xde" + struct.pack(">H", n) if n < 65536 else b"\xdf" + struct.pack(">I", n)


def _bin_header(n: int) -> bytes:
    if n < 256:
        return bytes([0xc4, n])
    if n < 65536:
        return b"\xc5" + struct.pack(">H", n)
    if n < 2 ** 32:
        return b"\xc6" + struct.pack(">I", n)
    raise MessageError(f"array of {n} bytes is too large for msgpack")


@functools.cache
def _frame_plan(cls):
    """(message prefix up to the header value, {field: packed key}, packed "body" key) for the piecewise path."""
    pack = msgpack.Packer(use_bin_type=True).pack
    prefix = b"\x84" + pack("schema") + pack(cls.SCHEMA) + pack("version") + pack(cls.VERSION) + pack("header")
    return prefix, {name: pack(name) for name in _field_names(cls)}, pack("body")


_ND_KEY, _SHAPE_KEY, _DATA_KEY = b"\x83\xa6__nd__", b"\xa5shape", b"\xa4data"


def _framed(cls, header: list, body: dict, pack) -> list:
    """The pieces of what msgpack.packb would give for the message map, the large arrays (left as ndarrays in
    `body`) as byte views: joining them copies the arrays' bytes once, straight into the payload."""
    prefix, keys, body_key = _frame_plan(cls)
    pieces = [prefix, pack(header), body_key, _map_header(len(body))]
    append = pieces.append
    for name, value in body.items():
        append(keys[name])
        if type(value) is np.ndarray:
            data = _array_bytes(value)
            pieces += [_ND_KEY, pack(_dtype_name(value)), _SHAPE_KEY, pack(list(value.shape)), _DATA_KEY,
                       _bin_header(len(data)), data]
        else:
            append(pack(value))
    return pieces


def _encode(msg) -> bytes | list:
    """The payload as bytes, or as a list of pieces (bytes and byte views) when it holds a large array."""
    cls = type(msg)
    if not hasattr(cls, "SCHEMA"):
        raise MessageError(f"{cls.__name__} is not a registered message")
    body, big = {}, False
    for name in _field_names(cls):
        value = getattr(msg, name)
        if type(value) is np.ndarray and value.nbytes >= BIG_ARRAY_BYTES:
            _dtype_name(value)  # refuse an unsendable dtype before anything else
            body[name], big = value, True
        else:
            body[name] = _pack_value(value)
    h = msg.header
    header = [h.source, h.seq, h.stamp_ns, list(h.cause)] if h.cause else [h.source, h.seq, h.stamp_ns]
    pack = _packer().pack
    try:
        if big:
            return _framed(cls, header, body, pack)
        return pack({"schema": cls.SCHEMA, "version": cls.VERSION, "header": header, "body": body})
    except BaseException:
        _local.__dict__.pop("packer", None)  # never reuse a Packer an exception went through
        raise


def encode(msg) -> bytes:
    """Message -> msgpack bytes."""
    out = _encode(msg)
    return out if type(out) is bytes else b"".join(out)


def encode_into(msg, buffer: bytearray | None = None) -> bytes | bytearray:
    """encode(), for a sender that hands the payload to zenoh (which copies it) and can reuse a buffer: a
    payload holding a large array is written into `buffer` if that has exactly the payload's size, else into
    a new bytearray, which is returned; other payloads come back as bytes. (A fresh 1.5 MB bytes object per
    message, freed while zenoh held its own copy, had glibc trim and re-fault the heap: ~700 page faults and
    up to ~0.9 ms per camera frame.)"""
    out = _encode(msg)
    if type(out) is bytes:
        return out
    size = 0
    for piece in out:
        size += len(piece)
    if buffer is None or len(buffer) != size:
        buffer = bytearray(size)
    view, pos = memoryview(buffer), 0
    for piece in out:
        stop = pos + len(piece)
        view[pos:stop] = piece
        pos = stop
    return buffer


def encode_body(msg) -> bytes:
    """The body alone: what `replay --check` compares byte for byte (the header is transport metadata)."""
    return msgpack.packb(body_of(msg), use_bin_type=True)


# ---------------------------------------------------------------------------------------------- decode

def _unpack_array(obj: dict) -> np.ndarray:
    dtype, shape, data = obj.get("__nd__"), obj.get("shape"), obj.get("data")
    dt = _DTYPES.get(dtype) if type(dtype) is str else None
    if dt is None:
        raise MessageError(f"array dtype {dtype!r} is not allowed")
    if type(shape) is not list or len(shape) > MAX_NDIM:
        raise MessageError(f"array shape {shape!r} is not a list of non-negative ints")
    for n in shape:
        if type(n) is not int or n < 0:
            raise MessageError(f"array shape {shape!r} is not a list of non-negative ints")
    # bytes from msgpack; a read-only view over the payload from the large-payload reader (msgpack_views)
    if type(data) is not bytes and type(data) is not memoryview:
        raise MessageError("array data is not bytes")
    expected = math.prod(shape) * dt.itemsize
    if expected > MAX_ARRAY_BYTES:
        raise MessageError(f"array declares {expected} bytes, more than the {MAX_ARRAY_BYTES} limit")
    if expected != len(data):
        raise MessageError(f"array declares shape {shape} {dtype} ({expected} bytes) but holds {len(data)} bytes")
    array = np.frombuffer(data, dtype=dt)
    return array if len(shape) == 1 else array.reshape(shape)


def _object_hook(obj: dict):
    if "__nd__" in obj:
        return _unpack_array(obj)
    return obj


def _unpack(data) -> Any:
    try:
        if type(data) is bytes and len(data) >= FAST_DECODE_BYTES:
            try:
                return read_msgpack(data, _unpack_array)
            except TooComplex:
                pass  # e.g. a long list of numbers: msgpack's unpacker below
        return msgpack.unpackb(data, raw=False, object_hook=_object_hook, strict_map_key=True)
    except MessageError:
        raise
    except Exception as exc:  # msgpack raises several types for malformed input
        raise MessageError(f"malformed msgpack payload ({type(exc).__name__}: {exc})") from None


# ---------------------------------------------------------------------------------------------- checking

def _where(cls, name) -> str:
    return f"{getattr(cls, 'SCHEMA', cls.__name__)}.{name}"


def _type_error(cls, name, expected, value) -> MessageError:
    return MessageError(f"{_where(cls, name)}: expected {expected}, got {type(value).__name__}")


def _checker(cls, name: str, annotation, meta) -> typing.Callable[[Any], Any]:
    """A function that checks (and lightly coerces) one decoded field against its annotation, built once
    per field: branching on the annotation per message cost more than decoding a small message."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        return _union_checker(cls, name, annotation, meta)
    if annotation is np.ndarray:
        return _array_checker(cls, name, meta)
    if annotation in (int, float) and meta.get("range"):
        return _range_checker(cls, name, annotation, meta["range"])
    if annotation is str and meta.get("max_len"):
        return _text_checker(cls, name, meta["max_len"])
    if annotation in (float, int, str, bool, bytes):
        return _scalar_checker(cls, name, annotation)
    if origin in (list, tuple):
        return _sequence_checker(cls, name, annotation)
    if origin is dict or annotation is dict:
        return _map_checker(cls, name, meta.get("max_bytes"))
    if dataclasses.is_dataclass(annotation):
        def check_nested(value):
            if not isinstance(value, dict):
                raise _type_error(cls, name, annotation.__name__, value)
            return _build(annotation, value)
        return check_nested
    if annotation is Any:
        return lambda value: value

    def unsupported(value):
        raise MessageError(f"{_where(cls, name)}: unsupported field type {annotation!r}")
    return unsupported


def _union_checker(cls, name: str, annotation, meta):
    """`A | B | None`: the first alternative that accepts the value; the first one's error otherwise."""
    args = typing.get_args(annotation)
    optional = type(None) in args
    alternatives = [_checker(cls, name, a, meta) for a in args if a is not type(None)]

    def check_union(value):
        if value is None and optional:
            return None
        errors = []
        for alt in alternatives:
            try:
                return alt(value)
            except MessageError as exc:
                errors.append(str(exc))
        raise MessageError(errors[0] if errors else f"{_where(cls, name)}: bad value")
    return check_union


def _array_checker(cls, name: str, meta):
    """An array: its dtype and shape as the field's metadata says (None: any length on that axis), and no
    axis above max_shape."""
    want_dtype, want_shape = meta.get("dtype"), meta.get("shape")
    want_dt = np.dtype(want_dtype) if want_dtype else None
    want_ndim = None if want_shape is None else len(want_shape)
    fixed = () if want_shape is None else tuple((i, w) for i, w in enumerate(want_shape) if w is not None)
    max_shape = meta.get("max_shape")

    def check_array(value):
        if not isinstance(value, np.ndarray):
            raise _type_error(cls, name, "array", value)
        if want_dt is not None and value.dtype != want_dt and value.dtype.name != want_dtype:
            raise MessageError(f"{_where(cls, name)}: expected dtype {want_dtype}, got {value.dtype}")
        if want_ndim is not None:
            shape = value.shape
            if len(shape) != want_ndim:
                raise MessageError(f"{_where(cls, name)}: expected shape {want_shape}, got {shape}")
            for i, w in fixed:
                if shape[i] != w:
                    raise MessageError(f"{_where(cls, name)}: expected shape {want_shape}, got {shape}")
        if max_shape is not None and any(m is not None and n > m for n, m in zip(value.shape, max_shape)):
            raise MessageError(f"{_where(cls, name)}: shape {value.shape} is above the limit {max_shape}")
        return value
    return check_array


def _range_checker(cls, name: str, annotation, limits):
    plain = _scalar_checker(cls, name, annotation)
    lo, hi = limits

    def check_range(value):
        value = plain(value)
        if not lo <= value <= hi:  # NaN fails too
            raise MessageError(f"{_where(cls, name)}: {value!r} outside the limits [{lo}, {hi}]")
        return value
    return check_range


def _text_checker(cls, name: str, most: int):
    def check_text(value):
        if type(value) is not str:
            raise _type_error(cls, name, "str", value)
        if len(value) > most:
            raise MessageError(f"{_where(cls, name)}: {len(value)} characters, above the limit of {most}")
        return value
    return check_text


def _scalar_checker(cls, name: str, annotation):
    """float takes an int too (a sender may write 1 for 1.0) and makes it a float; int refuses a bool (a bool is an
    int in Python); str, bool and bytes are exact."""
    if annotation is float:
        def check_float(value):
            t = type(value)
            if t is float:
                return value
            if t is bool or not isinstance(value, (int, float)):
                raise _type_error(cls, name, "float", value)
            return float(value)
        return check_float
    if annotation is int:
        def check_int(value):
            if type(value) is int:
                return value
            if isinstance(value, bool) or not isinstance(value, int):
                raise _type_error(cls, name, "int", value)
            return value
        return check_int

    def check_exact(value):
        if type(value) is not annotation:
            raise _type_error(cls, name, annotation.__name__, value)
        return value
    return check_exact


def _sequence_checker(cls, name: str, annotation):
    """list[T] checks each item; tuple[A, B] each position and the length; msgpack gives lists either way."""
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    item = each = None
    if args and args[-1] is not Ellipsis and origin is list:
        item = _checker(cls, name, args[0], {})
    elif args and origin is tuple and Ellipsis not in args:
        each = [_checker(cls, name, a, {}) for a in args]

    def check_sequence(value):
        if not isinstance(value, list):
            raise _type_error(cls, name, "list", value)
        if item is not None:
            value = [item(v) for v in value]
        elif each is not None:
            if len(each) != len(value):
                raise MessageError(f"{_where(cls, name)}: expected {len(each)} items, got {len(value)}")
            value = [c(v) for c, v in zip(each, value)]
        return tuple(value) if origin is tuple else value
    return check_sequence


def _map_checker(cls, name: str, max_bytes: int | None):
    def check_map(value):
        if not isinstance(value, dict):
            raise _type_error(cls, name, "map", value)
        if max_bytes is not None:
            size = len(msgpack.packb(value, use_bin_type=True, default=_pack_value))
            if size > max_bytes:
                raise MessageError(f"{_where(cls, name)}: {size} bytes encoded, above the limit of {max_bytes}")
        return value
    return check_map


@functools.cache
def _plan(cls) -> tuple[tuple, frozenset]:
    """Per class, once: (name, checker, required) for each body field, and all field names. Resolving type
    hints costs more than decoding a small message, so it is not done per message."""
    hints = typing.get_type_hints(cls)
    fields = tuple((f.name, _checker(cls, f.name, hints[f.name], f.metadata),
                    f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING)
                   for f in dataclasses.fields(cls) if f.name != "header")
    return fields, frozenset(f.name for f in dataclasses.fields(cls))


def _build(cls, body: dict, header: Header | None = None):
    fields, names = _plan(cls)
    kwargs = {}
    for name, check, required in fields:
        if name in body:
            kwargs[name] = check(body[name])
        elif required:
            raise MessageError(f"{getattr(cls, 'SCHEMA', cls.__name__)}: missing field {name!r}")
    if len(kwargs) != len(body):
        unknown = body.keys() - names
        if unknown:
            # repr: the keys of a hostile body may mix str and bytes, which do not sort together
            raise MessageError(f"{getattr(cls, 'SCHEMA', cls.__name__)}: unknown fields "
                               f"[{', '.join(sorted(map(repr, unknown)))}]")
    if header is not None:
        kwargs["header"] = header
    return cls(**kwargs)


_TOP_KEYS = frozenset(["schema", "version", "header", "body"])


def decode(data: bytes | bytearray | memoryview, expect: type | None = None):
    """msgpack bytes -> message. With `expect`, anything else is a MessageError; so is any payload this
    decoder did not foresee (the services catch MessageError: nothing a sender writes may end one)."""
    try:
        return _decode(data, expect)
    except MessageError:
        raise
    except Exception as exc:
        raise MessageError(f"payload does not decode ({type(exc).__name__}: {exc})") from None


def _decode(data, expect: type | None):
    top = _unpack(data)
    if type(top) is not dict or not top.keys() >= _TOP_KEYS:
        if not isinstance(top, dict) or not _TOP_KEYS <= set(top):
            raise MessageError("payload is not a SculptBot message (needs schema, version, header, body)")
    schema, version, hdr, body = top["schema"], top["version"], top["header"], top["body"]
    if not isinstance(schema, str) or not isinstance(version, int) or not isinstance(body, dict):
        raise MessageError("message schema, version or body has the wrong type")
    if (type(hdr) is not list or len(hdr) != 3 or type(hdr[0]) is not str
            or type(hdr[1]) is not int or type(hdr[2]) is not int or not 0 <= hdr[2] <= MAX_STAMP_NS):
        header = check_header(hdr)  # the slow path: a cause, or something wrong
    else:
        header = new_header(*hdr)
    try:
        cls = _REGISTRY[(schema, version)]
    except (KeyError, TypeError):
        cls = lookup(schema, version)
    if expect is not None and cls is not expect:
        raise MessageError(f"expected {expect.SCHEMA} v{expect.VERSION}, got {schema} v{version}")
    return _build(cls, body, header)


def peek_schema(data: bytes) -> tuple[str, int, Header]:
    """Schema, version and header of a payload without unpacking its body. encode() writes schema, version
    and header before the body, so reading map entries until those three are seen touches only the first few
    hundred bytes (unpacking all of a camera frame costs 0.2 ms, on the recorder's hot path)."""
    unpacker = msgpack.Unpacker(io.BytesIO(data), raw=False, read_size=1024, max_buffer_size=len(data) + 1024,
                                strict_map_key=True)
    found: dict = {}
    try:
        for _ in range(unpacker.read_map_header()):
            key = unpacker.unpack()
            if key in ("schema", "version", "header") and len(found) < 3:
                found[key] = unpacker.unpack()
                if len(found) == 3:
                    break
            else:
                unpacker.skip()
        return found["schema"], found["version"], check_header(found["header"])
    except MessageError:
        raise
    except Exception as exc:  # not a map, missing keys, malformed or truncated msgpack
        raise MessageError(f"payload is not a SculptBot message ({type(exc).__name__}: {exc})") from None
