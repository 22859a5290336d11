"""A msgpack reader that leaves large bins where they are: the zero-copy half of the codec (messages.py).

msgpack-python's unpacker copies every bin into a new bytes object; for a 1.5 MB camera frame that copy is
most of the decode. `read_msgpack` reads the same format in Python and hands each bin that is a map value
to the map as a read-only memoryview over the payload, so an array map ({"__nd__", "shape", "data"}) becomes
a numpy view of the received bytes (through the caller's `array_hook`) and any other map gets `bytes` as
msgpack would. It is used for large payloads only (a few containers, big bins): past FAST_DECODE_ITEMS
container items it raises TooComplex and the caller falls back to msgpack's C unpacker.
"""
from __future__ import annotations

import struct

import msgpack


class TooComplex(Exception):
    """The large-payload reader gives up (too many items, too deep): msgpack's own unpacker takes over."""


class Malformed(Exception):
    pass


FAST_DECODE_ITEMS = 256  # beyond this many container items, msgpack's C unpacker (and its bin copies) wins
_be = struct.Struct
_U16, _U32, _U64 = _be(">H").unpack_from, _be(">I").unpack_from, _be(">Q").unpack_from
_I8, _I16, _I32, _I64 = _be(">b").unpack_from, _be(">h").unpack_from, _be(">i").unpack_from, _be(">q").unpack_from
_F32, _F64 = _be(">f").unpack_from, _be(">d").unpack_from
# (struct reader, size) of the fixed-size scalars, by type byte
_SCALARS = {0xca: (_F32, 4), 0xcb: (_F64, 8), 0xcc: (None, 1), 0xcd: (_U16, 2), 0xce: (_U32, 4), 0xcf: (_U64, 8),
            0xd0: (_I8, 1), 0xd1: (_I16, 2), 0xd2: (_I32, 4), 0xd3: (_I64, 8)}
_FIXEXT = {0xd4: 1, 0xd5: 2, 0xd6: 4, 0xd7: 8, 0xd8: 16}


def read_msgpack(data: bytes, array_hook):
    """msgpack.unpackb(data, raw=False, strict_map_key=True, object_hook=...), except that bins
    that are map values are read as memoryviews over `data` (no copy): an array map turns its bin into a numpy
    view, any other map gets `bytes` as msgpack gives. Raises Malformed (or IndexError, struct.error,
    UnicodeDecodeError, ValueError) on bad input, TooComplex where msgpack's unpacker should do it."""
    state = [memoryview(data), len(data), FAST_DECODE_ITEMS, array_hook]  # view, end, items left, hook
    try:
        value, pos = _read(data, state, 0, False)
    except RecursionError:
        raise TooComplex from None
    if pos != state[1]:
        raise Malformed(f"{state[1] - pos} bytes of extra data after the message")
    return value


def _sized(state, pos, n):
    stop = pos + n
    if stop > state[1]:
        raise Malformed("truncated")
    return stop


def _count(state, pos, n):
    if n > state[1] - pos:  # every item takes at least a byte: refuse huge declared counts at once
        raise Malformed(f"{n} items declared, {state[1] - pos} bytes left")
    state[2] -= n
    if state[2] < 0:
        raise TooComplex


def _read_map(data, state, n, pos, as_view=False):
    _count(state, pos, n)
    out = {}
    views = False
    for _ in range(n):
        b = data[pos]
        if 0xa0 <= b <= 0xbf:  # a short string, as nearly every key is: read here
            stop = pos + 1 + (b & 0x1f)
            if stop > state[1]:
                raise Malformed("truncated")
            key, pos = data[pos + 1:stop].decode("utf-8"), stop
        else:
            key, pos = _read(data, state, pos, False)
            if type(key) is not str and type(key) is not bytes:
                raise ValueError(f"{type(key).__name__} is not allowed for map key")
        value, pos = _read(data, state, pos, True)
        if type(value) is memoryview:
            views = True
        out[key] = value
    if "__nd__" in out:
        return state[3](out), pos
    if views:
        for key, value in out.items():
            if type(value) is memoryview:
                out[key] = bytes(value)
    return out, pos


def _read_array(data, state, n, pos, as_view=False):
    _count(state, pos, n)
    out = []
    append = out.append
    for _ in range(n):
        value, pos = _read(data, state, pos, False)
        append(value)
    return out, pos


def _read_str(data, state, n, pos, as_view=False):
    stop = _sized(state, pos, n)
    return data[pos:stop].decode("utf-8"), stop


def _read_bin(data, state, n, pos, as_view):
    stop = _sized(state, pos, n)
    return (state[0][pos:stop] if as_view else data[pos:stop]), stop


def _read_ext(data, state, n, pos, as_view=False):
    stop = _sized(state, pos + 1, n)
    code, payload = _I8(data, pos)[0], data[pos + 1:stop]
    return (msgpack.Timestamp.from_bytes(payload) if code == -1 else msgpack.ExtType(code, payload)), stop


def _read(data, state, pos, as_view):
    """(value, position after it) of the msgpack object at `pos`."""
    b = data[pos]
    pos += 1
    if b < 0x80:
        return b, pos
    if b >= 0xe0:
        return b - 0x100, pos
    if b < 0x90:
        return _read_map(data, state, b & 0x0f, pos)
    if b < 0xa0:
        return _read_array(data, state, b & 0x0f, pos)
    if b < 0xc0:
        stop = pos + (b & 0x1f)
        if stop > state[1]:
            raise Malformed("truncated")
        return data[pos:stop].decode("utf-8"), stop
    if b == 0xc0:
        return None, pos
    if b == 0xc2:
        return False, pos
    if b == 0xc3:
        return True, pos
    scalar = _SCALARS.get(b)
    if scalar is not None:
        unpack, size = scalar
        stop = _sized(state, pos, size)
        return (data[pos] if unpack is None else unpack(data, pos)[0]), stop
    sized = _LENGTH_PREFIXED.get(b)
    if sized is not None:  # a length of 1, 2 or 4 bytes, then that many bytes or items
        read, width = sized
        n = data[pos] if width == 1 else (_U16 if width == 2 else _U32)(data, pos)[0]
        return read(data, state, n, pos + width, as_view)
    if b in _FIXEXT:
        return _read_ext(data, state, _FIXEXT[b], pos)
    raise Malformed(f"byte 0x{b:02x} starts no msgpack object")


# type byte -> (reader, width of its big-endian length field)
_LENGTH_PREFIXED = {0xc4: (_read_bin, 1), 0xc5: (_read_bin, 2), 0xc6: (_read_bin, 4),
                    0xd9: (_read_str, 1), 0xda: (_read_str, 2), 0xdb: (_read_str, 4),
                    0xdc: (_read_array, 2), 0xdd: (_read_array, 4), 0xde: (_read_map, 2), 0xdf: (_read_map, 4),
                    0xc7: (_read_ext, 1), 0xc8: (_read_ext, 2), 0xc9: (_read_ext, 4)}
