"""`sculptbot replay FILE`: republish a recording with its timing; `--check SERVICE...`: re-execute services
against it and compare what they produce with what they recorded.

Playback sends the raw recorded payloads (headers included, as recorded) on the same topics under the target
robot's namespace, paced by log-time deltas divided by --rate. Runtime topics ("_heartbeat", "_live",
"_info", "_trace") are skipped unless --include-runtime: a replayed heartbeat would fake a live service.
Queries are not re-sent: only their traces are in a recording, and those are runtime topics.
"""
from __future__ import annotations

import signal
import sys
import threading
import time

import msgpack

from sculptbot.bus import INFO, TRACE, Bus, QueryError, add_bus_args, config_from_args
from sculptbot.messages import MessageError, decode, encode_body
from sculptbot.recordings import (START_METADATA, STATS_METADATA, RecordingReader, TopicFilter, iter_messages,
                                  peek_header, require_file)
from sculptbot.schemas import ErrorReply, QueryTrace, ServiceInfo
from sculptbot.service import Runner, load_service_class

END_MARGIN_S = 1.0  # an input this close to the end of the recording may have had its outputs cut off
# A subscriber that has just connected can miss a publisher's first messages (zenoh declarations propagate
# asynchronously), and the service and the recorder connect at different moments. When the strict comparison
# fails at its very first comparison, the start is aligned: either the service missed up to ALIGN_MAX leading
# recorded inputs (they are skipped), or the recorder missed some the service handled (comparison starts at the
# first recorded input, skipping recorded outputs and outgoing queries logged before it: they answer inputs
# that are not in the recording, so nothing can check them).
# An alignment is chosen on the leading stretch alone: the first one (in that order) under which the first
# comparison matches. Its verdict is final: from the aligned start on, every recorded output, reply and
# outgoing request must match. (Taking whichever alignment passed would let one that skips more hide a
# divergence in the leading stretch.) When no alignment matches even the first comparison, that is a
# divergence at the start.
ALIGN_MAX = 20  # 1 s of a 20 Hz stream: declarations take milliseconds, or more on a loaded host


# --------------------------------------------------------------------------------------------- playback

def play(bus: Bus, path: str, rate: float = 1.0, topics: list[str] | None = None, start_offset_s: float = 0.0,
         loop: bool = False, include_runtime: bool = False, stop: threading.Event | None = None) -> int:
    """Publish the recording's messages on `bus`; returns how many were sent."""
    if rate <= 0:
        raise ValueError("rate must be positive")
    stop = stop or threading.Event()
    wanted = TopicFilter(topics)
    pubs: dict = {}
    sent = 0
    while not stop.is_set():
        origin = wall0 = None
        for rec in iter_messages(path):
            if origin is None:  # the offset counts from the recording's first message, whatever its topic
                origin = rec.log_time + int(start_offset_s * 1e9)
            if rec.log_time < origin or (rec.topic.startswith("_") and not include_runtime) or not wanted(rec.topic):
                continue
            if wall0 is None:
                wall0 = time.monotonic()
            delay = wall0 + (rec.log_time - origin) / 1e9 / rate - time.monotonic()
            if delay > 0 and stop.wait(delay):
                return sent
            pub = pubs.get(rec.topic) or pubs.setdefault(rec.topic, bus.publisher(rec.topic))
            pub.put_raw(rec.payload)
            sent += 1
        if not loop or wall0 is None:
            break
    return sent


# --------------------------------------------------------------------------------------------- checking

class Divergence(Exception):
    def __init__(self, text: str, fields: int = 1000):
        super().__init__(text)
        self.fields = fields  # how many body fields differ (1000: not even the same kind of message)


def _body(payload: bytes) -> tuple[str, bytes, dict]:
    """(schema, body bytes, body) of a wire payload: the body re-packed exactly as messages.encode_body packs
    it (msgpack round trips of plain maps, lists, strings, bytes and numbers are byte-exact)."""
    top = msgpack.unpackb(payload, raw=False)
    return f"{top['schema']} v{top['version']}", msgpack.packb(top["body"], use_bin_type=True), top["body"]


def _show(v) -> str:
    if isinstance(v, dict) and "__nd__" in v:
        return f"<{v['__nd__']} {v.get('shape')}>"
    if isinstance(v, bytes):
        return f"<{len(v)} bytes>"
    text = repr(v)
    return text if len(text) <= 80 else text[:77] + "..."


def compare(what: str, recorded_payload: bytes, produced) -> None:
    """Raise Divergence unless `produced` (a message) has the recorded schema and byte-identical body."""
    schema, rec_bytes, rec_body = _body(recorded_payload)
    mine = f"{produced.SCHEMA} v{produced.VERSION}"
    if mine != schema:
        raise Divergence(f"{what}: recorded a {schema}, replay produced a {mine}")
    my_bytes = encode_body(produced)
    if my_bytes == rec_bytes:
        return
    my_body = msgpack.unpackb(my_bytes, raw=False)
    diffs = [f"{k} (recorded {_show(rec_body.get(k))}, replayed {_show(my_body.get(k))})"
             for k in sorted(set(rec_body) | set(my_body)) if rec_body.get(k) != my_body.get(k)]
    raise Divergence(f"{what}: fields differ: {'; '.join(diffs) or 'encoding only'}", len(diffs))



def find_infos(path: str) -> dict[str, list[tuple[int, ServiceInfo]]]:
    """service name -> [(log_time, info)], one per instance, in recording order."""
    found: dict[str, list] = {}
    for rec in iter_messages(path, [f"{INFO}/**"]):
        try:
            info = decode(rec.payload, expect=ServiceInfo)
        except MessageError:
            continue
        entries = found.setdefault(info.service, [])
        if all(i.instance != info.instance for _, i in entries):
            entries.append((rec.log_time, info))
    return found


class Check:
    """Re-execute one recorded service instance against the recording."""

    def __init__(self, path: str, info: ServiceInfo, info_log_time: int, recording_start_ns: int,
                 recording_end_ns: int, skip_inputs: int = 0, recorder_missed: bool = False):
        self.path, self.info = path, info
        self.skip_inputs, self.recorder_missed = skip_inputs, recorder_missed
        self.inst = info.instance
        cls = load_service_class(info.kind)
        if not getattr(cls, "replayable", True):
            raise Divergence(f"{info.service} ({info.kind}) is not replayable: its outputs do not follow from its "
                             f"inputs alone (e.g. it reads the wall clock or hardware), so --check cannot apply")
        self.service = cls.from_config_dict(info.config, name=info.service)
        declared = ({n: i.topic for n, i in self.service.inputs.items()},
                    {n: o.topic for n, o in self.service.outputs.items()},
                    {n: q.topic for n, q in self.service.queryables.items()})
        if declared != (info.inputs, info.outputs, info.queryables):
            raise Divergence(f"{info.service}: rebuilt from its recorded config, it declares different topics "
                             f"{declared} than recorded {(info.inputs, info.outputs, info.queryables)}")
        # Recorded from its start (its info arrived live, not by the recorder's late fetch): compare everything.
        self.from_start = info.header.stamp_ns >= recording_start_ns
        self.feed_from = info_log_time if self.from_start else recording_start_ns
        # Everything it did is in the recording, start() included: compare from the very beginning.
        self.strict = self.from_start and not recorder_missed
        self.end_ns = recording_end_ns
        self.counts = {"inputs": 0, "queries": 0, "outputs": 0, "outgoing": 0, "cut_off": 0, "unanswered": 0}
        self.matched = 0  # comparisons that matched: outputs, replies and outgoing requests
        self._recorded_outputs = {name: self._outputs_of(topic) for name, topic in info.outputs.items()}
        self._index = {name: 0 for name in info.outputs}
        self._replies, self._outgoing = self._load_traces()
        self._outgoing_seq = None
        self.divergence: str | None = None
        self.divergence_fields = 0
        self._event_log_time = 0
        self.errors = 0
        # Otherwise compare from the first recorded input; start()'s outputs are not in the recording.
        self._comparing = self.strict
        self._first_event = 0

    def _outputs_of(self, topic: str):
        for rec in iter_messages(self.path, [topic]):
            if rec.log_time < self.feed_from or not rec.schema:
                continue
            try:
                if peek_header(rec.payload)[2].source != self.inst:
                    continue
            except MessageError:
                continue
            yield rec

    def _load_traces(self):
        """Replies this instance sent (by request), and its own outgoing queries (by request seq)."""
        replies, outgoing = {}, {}
        for rec in iter_messages(self.path, [f"{TRACE}/**"]):
            try:
                tr = decode(rec.payload, expect=QueryTrace)
            except MessageError:
                continue
            if tr.header.source == self.inst and tr.role in ("reply", "error"):
                replies[(tr.key, tr.request_source, tr.request_seq)] = tr
            if tr.request_source == self.inst:
                pair = outgoing.setdefault(tr.request_seq, {})
                pair[tr.role if tr.role == "request" else "reply"] = tr
                if tr.role == "request":
                    pair["log_time"] = rec.log_time
        return replies, outgoing

    # ----------------------------------------------------------------------------------- callbacks
    def _diverge(self, text: str, fields: int = 1000) -> None:
        if self.divergence is None:
            self.divergence, self.divergence_fields = text, fields

    def _near_end(self) -> bool:
        return self.end_ns - self._event_log_time <= END_MARGIN_S * 1e9

    def _publish(self, name: str, msg) -> None:
        if not self._comparing or self.divergence:
            return
        topic = self.info.outputs[name]
        rec = next(self._recorded_outputs[name], None)
        while rec is not None and not self.strict and rec.log_time < self._first_event:
            rec = next(self._recorded_outputs[name], None)  # answers to inputs from before the recording
        self._index[name] += 1
        where = f"output {name!r} on {topic}, message #{self._index[name]}"
        if rec is None:
            if self._near_end():
                self.counts["cut_off"] += 1
            else:
                self._diverge(f"{where}: produced by the replay but not in the recording")
            return
        try:
            compare(f"{where} (recorded seq {rec.sequence})", rec.payload, msg)
            self.counts["outputs"] += 1
            self.matched += self.divergence is None
        except Divergence as exc:
            self._diverge(str(exc), exc.fields)

    def _query(self, topic, request, reply_cls, timeout):
        """The service's own queries, answered with what the recording says they got."""
        if self._outgoing_seq is None:  # the live bus numbered its queries 1, 2, ...
            later = [q for q, p in self._outgoing.items() if p.get("log_time", -1) >= self._first_event]
            self._outgoing_seq = 1 if self.strict else min(later) if later else max(self._outgoing, default=0) + 1
        seq, self._outgoing_seq = self._outgoing_seq, self._outgoing_seq + 1
        pair = self._outgoing.get(seq, {})
        req, rep = pair.get("request"), pair.get("reply")
        where = f"outgoing query #{seq} on {topic}"
        if req is None:
            if self._outgoing and seq < max(self._outgoing):
                # Live, this query reached no queryable (no route yet, or lost): it failed there too.
                self.counts["unanswered"] += 1
            elif not self._near_end() and self._comparing:
                self._diverge(f"{where}: made by the replay but not in the recording")
            raise QueryError(f"no recorded query #{seq} (it reached no queryable)", "timeout")
        if req.key != topic:
            self._diverge(f"{where}: the recording has it on {req.key}")
        else:
            try:
                compare(f"{where} (request)", req.payload, request)
                self.counts["outgoing"] += 1
                self.matched += self.divergence is None
            except Divergence as exc:
                self._diverge(str(exc), exc.fields)
        if rep is None:
            raise QueryError(f"no reply within {timeout} s (recorded)", "timeout")
        if rep.role == "error":
            err = decode(rep.payload, expect=ErrorReply)
            raise QueryError(err.error, err.kind)
        return decode(rep.payload, expect=reply_cls)

    # ----------------------------------------------------------------------------------- run
    def run(self) -> None:
        runner = Runner(self.service, self._publish, self._query)
        self._event_log_time = self.info.header.stamp_ns
        runner.start(self.info.header.stamp_ns)
        inputs = [(name, TopicFilter([topic])) for name, topic in self.info.inputs.items()]
        queryables = {topic: name for name, topic in self.info.queryables.items()}
        trace_topics = [f"{TRACE}/{t}" for t in queryables]
        skip = self.skip_inputs
        for rec in iter_messages(self.path, list(self.info.inputs.values()) + trace_topics):
            if self.divergence:
                return
            if rec.log_time < self.feed_from:
                continue
            self._event_log_time = rec.log_time
            if rec.topic in trace_topics:
                self._incoming_query(runner, rec, queryables)
                continue
            for name, match in inputs:
                if match(rec.topic):
                    if skip > 0:
                        skip -= 1
                        break
                    self._begin(rec.log_time)
                    self.counts["inputs"] += 1
                    runner.message(name, rec.payload)
        for name, it in self._recorded_outputs.items():
            rec = next(it, None)
            if rec is not None and not self.divergence:
                self._diverge(f"output {name!r} on {self.info.outputs[name]}: recorded message "
                              f"#{self._index[name] + 1} (seq {rec.sequence}) was not produced by the replay")
        self.errors = runner.errors

    def _begin(self, log_time: int) -> None:
        if not self._comparing:
            self._comparing, self._first_event = True, log_time

    def _incoming_query(self, runner: Runner, rec, queryables: dict) -> None:
        try:
            tr = decode(rec.payload, expect=QueryTrace)
        except MessageError:
            return
        if tr.role != "request" or tr.header.source != self.inst or tr.key not in queryables:
            return
        self._begin(rec.log_time)
        self.counts["queries"] += 1
        reply = runner.query(queryables[tr.key], tr.payload)
        recorded = self._replies.get((tr.key, tr.request_source, tr.request_seq))
        where = f"reply to query #{self.counts['queries']} on {tr.key} (from {tr.request_source} seq {tr.request_seq})"
        if recorded is None:
            if self._near_end():
                self.counts["cut_off"] += 1
            else:
                self._diverge(f"{where}: no recorded reply")
            return
        try:
            compare(where, recorded.payload, reply)
            self.matched += self.divergence is None
        except Divergence as exc:
            self._diverge(str(exc), exc.fields)

    @property
    def aligned(self) -> bool:
        """The recording and the replay agree on the start: the first comparison matched (or there was
        nothing to disagree on)."""
        return self.matched > 0 or self.divergence is None


def check(path: str, names: list[str], out=print) -> int:
    """0 when every named service reproduces its recorded outputs; 1 at the first divergence; 2 when a
    service cannot be checked (not in the recording, not replayable)."""
    reader = RecordingReader(path)
    first = last = None
    for rec in reader.messages():
        first = rec.log_time if first is None else first
        last = rec.log_time
    if first is None:
        out(f"{path}: no messages")
        return 2
    # When the recorder started (its clock, like the infos' stamps); first message time for foreign files.
    first = int(reader.last_metadata(START_METADATA).get("start_ns", first))
    dropped = int(reader.last_metadata(STATS_METADATA).get("dropped", 0))
    if dropped:
        out(f"warning: the recorder dropped {dropped} messages; a divergence may only mean a missing message")
    infos = find_infos(path)
    for name in names:
        if name not in infos:
            out(f"{name}: no ServiceInfo on {INFO}/{name} in the recording (recorded services: "
                f"{', '.join(sorted(infos)) or 'none'})")
            return 2
        for log_time, info in infos[name]:
            try:
                chk = Check(path, info, log_time, first, last)
            except (Divergence, KeyError) as exc:
                out(f"REFUSED {exc}")
                return 2
            chk.run()
            unaligned = ""
            if not chk.aligned:  # diverged at the very first comparison: a divergence, or another start?
                closest = chk
                for k, missed in [(k, False) for k in range(1, ALIGN_MAX + 1)] + [(0, True)]:
                    alt = Check(path, info, log_time, first, last, skip_inputs=k, recorder_missed=missed)
                    alt.run()
                    if alt.aligned:
                        chk = alt  # the start is settled; whatever diverges after it is a divergence
                        break
                    if alt.divergence_fields < closest.divergence_fields:
                        closest = alt
                else:
                    # A divergence at the start. Shown as seen under the alignment whose first comparison
                    # differs least (a tampered first output shows as that one field, not as an offset).
                    chk = closest
                    unaligned = (f" (no start alignment matches the first comparison: none of up to {ALIGN_MAX} "
                                 "leading inputs skipped, nor comparing from the first recorded input; shown "
                                 + ("without alignment" if not (chk.skip_inputs or chk.recorder_missed) else
                                    f"with the first {chk.skip_inputs} inputs skipped" if chk.skip_inputs else
                                    "compared from the first recorded input") + ", where it differs least)")
            k = chk.skip_inputs
            aligned = (unaligned if unaligned else
                       f" (aligned: the first {k} recorded inputs never reached the service)" if k else
                       " (aligned: the recorder missed the service's first inputs; compared from the first recorded "
                       "input)" if chk.recorder_missed else "")
            if chk.divergence:
                out(f"DIVERGENCE in {name} (instance {info.instance}): {chk.divergence}{aligned}")
                return 1
            c = chk.counts
            note = ("" if chk.from_start else
                    " (recording began after the service started: compared from its first recorded input)")
            cut = (f", {c['cut_off']} trailing outputs/replies cut off by the end of the recording"
                   if c["cut_off"] else "")
            if c["unanswered"]:
                cut += f", {c['unanswered']} outgoing queries that reached no queryable live either"

            out(f"OK {name} ({info.kind}, instance {info.instance}): {c['inputs']} inputs, {c['queries']} queries, "
                f"{c['outputs']} outputs and {c['outgoing']} outgoing queries identical, "
                f"{chk.errors} handler errors{cut}{note}{aligned}")
    return 0


# --------------------------------------------------------------------------------------------- CLI

CHECK_HELP = ("re-execute these services from the recording, with no bus and the recorded clock, and compare: "
              "published messages per output topic in order, query replies, and the service's own outgoing "
              "requests (answered from the recording). Bodies are compared byte for byte (messages.encode_body); "
              "headers are not, since they are transport metadata (instance ids, sequence numbers and publish "
              "times necessarily differ). Ticks are not recorded, so on_tick is not re-run. Exits 1 at the first "
              "divergence, 2 if a service cannot be checked.")


def register(sub) -> None:
    p = sub.add_parser("replay", help="play a recording back onto the bus, or --check services against it")
    p.add_argument("file")
    p.add_argument("--rate", "-r", type=float, default=1.0, help="playback speed factor")
    p.add_argument("--topics", nargs="+", default=None, help="key expressions to play (default: all)")
    p.add_argument("--start-offset", type=float, default=0.0, help="start this many seconds into the recording")
    p.add_argument("--loop", action="store_true", help="play again from the start when done")
    p.add_argument("--include-runtime", action="store_true",
                   help="also play runtime topics (_heartbeat, _info, _trace, ...), skipped by default")
    p.add_argument("--delay", "-d", type=float, default=0.5,
                   help="seconds to wait after connecting before the first message, so subscribers' "
                        "declarations have reached this session (zenoh drops puts nobody is known to want)")
    p.add_argument("--check", nargs="+", metavar="SERVICE", default=None, help=CHECK_HELP)
    add_bus_args(p)
    p.set_defaults(func=cmd_replay)


def cmd_replay(args) -> int:
    require_file(args.file)
    if args.rate <= 0 or args.start_offset < 0:
        raise SystemExit("--rate must be positive and --start-offset not negative")
    if args.check:
        return check(args.file, args.check)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    bus = Bus(config_from_args(args))
    try:
        if args.delay > 0:
            stop.wait(args.delay)
        t0 = time.monotonic()
        sent = play(bus, args.file, args.rate, args.topics, args.start_offset, args.loop, args.include_runtime, stop)
    finally:
        bus.close()
    print(f"replayed {sent} messages in {time.monotonic() - t0:.2f} s", file=sys.stderr, flush=True)
    return 0
