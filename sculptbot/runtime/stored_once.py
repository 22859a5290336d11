"""Each large array stored once in a recording, and read back byte for byte.

In a simulated run every camera frame's colour and depth travel twice: in the world's traced `world/render`
reply and in the camera's frame (which copies the reply's arrays). Recorded as received, an 8-grasp sculpt
holds 55 MB of frames twice. The writer (recordings.RecordingWriter) therefore looks for the large arrays in
each payload and, where the same bytes were stored before, writes the payload with those stretches cut out
and a reference to where they are: (topic, log time, offset) of the message that holds them in full.

Finding them needs no decode: messages.py packs an array as a map whose "data" key is followed by a bin
header and the array's bytes, nested payloads (a QueryTrace's) included, so a search for that key and bin
header finds every large array. Restoring needs no decode either: the reader splices the referenced bytes back
into the gaps, and the payload it yields is the payload the recorder received, whatever it held (a stretch
found by mistake would come back just as exactly). Each restored stretch is checked against its SHA-256.

A spliced record: msgpack [1, [[start, length, topic, log_time, offset, sha256], ...], the rest], on a channel
of its own with message encoding SPLICED_ENCODING, so that other MCAP tools do not take it for msgpack.
"""
from __future__ import annotations

import hashlib
from collections import OrderedDict

import msgpack

SPLICED_ENCODING = "x-sculptbot-spliced-msgpack"
MIN_BYTES = 1 << 16            # arrays below this are not worth a reference
REMEMBERED = 1024              # arrays the writer remembers (about 10 s of four 30 Hz cameras' colour and depth)
_MARKERS = ((b"\xa4data\xc6", 4), (b"\xa4data\xc5", 2))  # "data" then a bin32 / bin16 header


class Unresolved(Exception):
    """A spliced record whose referenced bytes cannot be found (a damaged or missing part of the file)."""


def array_spans(payload: bytes, min_bytes: int = MIN_BYTES) -> list[tuple[int, int]]:
    """(start, length) of the array bytes of at least min_bytes in a payload, in order, not overlapping."""
    found = []
    for marker, width in _MARKERS:
        at = payload.find(marker)
        while at >= 0:
            start = at + len(marker) + width
            n = int.from_bytes(payload[at + len(marker):start], "big")
            if n >= min_bytes and start + n <= len(payload):
                found.append((start, n))
                at = payload.find(marker, start + n)
            else:
                at = payload.find(marker, at + 1)
    spans, end = [], 0
    for start, n in sorted(found):
        if start >= end:   # an outer bin holding an inner one (a nested payload) cannot occur: bins are leaves
            spans.append((start, n))
            end = start + n
    return spans


class StoreOnce:
    """The writer's half: remembers where the arrays it stored are, and splices out those seen before."""

    def __init__(self, min_bytes: int = MIN_BYTES, remembered: int = REMEMBERED):
        self.min_bytes, self.remembered = min_bytes, remembered
        self._where: OrderedDict[bytes, tuple[str, int, int]] = OrderedDict()

    def splice(self, topic: str, log_time: int, payload: bytes) -> bytes | None:
        """The spliced record of `payload` when some of its arrays were stored before, else None (store it as
        it is). Either way the arrays stored in full here are remembered as being here."""
        if len(payload) < self.min_bytes:
            return None
        view = memoryview(payload)
        refs, pieces, pos = [], [], 0
        for start, n in array_spans(payload, self.min_bytes):
            digest = hashlib.sha256(view[start:start + n]).digest()
            where = self._where.get(digest)
            if where is None:
                self._where[digest] = (topic, log_time, start)
                if len(self._where) > self.remembered:
                    self._where.popitem(last=False)
                continue
            self._where.move_to_end(digest)
            refs.append([start, n, where[0], where[1], where[2], digest])
            pieces.append(view[pos:start])
            pos = start + n
        if not refs:
            return None
        pieces.append(view[pos:])
        return msgpack.packb([1, refs, b"".join(pieces)], use_bin_type=True)


def restore(record: bytes, fetch) -> bytes:
    """The payload a spliced record stands for. fetch(topic, log_time) -> the payloads of the messages on that
    topic at that log time (usually one; none when it is not in the file); the one whose bytes match is used."""
    _version, refs, rest = _unpack(record)
    out, taken, pos = [], 0, 0     # taken: bytes of `rest` used; pos: length of the payload so far
    try:
        for start, n, topic, log_time, offset, digest in refs:
            out.append(rest[taken:taken + start - pos])
            taken += start - pos
            sources = fetch(topic, log_time)
            piece = next((p[offset:offset + n] for p in sources
                          if hashlib.sha256(p[offset:offset + n]).digest() == digest), None)
            if piece is None:
                raise Unresolved(f"{n} bytes from the message on {topic} at log time {log_time} "
                                 + ("do not match it" if sources else "are not in the file (a damaged chunk?)"))
            out.append(piece)
            pos = start + n
    except (TypeError, ValueError) as exc:
        raise Unresolved(f"a spliced record with a malformed reference ({exc})") from None
    out.append(rest[taken:])
    return b"".join(out)


def _unpack(record: bytes):
    try:
        version, refs, rest = msgpack.unpackb(record, raw=False)
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise Unresolved(f"a spliced record that does not parse ({type(exc).__name__})") from None
    if version != 1 or not isinstance(refs, list) or not isinstance(rest, bytes):
        raise Unresolved(f"a spliced record of an unknown layout (version {version!r})")
    return version, refs, rest
