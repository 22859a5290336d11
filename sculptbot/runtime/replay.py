"""`sculptbot replay FILE`: republish a recording with its timing; `--check SERVICE...`: re-execute services
against it and compare what they produce with what they recorded (replay_check.py).

Playback sends the raw recorded payloads (headers included, as recorded) on the same topics under the target
robot's namespace, paced by log-time deltas divided by --rate. Runtime topics ("_heartbeat", "_live",
"_info", "_trace") are skipped unless --include-runtime: a replayed heartbeat would fake a live service.
Queries are not re-sent: only their traces are in a recording, and those are runtime topics.

A channel whose topic is no valid key expression (another tool's "/view2/arm") cannot be published: its
messages are skipped and counted, its topic named in the notes, and the rest plays.

Messages are played in file order. One logged earlier than a message before it (the file's log times go
backwards there) is sent at once and counted; --start-offset skips by log time, and --playback-duration ends a
pass at the first message logged past its window. A selection that plays nothing (a --topics filter matching
none of the recording's topics, an offset past its end, a window holding none of them, a file with no
SculptBot messages) is refused before anything is published, naming what the recording holds (contents(),
refuse_empty_selection()). A looped pass lasts at least its recording's span, and at least LOOP_MIN_PERIOD_S,
so a one-message recording does not spin.
"""
from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field

from mcap.records import Channel
from mcap.records import Message as McapMessage

import zenoh

from sculptbot.runtime import messages, stored_once
from sculptbot.runtime.bus import Bus
from sculptbot.runtime.messages import MessageError
from sculptbot.runtime.recordings import MESSAGE_ENCODING, START_METADATA, RecordingReader, TopicFilter
from sculptbot.runtime.replay_check import check

__all__ = ["PlayOptions", "PlayResult", "Contents", "contents", "refuse_empty_selection", "unmatched_patterns", "play",
           "check"]

# Bounds of the playback flags (apps/commands/replay.py checks them at the command line): past them a wait
# no longer fits a timer, and no use of replay needs them.
RATE_RANGE = (1e-3, 1e3)
MAX_START_OFFSET_S = 1e7   # about 115 days
MAX_DELAY_S = 60.0
LOOP_MIN_PERIOD_S = 0.1
BUS_ENCODINGS = (MESSAGE_ENCODING, stored_once.SPLICED_ENCODING)  # channels holding bus payloads

NOT_A_KEY = "on topics that are no valid bus key, not sent"   # a PlayResult.skipped reason; the topics: .unsendable
_BUS_KEYS: dict[str, bool] = {}   # is_bus_key's answers, by topic


def is_bus_key(topic: str) -> bool:
    """Whether `topic` can be published as it is: a concrete key expression (another tool's MCAP may name a
    topic "/view2/arm", and the bus refused "sculptbot/ROBOT//view2/arm" midway through a replay)."""
    ok = _BUS_KEYS.get(topic)
    if ok is None:
        try:
            zenoh.KeyExpr(topic)
            ok = "*" not in topic   # a pattern names no one key: it came over no bus as a message's key
        except Exception:   # zenoh's ZError, which it does not export under one name
            ok = False
        _BUS_KEYS[topic] = ok
    return ok


def is_sculptbot_message(payload: bytes) -> bool:
    """Whether the payload is a message of a type this SculptBot knows (only its envelope is read)."""
    return unknown_type(payload) == ""


def unknown_type(payload: bytes) -> str | None:
    """What this SculptBot lacks to decode the payload (only its envelope is read): "" for a type it knows,
    "sculptbot.Tick v9" for a SculptBot envelope of a schema or version it does not know (a recording made by
    another version of it), None for a payload with no SculptBot envelope at all."""
    try:
        schema, version, _header = messages.peek_schema(payload)
    except MessageError:
        return None
    try:
        messages.lookup(schema, version)
    except (MessageError, TypeError):   # TypeError: a schema name of no hashable type
        return f"{schema} v{version}" if isinstance(schema, str) and isinstance(version, int) else None
    return ""


# --------------------------------------------------------------------------------------------- playback


@dataclass
class PlayOptions:
    """How to play a recording back (the flags of `sculptbot replay`, as `ros2 bag play` has them)."""
    rate: float = 1.0                     # speed factor
    topics: list[str] | None = None       # key expressions to play; None: all
    start_offset_s: float = 0.0           # start this far into the recording
    loop: bool = False                    # play again from the start when done
    include_runtime: bool = False         # also the runtime topics (_heartbeat, _info, _trace, ...)
    duration_s: float | None = None       # play only this many seconds of the recording from the offset; None: all

    def __post_init__(self):
        low, high = RATE_RANGE
        if not (math.isfinite(self.rate) and low <= self.rate <= high):
            raise ValueError(f"--rate must be a number from {low:g} to {high:g}, got {self.rate}")
        if not (math.isfinite(self.start_offset_s) and 0 <= self.start_offset_s <= MAX_START_OFFSET_S):
            raise ValueError(f"--start-offset must be from 0 to {MAX_START_OFFSET_S:g} s, got {self.start_offset_s}")
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError(f"--playback-duration must be more than 0 s (and finite), got {self.duration_s}")

    def end_ns(self, start_ns: int) -> int | None:
        """The latest log time played, for a pass starting at `start_ns` (--playback-duration), or None."""
        return None if self.duration_s is None else start_ns + int(self.duration_s * 1e9)


@dataclass
class Contents:
    """What a recording holds, by channel kind: read before playing, so a selection of nothing is refused
    before connecting, with the recording's topics and duration in the message."""
    path: str
    first_ns: int | None = None  # log time of the file's first message (--start-offset counts from it)
    end_ns: int | None = None  # the latest log time
    last_ns: dict[str, int] = field(default_factory=dict)  # bus topic -> its latest log time
    earliest_ns: dict[str, int] = field(default_factory=dict)  # bus topic -> its earliest log time
    foreign: dict[str, str] = field(default_factory=dict)  # topic -> encoding, for channels of no bus payload
    robot: str = ""  # the namespace it was recorded on (its start metadata), "" if not said
    damaged: list[str] = field(default_factory=list)  # RecordingReader.corrupt: playback reports these itself
    unfinished: str = ""  # why the file ends before its footer (RecordingReader.error), or ""

    @property
    def duration_s(self) -> float:
        return 0.0 if self.first_ns is None else (self.end_ns - self.first_ns) / 1e9

    def topics(self) -> str:
        """Its topics in a line: the runtime ones (a heartbeat per instance) only counted."""
        named = sorted(t for t in self.last_ns if not t.startswith("_"))
        # The viewable copies (record --viewable: 21 of them) counted, not named: they made the line 1300 long.
        viewable = [t for t in self.foreign if t.startswith("/view/")]
        named += [f"{t} ({e})" for t, e in sorted(self.foreign.items()) if t not in viewable]
        if viewable:
            named.append(f"{len(viewable)} topics of viewable copies (/view/...: not bus messages)")
        runtime = sum(t.startswith("_") for t in self.last_ns)
        if runtime:
            named.append(f"{runtime} runtime topics")
        return ", ".join(named) or "none"

    def summary(self) -> str:
        return f"it holds {self.topics()}, over {self.duration_s:.3f} s"


def contents(path: str) -> Contents:
    """One scan of the file's records (no payload is restored): its topics, log times and robot."""
    found = Contents(path)
    reader = RecordingReader(path)
    channels: dict[int, Channel] = {}
    for rec in reader.records():
        if isinstance(rec, Channel):
            channels[rec.id] = rec
        elif isinstance(rec, McapMessage) and rec.channel_id in channels:
            ch = channels[rec.channel_id]
            if found.first_ns is None:
                found.first_ns = rec.log_time
            found.end_ns = max(found.end_ns or rec.log_time, rec.log_time)
            if (ch.message_encoding or MESSAGE_ENCODING) in BUS_ENCODINGS:
                found.last_ns[ch.topic] = max(found.last_ns.get(ch.topic, rec.log_time), rec.log_time)
                found.earliest_ns[ch.topic] = min(found.earliest_ns.get(ch.topic, rec.log_time), rec.log_time)
            else:
                found.foreign[ch.topic] = ch.message_encoding
    found.robot = str(reader.last_metadata(START_METADATA).get("robot", ""))
    found.damaged = list(reader.corrupt)
    found.unfinished = "" if reader.finished else (reader.error or "no footer")
    return found


def refuse_empty_selection(held: Contents, options: PlayOptions) -> None:
    """ValueError, naming what the recording holds, when these options would play none of its messages."""
    if not held.last_ns and held.damaged:
        return  # what it held is in damaged stretches: playback reports them (exit 1), not a bad selection
    if not held.last_ns:   # a file cut short before its first message held "none" without saying why
        ends = f"; it ends early: {held.unfinished}" if held.unfinished else ""
        raise ValueError(f"{held.path} holds no SculptBot bus messages, nothing to replay ({held.summary()}){ends}")
    if not any(is_bus_key(t) for t in held.last_ns):
        raise ValueError(f"{held.path}: none of its topics is a valid bus key, nothing to replay ({held.summary()})")
    wanted = TopicFilter(options.topics)
    selected = [t for t in held.last_ns if wanted(t) and is_bus_key(t)
                and (options.include_runtime or not t.startswith("_"))]
    if not selected:
        given = f"--topics {' '.join(options.topics or [])}"
        if any(wanted(t) for t in held.last_ns):
            raise ValueError(f"{given} matches only runtime topics of the recording, which --include-runtime plays")
        hint = ""
        if any(p.startswith("sculptbot/") for p in options.topics or []):
            hint = "; topics are relative to the robot namespace (demo/t, not sculptbot/ROBOT/demo/t)"
        raise ValueError(f"{given} matches none of the recording's topics ({held.summary()}){hint}")
    offset_ns = int(options.start_offset_s * 1e9)
    if all(held.last_ns[t] < held.first_ns + offset_ns for t in selected):
        raise ValueError(f"--start-offset {options.start_offset_s:g} s is past the last message selected "
                         f"({held.summary()})")
    end_ns = options.end_ns(held.first_ns + offset_ns)
    if end_ns is not None and all(held.earliest_ns[t] > end_ns or held.last_ns[t] < held.first_ns + offset_ns
                                  for t in selected):
        raise ValueError(f"--playback-duration {options.duration_s:g} s from {options.start_offset_s:g} s into the "
                         f"recording holds none of the messages selected ({held.summary()})")


def unmatched_patterns(held: Contents, options: PlayOptions) -> list[str]:
    """The --topics patterns that match none of the recording's bus topics, when others do (the selection is
    refused when none does): `--topics arm/** _trace/fusion/calibration` of a recording made with no viewer
    running played the arm without a word about the camera poses it lacks."""
    return [p for p in options.topics or [] if not any(map(TopicFilter([p]), held.last_ns))]


@dataclass
class PlayResult:
    sent: int = 0
    damaged: list[str] = field(default_factory=list)  # RecordingReader.corrupt: stretches skipped
    unfinished: str = ""  # why the file ends before its footer (a recorder killed mid-write), or ""
    # Counted on the first pass: why messages were not sent, and what was sent though not quite as recorded.
    skipped: dict[str, int] = field(default_factory=dict)
    undecodable: int = 0  # payloads that are no SculptBot message (sent as recorded: they came over the bus)
    unknown: dict[str, int] = field(default_factory=dict)  # "schema vN" -> count, of types this SculptBot lacks
    out_of_order: int = 0  # logged earlier than a message before them: sent at once, in file order
    unsendable: list[str] = field(default_factory=list)  # the topics skipped as NOT_A_KEY, in file order

    def notes(self) -> list[str]:
        """One line on what was skipped or sent out of its timing, and one if the file ends early."""
        parts = [f"{n} {why}" for why, n in self.skipped.items() if why != NOT_A_KEY]
        if self.unsendable:
            named = ", ".join(self.unsendable[:5]) + (f" and {len(self.unsendable) - 5} more"
                                                     if len(self.unsendable) > 5 else "")
            parts.append(f"{self.skipped.get(NOT_A_KEY, 0)} on topics that are no valid bus key ({named}), not sent")
        if self.undecodable:
            parts.append(f"{self.undecodable} payloads that are no SculptBot message were sent as recorded")
        if self.unknown:   # they are SculptBot's, of another version: "no SculptBot message" said the wrong thing
            named = ", ".join(f"{t} ({n})" for t, n in sorted(self.unknown.items()))
            parts.append(f"{sum(self.unknown.values())} messages of types this SculptBot does not know ({named}: "
                         "recorded by another version of it?) were sent as recorded")
        if self.out_of_order:
            parts.append(f"{self.out_of_order} logged earlier than a message before them were sent at once, "
                         "in file order")
        lines = [f"note: {'; '.join(parts)}"] if parts else []
        if self.unfinished:
            lines.append(f"warning: the recording ends early ({self.unfinished}): played what it holds; "
                         "`sculptbot recordings recover` finishes the file")
        return lines


def _skip_reason(rec, wanted: TopicFilter, options: PlayOptions, start_ns: int) -> str:
    """Why a recorded message is not played, or ""."""
    if rec.encoding != MESSAGE_ENCODING:  # viewable copies (record --viewable), foreign channels
        return f"on channels of another encoding than {MESSAGE_ENCODING} (not bus messages)"
    if not is_bus_key(rec.topic):
        return NOT_A_KEY
    if rec.topic.startswith("_") and not options.include_runtime:
        return "on runtime topics (--include-runtime plays them)"
    if not wanted(rec.topic):
        return "outside --topics"
    if options.start_offset_s and rec.log_time < start_ns:
        return "before --start-offset"
    return ""


def play(bus: Bus, path: str, options: PlayOptions | None = None, stop: threading.Event | None = None) -> PlayResult:
    """Publish the recording's messages on `bus`, paced by their log times; damaged stretches of the file
    are skipped and described in the result."""
    options = options or PlayOptions()
    result = PlayResult()
    stop = stop or threading.Event()
    wanted = TopicFilter(options.topics)
    pubs: dict = {}
    first_pass = True
    while not stop.is_set():
        origin = start_ns = end_ns = wall0 = latest = None
        ended = False   # at --playback-duration's end, before the file's: the rest was not read
        reader = RecordingReader(path)
        for rec in reader.messages():
            if origin is None:  # the offset counts from the recording's first message, whatever its topic
                origin = start_ns = rec.log_time + int(options.start_offset_s * 1e9)
                end_ns = options.end_ns(start_ns)
            if end_ns is not None and rec.log_time > end_ns:   # a recorder writes in log order: the rest is later
                ended = True
                break
            why = _skip_reason(rec, wanted, options, start_ns)
            if why:
                if first_pass:
                    result.skipped[why] = result.skipped.get(why, 0) + 1
                    if why == NOT_A_KEY and rec.topic not in result.unsendable:
                        result.unsendable.append(rec.topic)
                continue
            if wall0 is None:
                wall0 = time.monotonic()
            if first_pass:
                unknown = unknown_type(rec.payload)   # a channel's schema alone may be another tool's
                if unknown is None:
                    result.undecodable += 1
                elif unknown:
                    result.unknown[unknown] = result.unknown.get(unknown, 0) + 1
                result.out_of_order += latest is not None and rec.log_time < latest
            latest = rec.log_time if latest is None else max(latest, rec.log_time)
            delay = wall0 + (rec.log_time - origin) / 1e9 / options.rate - time.monotonic()
            if delay > 0 and stop.wait(delay):
                return result
            pub = pubs.get(rec.topic) or pubs.setdefault(rec.topic, bus.publisher(rec.topic))
            pub.put_raw(rec.payload)
            result.sent += 1
        if first_pass:
            result.damaged.extend(reader.corrupt)
            result.unfinished = "" if reader.finished or ended else (reader.error or "no footer")
        first_pass = False
        if not options.loop or wall0 is None:
            break
        span_s = (latest - origin) / 1e9 / options.rate
        if stop.wait(max(0.0, wall0 + max(span_s, LOOP_MIN_PERIOD_S) - time.monotonic())):
            break
    return result
