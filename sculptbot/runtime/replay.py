"""`sculptbot replay FILE`: republish a recording with its timing; `--check SERVICE...`: re-execute services
against it and compare what they produce with what they recorded (replay_check.py).

Playback sends the raw recorded payloads (headers included, as recorded) on the same topics under the target
robot's namespace, paced by log-time deltas divided by --rate. Runtime topics ("_heartbeat", "_live",
"_info", "_trace") are skipped unless --include-runtime: a replayed heartbeat would fake a live service.
Queries are not re-sent: only their traces are in a recording, and those are runtime topics.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

from sculptbot.runtime.bus import Bus
from sculptbot.runtime.recordings import MESSAGE_ENCODING, RecordingReader, TopicFilter
from sculptbot.runtime.replay_check import check

__all__ = ["PlayOptions", "PlayResult", "play", "check"]

# --------------------------------------------------------------------------------------------- playback

@dataclass
class PlayOptions:
    """How to play a recording back (the flags of `sculptbot replay`, as `ros2 bag play` has them)."""
    rate: float = 1.0                     # speed factor
    topics: list[str] | None = None       # key expressions to play; None: all
    start_offset_s: float = 0.0           # start this far into the recording
    loop: bool = False                    # play again from the start when done
    include_runtime: bool = False         # also the runtime topics (_heartbeat, _info, _trace, ...)

    def __post_init__(self):
        if not self.rate > 0:
            raise ValueError(f"rate must be positive, got {self.rate}")
        if not self.start_offset_s >= 0:
            raise ValueError(f"start offset must not be negative, got {self.start_offset_s}")


@dataclass
class PlayResult:
    sent: int = 0
    damaged: list[str] = field(default_factory=list)  # RecordingReader.corrupt: stretches skipped


def play(bus: Bus, path: str, options: PlayOptions | None = None, stop: threading.Event | None = None) -> PlayResult:
    """Publish the recording's messages on `bus`, paced by their log times; damaged stretches of the file
    are skipped and described in the result."""
    o = options or PlayOptions()
    rate, topics, start_offset_s, loop, include_runtime = o.rate, o.topics, o.start_offset_s, o.loop, o.include_runtime
    result = PlayResult()
    stop = stop or threading.Event()
    wanted = TopicFilter(topics)
    pubs: dict = {}
    while not stop.is_set():
        origin = wall0 = None
        reader = RecordingReader(path)
        for rec in reader.messages():
            if origin is None:  # the offset counts from the recording's first message, whatever its topic
                origin = rec.log_time + int(start_offset_s * 1e9)
            if (rec.log_time < origin or (rec.topic.startswith("_") and not include_runtime) or not wanted(rec.topic)
                    or rec.encoding != MESSAGE_ENCODING):  # viewable copies (record --viewable) are not bus messages
                continue
            if wall0 is None:
                wall0 = time.monotonic()
            delay = wall0 + (rec.log_time - origin) / 1e9 / rate - time.monotonic()
            if delay > 0 and stop.wait(delay):
                return result
            pub = pubs.get(rec.topic) or pubs.setdefault(rec.topic, bus.publisher(rec.topic))
            pub.put_raw(rec.payload)
            result.sent += 1
        if not result.damaged:
            result.damaged.extend(reader.corrupt)
        if not loop or wall0 is None:
            break
    return result
