"""Recordings: the MCAP layout SculptBot writes, a reader that tolerates truncated files, and
the file checks the CLI shares (`info`, `cat` and `recover` are in recording_tools.py).

Layout: one channel per (topic, schema); message encoding "msgpack" (the raw bus payload, unchanged), a JSON
schema per channel (schema encoding "jsonschema", from message_descriptions.json_schema); MCAP `sequence` = header.seq,
`publish_time` = header.stamp_ns, `log_time` = when the recorder received it. Payloads whose envelope does
not decode (not msgpack, unknown schema or version, bad header) go to a channel with no schema (schema id 0,
channel metadata undecodable=true); bodies are not validated while recording (a full decode of a camera frame
costs more than writing it), `recordings cat` shows any that fail. Chunks are zstd-compressed by default
(level 3, as rosbag2's MCAP storage does; each chunk records its compression, so readers need no flag;
`compression="none"` writes them plain); the recorder closes a chunk at every flush, so a killed recorder
leaves every flushed chunk readable by a linear scan, and a damaged compressed chunk costs only itself.
Large arrays are stored once (stored_once.py): a payload holding arrays already in the file is written with
them cut out, on a channel of its own (message encoding stored_once.SPLICED_ENCODING), and every reader here
puts them back, so what is read is exactly what was received.
"""
from __future__ import annotations

import io
import json
import mmap
import os
import stat
import struct
import threading
from collections import OrderedDict
from dataclasses import dataclass
from typing import Iterator

import zenoh
import zstandard
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Footer, Metadata, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from sculptbot.runtime import message_descriptions, messages, schemas, stored_once  # noqa: F401  (schemas: the runtime's types)
from sculptbot.runtime.messages import MessageError

MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
START_METADATA = "sculptbot.recording"  # written when recording starts: robot, topics, start time
STATS_METADATA = "sculptbot.recorder"  # counts (received, written, dropped, undecodable): at each drop and at exit
RECOVERED_METADATA = "sculptbot.recovered"  # written by `recordings recover`: the source and what it lacked
PART_SUFFIX = ".part"  # a file being written by recover or export; renamed to its name only once complete
LIBRARY = "sculptbot"
COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
_U32, _U64 = 2**32, 2**64
RECENT_BYTES = 256 << 20   # large payloads a reader keeps for the spliced records after them (stored_once.py)


# ------------------------------------------------------------------------------------------- topics

class TopicFilter:
    """Zenoh key-expression patterns (relative to the robot namespace) matched against concrete topics.
    None matches every topic, an empty list none."""

    def __init__(self, patterns: list[str] | None):
        self.patterns = None if patterns is None else [zenoh.KeyExpr(self.key(p)) for p in patterns]
        self._cache: dict[str, bool] = {}

    @staticmethod
    def key(topic: str) -> str:
        """The key expression a topic or pattern is matched as."""
        return topic

    def __call__(self, topic: str) -> bool:
        if self.patterns is None:
            return True
        hit = self._cache.get(topic)
        if hit is None:
            try:
                key = zenoh.KeyExpr(self.key(topic))
                hit = any(p.includes(key) for p in self.patterns)
            except Exception:  # not a valid key: it cannot have come over the bus under a pattern
                hit = False
            self._cache[topic] = hit
        return hit


class RecordedTopicFilter(TopicFilter):
    """A TopicFilter for the topics of a file. An MCAP topic may begin with "/" (the viewable copies,
    /view/... in services/viewer/bridge.py; other tools' files), which no key expression can: one leading "/"
    is dropped from topics and patterns alike, so "**" selects every topic and "/view/**" the viewable ones."""

    @staticmethod
    def key(topic: str) -> str:
        return topic[1:] if topic.startswith("/") else topic


# ------------------------------------------------------------------------------------------- writing

def _header_fields(payload: bytes):
    """(schema class, header) of a SculptBot payload; MessageError when it is not one we can file."""
    name, version, header = messages.peek_schema(payload)
    if not isinstance(name, str) or not isinstance(version, int):
        raise MessageError("schema name or version has the wrong type")
    cls = messages.lookup(name, version)
    if not 0 <= header.seq < _U32 or not 0 <= header.stamp_ns < _U64:  # MCAP field widths
        raise MessageError(f"bad message header {header!r}")
    return cls, header


class RecordingWriter:
    """Writes bus payloads into an MCAP file in the layout above. Not thread-safe: one writer thread."""

    def fileno(self) -> int:
        """The open file's descriptor (`record` checks that the file it writes is still the one named)."""
        return self._file.fileno()

    def __init__(self, path: str, chunk_size: int = 1 << 20, compression: str = "zstd", store_once: bool = True):
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {sorted(COMPRESSIONS)}, got {compression!r}")
        self.path = path
        self.compression = compression
        self._once = stored_once.StoreOnce() if store_once else None
        self._file = open(path, "wb")
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=COMPRESSIONS[compression])
        self._writer.start(profile="", library=LIBRARY)
        self._schemas: dict = {}
        self._channels: dict = {}
        self.written = self.undecodable = self.bytes = self.foreign = 0
        self.closed = False

    def _schema_id(self, cls) -> int:
        sid = self._schemas.get(cls)
        if sid is None:
            data = json.dumps(message_descriptions.json_schema(cls), sort_keys=True).encode()
            sid = self._schemas[cls] = self._writer.register_schema(cls.SCHEMA, SCHEMA_ENCODING, data)
        return sid

    def _channel_id(self, topic: str, cls, spliced: bool = False) -> int:
        cid = self._channels.get((topic, cls, spliced))
        if cid is None:
            if cls is None:
                cid = self._writer.register_channel(topic, "", 0, {"undecodable": "true"})
            elif spliced:   # the same messages with their repeated arrays cut out (stored_once.py)
                cid = self._writer.register_channel(topic, stored_once.SPLICED_ENCODING, self._schema_id(cls),
                                                    {"schema_version": str(cls.VERSION), "stored_once": "true"})
            else:
                cid = self._writer.register_channel(topic, MESSAGE_ENCODING, self._schema_id(cls),
                                                    {"schema_version": str(cls.VERSION)})
            self._channels[(topic, cls, spliced)] = cid
        return cid

    def write(self, topic: str, payload: bytes, log_time: int) -> bool:
        """File one payload; False when it did not decode (then it goes to the topic's schemaless channel)."""
        try:
            cls, header = _header_fields(payload)
        except MessageError:
            self._writer.add_message(self._channel_id(topic, None), log_time, payload, log_time, 0)
            self.undecodable += 1
            ok = False
        else:
            spliced = self._once.splice(topic, log_time, payload) if self._once is not None else None
            self._writer.add_message(self._channel_id(topic, cls, spliced is not None), log_time,
                                     payload if spliced is None else spliced, header.stamp_ns, header.seq)
            ok = True
        self.written += 1
        self.bytes += len(payload)
        return ok

    def write_foreign(self, topic: str, schema: tuple[str, str, bytes], message_encoding: str, data: bytes,
                      log_time: int) -> None:
        """File a message of another encoding (schema = (name, encoding, data)), on a channel of its own: the
        viewable channels (protobuf Foxglove schemas, JSON) beside the exact msgpack ones. Readers of this
        project skip them (Record.encoding), viewers read them."""
        key = ("foreign", topic, message_encoding, schema)
        cid = self._channels.get(key)
        if cid is None:
            skey = ("foreign", schema)
            sid = self._schemas.get(skey) or self._writer.register_schema(*schema)
            self._schemas[skey] = sid
            cid = self._channels[key] = self._writer.register_channel(topic, message_encoding, sid, {})
        self._writer.add_message(cid, log_time, data, log_time, 0)
        self.foreign += 1  # not counted in `written`: that is the bus messages filed

    def write_raw(self, schema: Schema | None, channel: Channel, msg: McapMessage, payload: bytes | None = None
                  ) -> None:
        """Copy a record (used by `recover`), keeping the original schema text. `payload`: the message as
        received, when the record is a spliced one (RecordingReader.payload); a bus message is stored in this
        file's layout, its repeated arrays once (so `recover` also compacts a recording of an older layout)."""
        encoding, metadata, data = channel.message_encoding, dict(channel.metadata), msg.data
        if encoding == stored_once.SPLICED_ENCODING:
            if payload is None:
                raise ValueError("write_raw of a spliced record needs its restored payload")
            encoding, data = MESSAGE_ENCODING, payload
            metadata.pop("stored_once", None)
        if encoding == MESSAGE_ENCODING and self._once is not None:
            spliced = self._once.splice(channel.topic, msg.log_time, data)
            if spliced is not None:
                encoding, data = stored_once.SPLICED_ENCODING, spliced
                metadata["stored_once"] = "true"
        key = ("raw", channel.topic, encoding, schema.name if schema else "",
               schema.data if schema else b"", tuple(sorted(metadata.items())))
        cid = self._channels.get(key)
        if cid is None:
            sid = 0
            if schema is not None:
                skey = ("raw", schema.name, schema.encoding, schema.data)
                sid = self._schemas.get(skey) or self._writer.register_schema(schema.name, schema.encoding, schema.data)
                self._schemas[skey] = sid
            cid = self._channels[key] = self._writer.register_channel(channel.topic, encoding, sid, metadata)
        self._writer.add_message(cid, msg.log_time, data, msg.publish_time, msg.sequence)
        self.written += 1
        self.bytes += len(msg.data)

    def add_metadata(self, name: str, data: dict) -> None:
        self._writer.add_metadata(name, {k: str(v) for k, v in data.items()})

    def flush(self) -> None:
        """Close the chunk in progress and hand everything to the OS: it survives a kill -9 from here on."""
        self._writer.flush()

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._writer.finish()  # summary, chunk and message indexes, footer
            self._file.close()

    def discard(self) -> None:
        """Close the file without finishing it: a copy that failed or was interrupted, about to be removed.
        Also after a close() that failed midway (a full disk): the file is open still, and closing it flushes
        what is buffered, which fails again there; the descriptor is closed all the same (io's close)."""
        self.closed = True
        if not self._file.closed:
            try:
                self._file.close()
            except OSError:
                pass


# ------------------------------------------------------------------------------------------- reading

@dataclass
class Record:
    topic: str
    log_time: int
    publish_time: int
    sequence: int
    payload: bytes
    schema: str  # "" for undecodable payloads
    channel_id: int
    encoding: str = MESSAGE_ENCODING  # the channel's message encoding: another one is a viewable copy, not ours


class NotARecording(ValueError):
    """The file is not MCAP at all, or cannot be read (bad input, exit 2 at the command line)."""


MCAP_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, length: the framing of every MCAP record
_CHUNK_OPCODE = 0x06
_MAX_OPCODE = 0x10  # the highest opcode the MCAP spec defines; anything above is damage
# What a damaged chunk raises on its way out: framing and parsing errors, and from its decompression zstd's
# error (a cut or altered frame) or lz4's RuntimeError; a chunk that decompresses to wrong bytes fails its CRC.
# A damaged size (the chunk's uncompressed size, its records' length, the size in a zstd frame's header: no
# CRC covers them) asks for more bytes than can be allocated: OverflowError or MemoryError (_SIZE_ERRORS).
_SIZE_ERRORS = (OverflowError, MemoryError)
_RECORD_ERRORS = (McapError, struct.error, EOFError, ValueError, UnicodeDecodeError, OverflowError)
_CHUNK_ERRORS = (*_RECORD_ERRORS, zstandard.ZstdError, RuntimeError, MemoryError)


_LOOKING = threading.local()   # .keys: (file, topic, log time) of this thread's RecordingReader._look_up scans


class RecordingReader:
    """A scan of an MCAP file that survives a killed writer and damage, and says what it could not read.

    Records are framed here (opcode, length) and parsed by the mcap library one by one, so one bad record
    costs only itself: a chunk whose CRC does not match its bytes is skipped and reported; where the framing
    itself is broken the scan looks for the next chunk that parses with a valid CRC and goes on from there.
    After iterating: `finished` (the footer was reached), `error` (why the scan stopped early: a file cut
    short by a killed writer), `corrupt` (one line per damaged stretch, "corrupt at byte N: ..."), `metadata`
    (name, dict) in file order, `channels` and `schemas` by id, `after_footer` ((offset, bytes) of what follows
    the first footer: another recording appended, which is not read; None if nothing). A file that does not
    start with the MCAP magic raises NotARecording."""

    def __init__(self, path: str):
        self.path = path
        self.finished = False
        self.error = ""
        self.corrupt: list[str] = []
        self.warnings: list[str] = []   # what was read otherwise than asked, though nothing was lost
        self.after_footer: tuple[int, int] | None = None
        self.metadata: list[tuple[str, dict]] = []
        self.channels: dict[int, Channel] = {}
        self.schemas: dict[int, Schema] = {}
        # Large payloads read lately, by (topic, log_time): where spliced records find their arrays.
        self._recent: OrderedDict[tuple[str, int], list[bytes]] = OrderedDict()
        self._recent_bytes = 0
        self._looked_up: dict[tuple[str, int], list[bytes]] = {}

    def _open(self):
        f = open(self.path, "rb")
        size = os.path.getsize(self.path)
        head = f.read(len(MCAP_MAGIC))
        if size < len(MCAP_MAGIC) or head != MCAP_MAGIC:
            f.close()
            if head[:5] == MCAP_MAGIC[:5] and head[6:] == MCAP_MAGIC[6:]:   # the sixth byte: the format's major version
                raise NotARecording(f"{self.path} is an MCAP file of major version {head[5:6].decode(errors='replace')}"
                                    f", which this reader (of version {MCAP_MAGIC[5:6].decode()}) cannot read")
            raise NotARecording(f"{self.path} is not an MCAP recording (it does not begin with the MCAP magic "
                                f"bytes; {size} bytes)")
        return f, (mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) if size else b"")

    def check(self) -> None:
        """NotARecording unless the file begins with the MCAP magic: a tool refuses it before writing anything."""
        f, data = self._open()
        if not isinstance(data, bytes):
            data.close()
        f.close()

    @property
    def appended(self) -> str:
        """What follows the footer, in words ("" if nothing): known once the scan has reached the footer."""
        if self.after_footer is None:
            return ""
        start, size = self.after_footer
        return f"{size} bytes after the footer at byte {start} (another recording appended?)"

    @staticmethod
    def _parse(data, pos: int, size: int):
        """(record, end) of the record framed at pos; ValueError when it is not a valid record there."""
        if pos + _RECORD_HEAD.size > size:
            raise EOFError("record header cut short")
        opcode, length = _RECORD_HEAD.unpack_from(data, pos)
        end = pos + _RECORD_HEAD.size + length
        if not 0 < opcode <= _MAX_OPCODE:
            raise ValueError(f"no record begins here (opcode {opcode:#x})")
        if end > size:
            raise EOFError(f"a record of {length} bytes runs past the end of the file")
        reader = StreamReader(io.BytesIO(data[pos:end]), skip_magic=True, emit_chunks=True)
        try:
            record = next(reader.records, None)
        except OverflowError:   # a flipped bit in one of its lengths: "cannot fit 'int' into an index-sized integer"
            raise ValueError("unreadable record (a length in it is larger than any file)") from None
        except _RECORD_ERRORS as exc:
            raise ValueError(f"unreadable record ({type(exc).__name__}: {exc})") from None
        return record, end

    def _chunk_records(self, chunk: Chunk, pos: int) -> list:
        try:
            return breakup_chunk(chunk, validate_crc=True)
        except CRCValidationError:
            self.corrupt.append(f"corrupt at byte {pos}: a chunk of {len(chunk.data)} bytes fails its CRC "
                                "(its messages are skipped)")
        except (zstandard.ZstdError, RuntimeError) as exc:
            self.corrupt.append(f"corrupt at byte {pos}: a {chunk.compression} chunk of {len(chunk.data)} bytes "
                                f"does not decompress ({exc}; its messages are skipped)")
        except _SIZE_ERRORS:   # a flipped bit in a size field: "Python int too large" ended replay and info
            self.corrupt.append(f"corrupt at byte {pos}: a {chunk.compression} chunk of {len(chunk.data)} bytes "
                                "declares a size no memory holds (its messages are skipped)")
        except _CHUNK_ERRORS as exc:
            self.corrupt.append(f"corrupt at byte {pos}: a chunk's records do not parse ({type(exc).__name__})")
        return []

    def _resync(self, data, pos: int, size: int) -> int | None:
        """The offset of the next chunk after pos that parses and passes its CRC, or None."""
        at = pos
        while True:
            at = data.find(bytes([_CHUNK_OPCODE]), at + 1)
            if at < 0:
                return None
            try:
                record, _end = self._parse(data, at, size)
            except (ValueError, EOFError):
                continue
            if isinstance(record, Chunk):
                try:
                    breakup_chunk(record, validate_crc=True)
                    return at
                except _CHUNK_ERRORS:
                    continue

    def records(self) -> Iterator:
        """Every Schema, Channel, Message and Metadata record (and the Footer), in file order."""
        f, data = self._open()
        size = len(data)
        pos = len(MCAP_MAGIC)
        try:
            while pos < size:
                try:
                    record, end = self._parse(data, pos, size)
                except EOFError as exc:  # the tail a killed writer left half written; everything before is intact
                    self.error = f"cut short at byte {pos} of {size} ({exc})"
                    return
                except ValueError as exc:
                    found = self._resync(data, pos, size)
                    if found is None:
                        self.error = f"unreadable from byte {pos} of {size} ({exc})"
                        if pos + _RECORD_HEAD.size + 64 < size:  # more than a torn tail: damage
                            self.corrupt.append(f"corrupt at byte {pos}: {exc}; nothing readable after it")
                        return
                    self.corrupt.append(f"corrupt at byte {pos}: {exc}; {found - pos} bytes skipped to the "
                                        f"next intact chunk")
                    pos = found
                    continue
                inner = self._chunk_records(record, pos) if isinstance(record, Chunk) else [record]
                pos = end
                for rec in inner:
                    if isinstance(rec, Schema):
                        self.schemas[rec.id] = rec
                    elif isinstance(rec, Channel):
                        self.channels[rec.id] = rec
                    elif isinstance(rec, Metadata):
                        self.metadata.append((rec.name, dict(rec.metadata)))
                    elif isinstance(rec, Footer):
                        self.finished = True
                        self._note_after_footer(data, pos, size)
                    if isinstance(rec, (Schema, Channel, McapMessage, Metadata, Footer)):
                        yield rec
                if self.finished:
                    return
        finally:
            if not isinstance(data, bytes):
                data.close()
            f.close()

    def _note_after_footer(self, data, footer_end: int, size: int) -> None:
        """An MCAP ends with its footer and the magic: anything after them is another file's (`cat a b > c`).
        A closing magic cut short (a copy that lost its last bytes) is no such thing: every record is there, and
        it is said in `warnings` (it was called "7 bytes after the footer (another recording appended?)")."""
        end = footer_end
        tail = bytes(data[end:end + len(MCAP_MAGIC)])
        if tail == MCAP_MAGIC:
            end += len(MCAP_MAGIC)
        elif end + len(tail) == size and MCAP_MAGIC.startswith(tail):
            self.warnings.append(f"its closing magic is cut short ({len(tail)} of {len(MCAP_MAGIC)} bytes): every "
                                 "record is there")
            return
        if end < size:
            self.after_footer = (end, size - end)

    def messages(self, topics: list[str] | None = None) -> Iterator[Record]:
        """Messages in log order (the recorder stamps and enqueues under one lock, so file order is log order).
        With `topics`, a finished file is read through its chunk index: chunks holding none of them (a camera
        frame each, typically) are skipped instead of read; an index that disagrees with the file is not used
        (a linear scan, said in `warnings`)."""
        wanted = RecordedTopicFilter(topics)
        if topics is not None:
            summary = self._summary()
            if summary is not None:
                yield from self._indexed(summary, wanted)
                return
        for rec in self.records():
            if isinstance(rec, McapMessage):
                ch = self.channels.get(rec.channel_id)
                if ch is None:
                    continue
                if not wanted(ch.topic):
                    if len(rec.data) >= stored_once.MIN_BYTES:   # a later record may take arrays from it
                        self.payload(ch, rec)
                    continue
                record = self._record(ch, rec)
                if record is not None:
                    yield record

    def _record(self, ch: Channel, rec: McapMessage) -> Record | None:
        payload = self.payload(ch, rec)
        if payload is None:
            return None
        schema = self.schemas.get(ch.schema_id)
        encoding = ch.message_encoding or MESSAGE_ENCODING
        return Record(ch.topic, rec.log_time, rec.publish_time, rec.sequence, payload, schema.name if schema else "",
                      rec.channel_id, MESSAGE_ENCODING if encoding == stored_once.SPLICED_ENCODING else encoding)

    # ----------------------------------------------------------------------- arrays stored once
    def payload(self, ch: Channel, rec: McapMessage) -> bytes | None:
        """The message's payload as it was received: a spliced record gets its arrays back (stored_once.py).
        None, with a line in `corrupt`, when they cannot be found."""
        data = rec.data
        if ch.message_encoding == stored_once.SPLICED_ENCODING:
            try:
                data = stored_once.restore(rec.data, self._sources)
            except stored_once.Unresolved as exc:
                self.corrupt.append(f"corrupt: the message on {ch.topic} at log time {rec.log_time} cannot be "
                                    f"restored: {exc}; it is skipped")
                return None
        if len(data) >= stored_once.MIN_BYTES:
            key = (ch.topic, rec.log_time)
            self._recent.setdefault(key, []).append(data)
            self._recent.move_to_end(key)
            self._recent_bytes += len(data)
            while self._recent_bytes > RECENT_BYTES and len(self._recent) > 1:
                self._recent_bytes -= sum(len(p) for p in self._recent.popitem(last=False)[1])
        return data

    def _sources(self, topic: str, log_time: int) -> list[bytes]:
        """The payloads on `topic` at `log_time`: read lately, else looked up in the file."""
        key = (topic, log_time)
        if key in self._recent:
            return self._recent[key]
        if key not in self._looked_up:
            self._looked_up[key] = self._look_up(topic, log_time)
        return self._looked_up[key]

    def _look_up(self, topic: str, log_time: int) -> list[bytes]:
        """A message far back, or on a topic an indexed read skipped: through the chunk index of a finished
        file, else (a file cut short) by a scan from the start. A scan meets the messages that refer back too,
        and restoring one of those would look the same source up again: a lookup already under way for that
        source finds nothing (its message cannot be restored), rather than recursing for ever."""
        summary = self._summary()
        other = RecordingReader(self.path)
        if summary is None:
            key, under_way = (os.path.realpath(self.path), topic, log_time), _LOOKING.__dict__.setdefault("keys", set())
            if key in under_way:
                return []
            under_way.add(key)
            try:
                return [r.payload for r in other.messages() if r.topic == topic and r.log_time == log_time]
            finally:
                under_way.discard(key)
        other.channels, other.schemas = dict(summary.channels), dict(summary.schemas)
        ids = {cid for cid, c in summary.channels.items() if c.topic == topic}
        found = []
        f, data = self._open()
        try:
            for index in summary.chunk_indexes:
                if not (ids & set(index.message_index_offsets)
                        and index.message_start_time <= log_time <= index.message_end_time):
                    continue
                try:
                    chunk, _end = self._parse(data, index.chunk_start_offset, len(data))
                except (ValueError, EOFError):
                    continue
                for rec in other._chunk_records(chunk, index.chunk_start_offset) if isinstance(chunk, Chunk) else []:
                    if isinstance(rec, McapMessage) and rec.channel_id in ids and rec.log_time == log_time:
                        payload = other.payload(other.channels[rec.channel_id], rec)
                        if payload is not None:
                            found.append(payload)
        finally:
            if not isinstance(data, bytes):
                data.close()
            f.close()
        return found

    def _summary(self):
        """The summary section of a finished, chunked file; None for anything else (then: a linear scan).
        Read once per reader: every look-up of a stored-once array consults it."""
        if not hasattr(self, "_summary_read"):
            try:
                with open(self.path, "rb") as f:
                    summary = make_reader(f).get_summary()
                if summary is not None and summary.chunk_indexes and not self._index_agrees(summary):
                    summary = None
            except (McapError, struct.error, EOFError, ValueError, OSError):
                summary = None
            self._summary_read = summary if summary is not None and summary.chunk_indexes else None
        return self._summary_read

    def _index_agrees(self, summary) -> bool:
        """Whether a chunk record of the indexed length begins at every offset the chunk index gives. A summary
        whose offsets are wrong (its CRC may be 0: the spec allows a writer to leave it out) made every indexed
        read report good chunks as unreadable; such a file is read by a linear scan instead, said in
        `warnings`. Only the record heads are read here: a chunk's own damage is found when it is read."""
        f, data = self._open()
        try:
            for index in summary.chunk_indexes:
                pos = index.chunk_start_offset
                if pos + _RECORD_HEAD.size > len(data):
                    head = None
                else:
                    head = _RECORD_HEAD.unpack_from(data, pos)
                if head is None or head[0] != _CHUNK_OPCODE or _RECORD_HEAD.size + head[1] != index.chunk_length:
                    self.warnings.append(f"the summary's chunk index disagrees with the file (no chunk of "
                                         f"{index.chunk_length} bytes at byte {pos}): read by a linear scan")
                    return False
            return True
        finally:
            if not isinstance(data, bytes):
                data.close()
            f.close()

    def _indexed(self, summary, wanted) -> Iterator[Record]:
        """Only the chunks the index says hold a wanted channel, each parsed and CRC-checked here."""
        self.finished = True
        self.channels, self.schemas = dict(summary.channels), dict(summary.schemas)
        ids = {cid for cid, c in summary.channels.items() if wanted(c.topic)}
        if not ids:
            return
        f, data = self._open()
        try:
            for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
                if not ids & set(index.message_index_offsets):
                    continue
                pos = index.chunk_start_offset
                try:
                    chunk, _end = self._parse(data, pos, len(data))
                except (ValueError, EOFError) as exc:
                    self.corrupt.append(f"corrupt at byte {pos}: the indexed chunk is unreadable ({exc})")
                    continue
                for rec in self._chunk_records(chunk, pos) if isinstance(chunk, Chunk) else []:
                    if isinstance(rec, McapMessage) and rec.channel_id in ids:
                        record = self._record(self.channels[rec.channel_id], rec)
                        if record is not None:
                            yield record
        finally:
            if not isinstance(data, bytes):
                data.close()
            f.close()

    def last_metadata(self, name: str) -> dict:
        found = [d for n, d in self.metadata if n == name]
        return found[-1] if found else {}


def iter_messages(path: str, topics: list[str] | None = None) -> Iterator[Record]:
    """Messages of a recording (finished or truncated) in log order, optionally only those on `topics`
    (key expressions such as "camera/**")."""
    return RecordingReader(path).messages(topics)


def same_file(a: str, b: str) -> bool:
    """Whether the paths name one file (hard and symbolic links included)."""
    return os.path.exists(a) and os.path.exists(b) and os.path.samefile(a, b)


def not_a_regular_file(path: str, follow: bool = True) -> str:
    """What is at `path` when it exists but is no regular file ("a FIFO (named pipe)", "a symbolic link (to
    X)", ...), else "". follow=True describes what a symbolic link leads to (an input is read through its
    link); follow=False the link itself (an output: os.replace would put the new file where the link is,
    and opening it writes wherever it points). Opening a FIFO waits for ever for its other end, and a device
    is no file to replace, so both are refused before anything opens them."""
    try:
        st = os.lstat(path)
    except OSError:   # nothing there (or not reachable): the caller's own checks say so
        return ""
    if stat.S_ISLNK(st.st_mode):
        target = os.readlink(path)
        if not os.path.exists(path):
            return f"a dangling symbolic link (to {target})"
        if not follow:
            return f"a symbolic link (to {target})"
        st = os.stat(path)
    kinds = [(stat.S_ISREG, ""), (stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
             (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket")]
    return next((kind for test, kind in kinds if test(st.st_mode)), "no regular file")


def require_file(path: str) -> None:
    if os.path.isdir(path):
        raise IsADirectoryError(f"{path}: a folder, not a recording (an .mcap file)")  # bad input: exit 2 (apps/cli.py)
    kind = not_a_regular_file(path)
    if kind:   # a FIFO used to be "no such recording" though it was there
        raise FileNotFoundError(f"{path}: {kind}, not a regular file: give a recording (an .mcap file)")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such recording")
    if not os.access(path, os.R_OK):   # was "failed: [Errno 13] Permission denied" (exit 1), as if the tool's fault
        raise NotARecording(f"{path}: cannot be read (permission denied)")
