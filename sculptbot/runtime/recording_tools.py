"""What `sculptbot recordings info|cat|recover` do with a recording (sculptbot/runtime/recordings.py reads
and writes it): a per-topic summary with sequence gaps, one line per message, and a rewrite of everything
readable into a finished file."""
from __future__ import annotations

import dataclasses
import json
import math
import os

from mcap.records import Metadata
from mcap.records import Message as McapMessage

from sculptbot.runtime import messages
from sculptbot.runtime.messages import MessageError
from sculptbot.runtime.recordings import (MESSAGE_ENCODING, PART_SUFFIX, RECOVERED_METADATA, START_METADATA,
                                          STATS_METADATA, Record, RecordingReader, RecordingWriter, same_file)


VIEW_PREFIX = "/view/"   # the viewable copies' topics (services/viewer/bridge.py)


def summarize(path: str) -> dict:
    """Per topic: schema, count, bytes, first/last log time (the earliest and latest: log times may go
    backwards in a file, and the last message's made a span of 0 s and a rate of 1.5e9 Hz); per (topic,
    source): sequence gaps."""
    reader = RecordingReader(path)
    topics: dict[str, dict] = {}
    streams: dict[tuple[str, str], dict] = {}
    for rec in reader.messages():
        t = topics.setdefault(rec.topic, {"schemas": set(), "count": 0, "bytes": 0, "undecodable": 0,
                                          "unknown": {}, "first": rec.log_time, "last": rec.log_time})
        t["count"] += 1
        t["bytes"] += len(rec.payload)
        t["first"], t["last"] = min(t["first"], rec.log_time), max(t["last"], rec.log_time)
        if rec.encoding != MESSAGE_ENCODING:  # a viewable copy (record --viewable): no bus header
            t["schemas"].add(f"{rec.schema} ({rec.encoding})")
            t["other_encoding"] = t.get("other_encoding", 0) + 1
            continue
        if not rec.schema:
            t["undecodable"] += 1
            continue
        t["schemas"].add(rec.schema)
        try:
            name, version, header = messages.peek_schema(rec.payload)
            source = header.source
        except MessageError:
            source = "?"
        else:   # a type this SculptBot lacks (a recording of a newer one) decodes nowhere here: said, counted
            try:
                messages.lookup(name, version)
            except (MessageError, TypeError):
                label = f"{name} v{version}"
                t["unknown"][label] = t["unknown"].get(label, 0) + 1
        s = streams.setdefault((rec.topic, source), {"count": 0, "last": None, "missing": 0, "gaps": [],
                                                     "repeated": 0, "out_of_order": 0})
        s["count"] += 1
        if s["last"] is not None:
            if rec.sequence > s["last"] + 1:
                s["missing"] += rec.sequence - s["last"] - 1
                s["gaps"].append((s["last"] + 1, rec.sequence - 1))
            elif rec.sequence == s["last"]:   # the same number again: a publisher restarted its count, or a copy
                s["repeated"] += 1
            elif rec.sequence < s["last"]:
                s["out_of_order"] += 1
        s["last"] = max(rec.sequence, s["last"] or 0)
    times = [v for t in topics.values() for v in (t["first"], t["last"])]
    return {"path": path, "finished": reader.finished, "error": reader.error, "corrupt": reader.corrupt,
            "warnings": reader.warnings,
            "appended": reader.appended, "recovered": reader.last_metadata(RECOVERED_METADATA), "topics": topics,
            "streams": streams, "messages": sum(t["count"] for t in topics.values()),
            "start_ns": min(times) if times else 0, "end_ns": max(times) if times else 0,
            "recording": reader.last_metadata(START_METADATA), "stats": reader.last_metadata(STATS_METADATA)}


def format_info(s: dict) -> str:
    duration = (s["end_ns"] - s["start_ns"]) / 1e9
    state = "finished" if s["finished"] else f"NOT finished ({s['error'] or 'no footer'}; `recordings recover` it)"
    by_kind = {True: 0, False: 0}   # the viewable copies, and another tool's channels (a ROS 2 bag's cdr)
    for topic, t in s["topics"].items():
        by_kind[topic.startswith(VIEW_PREFIX)] += t.get("other_encoding", 0)
    viewable, other = by_kind[True], by_kind[False]
    split = [f"{s['messages'] - viewable - other} bus messages"] if viewable or other else []
    split += [f"{viewable} viewable copies"] if viewable else []
    split += [f"{other} of other encodings"] if other else []
    split = f" ({', '.join(split)})" if split else ""
    lines = [f"file:      {s['path']} ({state})",
             f"messages:  {s['messages']} in {duration:.3f} s{split}"]
    for damage in s["corrupt"]:
        lines.append(f"DAMAGED:   {damage} (`recordings recover` keeps every intact chunk)")
    if s["appended"]:
        lines.append(f"WARNING:   {s['appended']}: not read (a recording ends at its footer)")
    for warning in s.get("warnings", ()):
        lines.append(f"warning:   {warning}")
    if s["recovered"]:
        lines.append(f"recovered: {format_recovered(s['recovered'])}")
    if s["recording"]:
        lines.append(f"robot:     {s['recording'].get('robot', '?')}  topics: {s['recording'].get('topics', '**')}")
    st = s["stats"]
    if st:
        lines.append(f"recorder:  received {st.get('received', '?')}, dropped {st.get('dropped', '?')} "
                     f"({int(st.get('dropped_bytes', 0)) / 1e6:.1f} MB), undecodable {st.get('undecodable', '?')}")
    unknown = {label: n for t in s["topics"].values() for label, n in t.get("unknown", {}).items()}
    if unknown:
        lines.append(f"WARNING:   {sum(unknown.values())} messages of types this SculptBot does not know "
                     f"({', '.join(sorted(unknown))}: recorded by another version of it?); `cat` cannot decode them, "
                     "`replay --check` refuses them")
    lines.append("")
    rows = []
    for topic in sorted(s["topics"]):
        t = s["topics"][topic]
        span = (t["last"] - t["first"]) / 1e9
        # Three figures, not one decimal: a topic published every 40 s read "0.0" Hz, as if it never was.
        hz = f"{(t['count'] - 1) / span:.3g}" if span > 0 and t["count"] > 1 else "-"
        schema = ",".join(sorted(t["schemas"])) or "(none)"
        if t["undecodable"]:
            schema += f" +{t['undecodable']} undecodable"
        if t.get("unknown"):
            schema += f" +{sum(t['unknown'].values())} of unknown type"
        rows.append((topic, schema, str(t["count"]), f"{t['bytes'] / 1e6:.3f}", hz))
    # Columns as wide as their widest entry: a long schema name (the viewable copies') pushed the rest along.
    head = ("topic", "schema", "count", "MB", "Hz")
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
    for row in [head, *rows]:
        lines.append(" ".join(c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths)))
                     .rstrip())
    gappy = {k: v for k, v in s["streams"].items() if v["missing"] or v.get("repeated") or v["out_of_order"]}
    lines.append("")
    if not gappy:
        lines.append(f"sequence gaps: none ({len(s['streams'])} (topic, source) streams)")
    else:
        lines.append("sequence gaps (per topic and publisher):")
        for (topic, source), v in sorted(gappy.items()):
            ranges = ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in v["gaps"][:10])
            more = " ..." if len(v["gaps"]) > 10 else ""
            said = [f"{v['missing']} missing of {v['count'] + v['missing']} (seq {ranges}{more})"] if v["missing"] else []
            said += [f"{v[k]} {k.replace('_', ' ')}" for k in ("repeated", "out_of_order") if v.get(k)]
            lines.append(f"  {topic} from {source}: {'; '.join(said)}")
    return "\n".join(lines)


def format_recovered(meta: dict) -> str:
    """What `recover` wrote about its source (RECOVERED_METADATA), in one line."""
    if meta.get("source_finished") == "True":
        source = "finished"
    else:
        source = f"cut short ({meta.get('stopped_at') or 'no footer'})"
    line = f"by `recordings recover` from {meta.get('from', '?')} ({source}), {meta.get('messages', '?')} messages"
    if meta.get("damaged"):
        line += f"; skipped: {meta['damaged']}"
    if meta.get("after_footer"):
        line += f"; not copied: {meta['after_footer']}"
    return line


def _summarize_value(value):
    """JSON-friendly view of a decoded field: arrays and bytes become short descriptions."""
    import numpy as np
    if hasattr(value, "dtype") and hasattr(value, "shape") and isinstance(value, np.ndarray):
        return f"<{value.dtype} {'x'.join(map(str, value.shape)) or 'scalar'}>"
    if isinstance(value, (bytes, bytearray, memoryview)):
        return f"<{len(value)} bytes>"
    if dataclasses.is_dataclass(value):
        return {f.name: _summarize_value(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): _summarize_value(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_summarize_value(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return value


def format_message(rec: Record, t0: int) -> str:
    prefix = f"{(rec.log_time - t0) / 1e9:10.6f} {rec.topic}"
    if rec.encoding != MESSAGE_ENCODING:   # a ROS 2 bag's cdr is no viewable copy of ours
        what = "a viewable copy" if rec.topic.startswith(VIEW_PREFIX) else "not a SculptBot bus message"
        return f"{prefix} ({rec.schema}, {rec.encoding}, {len(rec.payload)} bytes: {what})"
    try:
        msg = messages.decode(rec.payload)
    except MessageError as exc:
        return f"{prefix} (undecodable, {len(rec.payload)} bytes: {exc})"
    h = msg.header
    body = {f.name: _summarize_value(getattr(msg, f.name)) for f in dataclasses.fields(msg) if f.name != "header"}
    return f"{prefix} {msg.SCHEMA} src={h.source} seq={h.seq} {json.dumps(body, default=str)}"



def recover(src: str, dst: str) -> dict:
    """Rewrite everything readable in `src` (finished or cut short) into a finished, indexed file `dst`.
    Written to `dst`.part and renamed only when complete: an input that is not a recording, a failure or a
    Ctrl-C leaves `dst` as it was (and no .part)."""
    part = dst + PART_SUFFIX
    if same_file(src, dst) or same_file(src, part):
        raise ValueError(f"recover writes a new file: {dst} is the input {src}; give another output path")
    reader = RecordingReader(src)
    reader.check()
    out = None
    try:
        out = RecordingWriter(part)   # in the try: a full disk can fail its first bytes, after the .part exists
        for rec in reader.records():
            if isinstance(rec, McapMessage):
                ch = reader.channels.get(rec.channel_id)
                # A spliced record whose arrays were lost is left out (the reader says so in `corrupt`).
                payload = reader.payload(ch, rec) if ch is not None else None
                if payload is not None:
                    out.write_raw(reader.schemas.get(ch.schema_id), ch, rec, payload)
            elif isinstance(rec, Metadata):
                out.add_metadata(rec.name, rec.metadata)
        out.add_metadata(RECOVERED_METADATA, {"from": os.path.abspath(src), "messages": out.written,
                                              "source_finished": reader.finished, "stopped_at": reader.error,
                                              "damaged": "; ".join(reader.corrupt), "after_footer": reader.appended})
        out.close()
        os.replace(part, dst)
    finally:
        if out is not None:   # failed or interrupted: a partial copy must not look like a recording
            out.discard()       # (a no-op once closed)
        if os.path.exists(part):
            os.remove(part)
    return {"messages": out.written, "finished": reader.finished, "error": reader.error, "corrupt": reader.corrupt,
            "appended": reader.appended}
