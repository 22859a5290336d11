"""Bridge output (bridge.py) as MCAP records: Foxglove messages as protobuf with their schemas, plot values as
JSON. Used by `record --viewable` (beside the exact msgpack channels, in the same file) and by
`recordings export --foxglove` (a file of its own); both go through RecordingWriter.write_foreign
(sculptbot/runtime/recordings.py), so a recording stays one MCAP that this project, Foxglove and Rerun read.
"""
from __future__ import annotations

import json
import math

JSON_SCHEMA = json.dumps({"type": "object"}).encode()


def json_schema(topic: str) -> tuple[str, str, bytes]:
    """The schema (name, encoding, data) of a bridge topic that carries JSON (a plot's dict)."""
    return "sculptbot.viewer" + topic.replace("/", "."), "jsonschema", JSON_SCHEMA


def json_safe(value):
    """value with every NaN and infinity replaced by None: JSON has neither (json.dumps would write NaN,
    which no JSON reader, Foxglove's included, accepts), and a plot shows a gap for null."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if hasattr(value, "tolist"):  # a numpy scalar or array
        return json_safe(value.tolist())
    return value


def encoded(topic: str, msg) -> tuple[tuple[str, str, bytes], str, bytes]:
    """(schema (name, encoding, data), message encoding, bytes) of one bridge message."""
    if isinstance(msg, dict):
        data = json.dumps(json_safe(msg), sort_keys=True, allow_nan=False, default=str).encode()
        return json_schema(topic), "json", data
    schema = type(msg).get_schema()
    return (schema.name, schema.encoding, schema.data), "protobuf", msg.encode()


class FailureCount(int):
    """How many messages could not be converted whole, and why the first could not ("" when none failed): an int,
    so the counts of sculptbot/apps/viewable.py and the recorder's stats stay plain numbers."""

    def __new__(cls, count: int = 0, first: str = ""):
        self = super().__new__(cls, count)
        self.first = first
        return self


class ViewableRecords:
    """Feeds recorded bus messages through a Bridge into viewable records: the recorder's `derive` hook
    (sculptbot/runtime/recorder.py) and the exporter use it."""

    def __init__(self):
        from services.viewer.bridge import Bridge
        self.bridge = Bridge()
        self.failed = FailureCount()

    def __call__(self, topic: str, payload: bytes, log_time: int) -> list[tuple]:
        """[(topic, schema, message_encoding, data, log_time)] for one recorded payload."""
        from sculptbot.runtime.messages import MessageError, decode
        if not self.bridge.wants(topic):
            return []
        try:
            msg = decode(payload)
        except MessageError:
            return []  # not one of ours (or damaged): the exact channel has it as it came
        try:
            before = sum(self.bridge.dropped.values())
            records = [(t, *encoded(t, m), log_time) for t, m in self.bridge.convert(topic, msg)]
            if sum(self.bridge.dropped.values()) > before:   # bad input: left out, whole or in part
                self._failed(f"{type(msg).__name__} on {topic}: {self.bridge.last_problem}")
            return records
        except ImportError:
            raise  # the SDK is missing (bridge.SdkMissing): no per-message failure, the caller reports it
        except Exception as exc:  # a viewer problem never costs a recorded message
            self._failed(f"{type(msg).__name__} on {topic}: {type(exc).__name__}: {exc}")
            return []

    def _failed(self, why: str) -> None:
        self.failed = FailureCount(self.failed + 1, self.failed.first or why)
