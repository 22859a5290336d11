"""A recording read once and indexed for `replay --check` (replay_check.py): the services' infos, messages by
topic with their headers, and query traces by queryable and by requester, all in log order.

One linear scan (recordings.RecordingReader, which CRC-checks every chunk), so a check of several services
and instances never reads the file again. It keeps the payloads of every topic except heartbeats and
liveliness, which no check needs: about the recording's size in memory, most of it camera frames, which a
fusion check feeds anyway.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from sculptbot.runtime.bus import HEARTBEAT, INFO, LIVE, TRACE
from sculptbot.runtime.messages import Header, MessageError, decode, peek_schema
from sculptbot.runtime.recordings import MESSAGE_ENCODING, START_METADATA, STATS_METADATA, RecordingReader
from sculptbot.runtime.schemas import QueryTrace, ServiceInfo

NOT_INDEXED = (f"{HEARTBEAT}/", f"{LIVE}/")


@dataclass
class Entry:
    """One recorded message: `order` is its place in the file (log order); `header` None when the payload is
    not a SculptBot message (a service refused it live and noted no event)."""
    order: int
    topic: str
    log_time: int
    sequence: int
    payload: bytes
    header: Header | None


@dataclass
class Traced:
    """One query trace (request, reply or error, as the queryable's side saw it)."""
    order: int
    log_time: int
    trace: QueryTrace


@dataclass
class RecordingIndex:
    path: str
    count: int = 0
    corrupt: list[str] = field(default_factory=list)
    start_ns: int = 0  # when recording started (the recorder's start metadata)
    dropped: int = 0  # messages the recorder dropped
    unfinished: str = ""  # why the file ends before its footer (a recorder killed mid-write), or ""
    infos: dict[str, list[tuple[int, ServiceInfo]]] = field(default_factory=dict)  # service -> instances
    # service -> why its _info/SERVICE message does not decode here (a newer ServiceInfo version, a bad body):
    # a check then says so instead of "no ServiceInfo"
    unreadable_infos: dict[str, str] = field(default_factory=dict)
    topics: dict[str, list[Entry]] = field(default_factory=dict)
    traces_on: dict[str, list[Traced]] = field(default_factory=dict)  # by queryable topic (trace.key)
    traces_by: dict[str, list[Traced]] = field(default_factory=dict)  # by requesting instance

    @classmethod
    def read(cls, path: str) -> "RecordingIndex":
        index = cls(path)
        reader = RecordingReader(path)
        for order, rec in enumerate(reader.messages()):
            index.count += 1
            if rec.topic.startswith(NOT_INDEXED) or rec.encoding != MESSAGE_ENCODING:  # viewable copies too
                continue
            if rec.topic.startswith(f"{INFO}/"):
                index._add_info(rec.topic, rec.log_time, rec.payload)
            elif rec.topic.startswith(f"{TRACE}/"):
                index._add_trace(order, rec.log_time, rec.payload)
            else:
                try:
                    header = peek_schema(rec.payload)[2]
                except MessageError:
                    header = None
                index.topics.setdefault(rec.topic, []).append(
                    Entry(order, rec.topic, rec.log_time, rec.sequence, rec.payload, header))
        index.corrupt = list(reader.corrupt)
        index.unfinished = "" if reader.finished else (reader.error or "no footer")
        index.start_ns = int(reader.last_metadata(START_METADATA).get("start_ns", 0))
        index.dropped = int(reader.last_metadata(STATS_METADATA).get("dropped", 0))
        return index

    def _add_info(self, topic: str, log_time: int, payload: bytes) -> None:
        try:
            info = decode(payload, expect=ServiceInfo)
        except MessageError as exc:
            self.unreadable_infos.setdefault(topic[len(INFO) + 1:], str(exc))
            return
        entries = self.infos.setdefault(info.service, [])
        if all(i.instance != info.instance for _, i in entries):
            entries.append((log_time, info))

    def _add_trace(self, order: int, log_time: int, payload: bytes) -> None:
        try:
            trace = decode(payload, expect=QueryTrace)
        except MessageError:
            return
        item = Traced(order, log_time, trace)
        self.traces_on.setdefault(trace.key, []).append(item)
        self.traces_by.setdefault(trace.request_source, []).append(item)

    def messages(self, topic: str) -> list[Entry]:
        return self.topics.get(topic, [])
