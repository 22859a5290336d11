"""`sculptbot replay FILE --check SERVICE...`: re-execute recorded service instances and compare what they
produce with what they recorded, exactly.

What a live instance handled is in the recording: every output and query reply carries Header.cause (see
service.Causes), its emission number and the events it handled since its previous emission. Read in order,
an instance's emissions list every event it handled up to its last emission: input messages by publisher and
sequence number, queries by requester and request number, its start, its ticks. The check rebuilds the service
from its recorded config and feeds it exactly those events, found in the recording, in that order, with the
recorded clock. Each emission of the replay must match the recorded emission of the same number: the same
output or reply, after the same events, with a byte-identical body. The service's own outgoing queries are
answered from the recording by request number. No alignment is guessed: an input the service missed live is
not in its emissions and is not fed; each instance (a restarted service is a new one) is checked from its own
first event.

What cannot be checked is said, never reported as a divergence: emissions missing from the recording (the
recorder started late, or dropped them) and inputs the service handled that the recording lacks. Their stretch
is skipped to the next emission; later divergences then carry a note that the service's state may differ.
Emissions the replay makes after the last recorded one, in the handler of the last recorded event, are counted
as cut off (the instance or the recording ended there).
"""
from __future__ import annotations

import dataclasses
import heapq
import math
import numbers
from dataclasses import dataclass, field

import msgpack

from sculptbot.runtime.bus import INFO, QueryError
from sculptbot.runtime.messages import MessageError, decode, encode_body, lookup, peek_schema, registered_types
from sculptbot.runtime.recording_index import RecordingIndex
from sculptbot.runtime.schemas import ErrorReply, ServiceInfo
from sculptbot.runtime.service import Runner, load_service_class


class Divergence(Exception):
    pass


class NotCheckable(Exception):
    """The instance cannot be checked here: nothing it did is in question (its config does not load here, the
    recording holds message versions this SculptBot cannot read, ...). Its check is refused, never failed."""


def _reason(exc: BaseException) -> str:
    text = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
    return f"{text} ({type(exc).__name__})" if text else type(exc).__name__


def unknown_type(payload: bytes, topic: str) -> str:
    """Why this SculptBot cannot read the recorded message, when its schema or version is unknown here (a
    recording made by a newer SculptBot); "" when it knows the type, or the payload is no message at all (a
    malformed message was refused live as it would be here)."""
    try:
        schema, version = peek_schema(payload)[:2]
    except MessageError:
        return ""
    if not isinstance(schema, str) or not isinstance(version, int):
        return ""
    try:
        lookup(schema, version)
        return ""
    except MessageError:
        known = sorted(c.VERSION for c in registered_types() if c.SCHEMA == schema)
        knows = ", ".join(f"v{v}" for v in known) if known else "no such schema"
        return f"not checkable: the recording holds {schema} v{version} on {topic}, this SculptBot knows {knows}"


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


def _is_nan(v) -> bool:
    return isinstance(v, numbers.Real) and math.isnan(v)


def same_value(a, b) -> bool:
    """a == b, but NaN equals NaN, at any depth of lists and maps: a body compared field by field (bytes
    differ elsewhere) named its NaN fields as differing ("recorded nan, replayed nan"), and a field the
    recording lacks never matched a NaN default (ScoreReply.noop_cd)."""
    if _is_nan(a) and _is_nan(b):
        return True
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(same_value(x, y) for x, y in zip(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same_value(a[k], b[k]) for k in a)
    return a == b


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
    # A field the recording lacks, which the replay holds at its default, is no divergence: the message type
    # gained that field after the recording was made, and decoding the recorded message gives that default.
    defaults = {f.name: f.default for f in dataclasses.fields(produced) if f.default is not dataclasses.MISSING}
    diffs = [f"{k} (recorded {_show(rec_body.get(k))}, replayed {_show(my_body.get(k))})"
             for k in sorted(set(rec_body) | set(my_body)) if not same_value(rec_body.get(k), my_body.get(k))
             and not (k not in rec_body and k in defaults and same_value(my_body.get(k), defaults[k]))]
    if not diffs and set(rec_body) <= set(my_body):
        return
    raise Divergence(f"{what}: fields differ: {'; '.join(diffs) or 'encoding only'}")


@dataclass
class Emission:
    """One recorded output or reply of the instance under check."""
    n: int
    runs: list  # the events handled since the previous emission: [port, source, first, last]
    what: str  # "output NAME" or "reply ?QUERYABLE"
    payload: bytes
    log_time: int
    where: str  # for messages: topic, per-output message number and recorded seq
    topic: str = ""  # the output's topic, or the queryable's


@dataclass
class Counts:
    inputs: int = 0
    queries: int = 0
    ticks: int = 0
    outputs: int = 0
    replies: int = 0
    outgoing: int = 0
    cut_off: int = 0
    unanswered: int = 0
    skipped: list = field(default_factory=list)  # why stretches could not be checked
    notes: list = field(default_factory=list)


class Check:
    """Re-execute one recorded service instance against the recording."""

    def __init__(self, index: RecordingIndex, info: ServiceInfo):
        self.index, self.info, self.inst = index, info, info.instance
        # Started after the recorder: its start, and the queries it made there, are in the recording.
        self.from_start = info.header.stamp_ns >= index.start_ns
        try:
            cls = load_service_class(info.kind)
        except Exception as exc:  # an unknown kind, or its module fails to import here
            raise NotCheckable(f"its kind {info.kind!r} does not load here: {_reason(exc)}") from None
        if not getattr(cls, "replayable", True):
            raise NotCheckable(f"{info.kind} is not replayable: its outputs do not follow from its inputs alone "
                               "(e.g. it reads the wall clock or hardware), so --check cannot apply")
        try:
            # Not checked against this host (checked_here): a replay never opens the recorded devices or files
            # (_refuse_other_files compares the files it would load).
            self.service = cls(cls.check_config(info.config, name=info.service), name=info.service)
        except Exception as exc:  # live it loaded: what differs is this machine or this SculptBot, not the service
            raise NotCheckable(f"its recorded config {_show(info.config)} does not load here: {_reason(exc)}") from None
        self._refuse_other_files()
        declared = ({n: i.topic for n, i in self.service.inputs.items()},
                    {n: o.topic for n, o in self.service.outputs.items()},
                    {n: q.topic for n, q in self.service.queryables.items()})
        if declared != (info.inputs, info.outputs, info.queryables):
            raise NotCheckable(f"rebuilt from its recorded config, it declares different topics {declared} than "
                               f"recorded {(info.inputs, info.outputs, info.queryables)}")
        self.counts = Counts()
        self.divergence: str | None = None
        self.errors = 0
        self._compared: set[int] = set()  # emission numbers compared, or given up on
        self._degraded = ""  # a note for divergences after a stretch that could not be checked
        self._next_outgoing = 1  # the live request number of the service's next own query
        self._muted = False  # while a start the recording lacks runs
        self.emissions = self._load_emissions()
        self.last_n = max(self.emissions, default=0)
        self._outgoing = self._load_outgoing()
        self._refuse_unknown_types()

    # ----------------------------------------------------------------------------------- the recording
    def _load_emissions(self) -> dict[int, Emission]:
        found: dict[int, Emission] = {}
        legacy = 0
        for name, topic in self.info.outputs.items():
            number = 0
            for e in self.index.messages(topic):
                if e.header is None or e.header.source != self.inst:
                    continue
                number += 1
                if not e.header.cause:
                    legacy += 1
                    continue
                n, runs = e.header.cause
                where = f"output {name!r} on {topic}, message #{number} (recorded seq {e.sequence})"
                found[n] = Emission(n, runs, f"output {name}", e.payload, e.log_time, where, topic)
        for topic in self.info.queryables.values():
            for t in self.index.traces_on.get(topic, []):
                tr = t.trace
                if tr.header.source != self.inst or tr.role not in ("reply", "error"):
                    continue
                try:
                    header = peek_schema(tr.payload)[2]
                except MessageError:
                    continue
                if not header.cause:
                    legacy += 1
                    continue
                n, runs = header.cause
                found[n] = Emission(n, runs, f"reply ?{tr.key}|{tr.request_source}|{tr.request_seq}", tr.payload,
                                    t.log_time, f"reply on {tr.key} to {tr.request_source} query #{tr.request_seq}",
                                    tr.key)
        if legacy and not found:
            raise NotCheckable(f"its {legacy} recorded emissions carry no cause (recorded by a SculptBot before "
                               "exact replay): --check cannot tell which inputs it handled")
        return found

    def _load_outgoing(self) -> dict[int, dict]:
        """This instance's own queries, by request number: the request and reply as the queryable traced them."""
        outgoing: dict[int, dict] = {}
        for t in self.index.traces_by.get(self.inst, []):
            tr = t.trace
            pair = outgoing.setdefault(tr.request_seq, {})
            if tr.role == "request":
                pair["request"] = tr
            elif tr.role == "failed" or getattr(pair.get("reply"), "role", "") != "failed":
                pair["reply"] = tr   # what the live query got: a reply after its querier gave up is not it
            pair.setdefault("log_time", t.log_time)
            if tr.role in ("request", "failed") and (tr.role == "request" or "window" not in pair):
                try:  # Causes.mark: the emission it came before (a failed trace's header carries it too)
                    cause = peek_schema(tr.payload)[2].cause
                except MessageError:
                    cause = ()
                pair["window"] = cause[0] if cause else None
        return outgoing

    def _refuse_unknown_types(self) -> None:
        """Raise NotCheckable when a recorded emission or outgoing query holds a message type this SculptBot
        cannot read: the replay could only produce the types it knows, which is no divergence of the service."""
        for e in self.emissions.values():
            why = unknown_type(e.payload, e.topic)
            if why:
                raise NotCheckable(why)
        for pair in self._outgoing.values():
            for role in ("request", "reply"):
                trace = pair.get(role)
                why = trace and unknown_type(trace.payload, trace.key)
                if why:
                    raise NotCheckable(why)

    def _resume_outgoing(self, n: int) -> None:
        """Number the replay's next own query as the first the live instance made in window n or later."""
        later = [q for q, p in self._outgoing.items() if (p.get("window") or 0) >= n]
        if later:
            self._next_outgoing = min(later)

    def _windows(self) -> list[tuple[int, list]]:
        """[(n, events)] for each emission in order; events None where emission n is not in the recording."""
        return [(n, self._expand(self.emissions[n].runs) if n in self.emissions else None)
                for n in range(1, self.last_n + 1)]

    @staticmethod
    def _expand(runs: list) -> list[tuple[str, str, int]]:
        return [(port, source, seq) for port, source, first, last in runs
                for seq in ([first] if port.startswith("@") else range(first, last + 1))]

    def _records(self):
        """(port, source, seq, payload) of every input and incoming query of this instance, in log order."""
        def inputs(name: str, topic: str):  # (functions, not generator expressions: each binds its own name)
            return [(e.order, name, e.header.source, e.header.seq, e.payload)
                    for e in self.index.messages(topic) if e.header is not None]

        def requests(name: str, topic: str):
            return [(t.order, f"?{name}", t.trace.request_source, t.trace.request_seq, t.trace.payload)
                    for t in self.index.traces_on.get(topic, [])
                    if t.trace.role == "request" and t.trace.header.source == self.inst]
        streams = [inputs(n, t) for n, t in self.info.inputs.items()]
        streams += [requests(n, t) for n, t in self.info.queryables.items()]
        # A malformed input (no header) was refused live and noted no event: it is not fed.
        for _order, *rec in heapq.merge(*streams, key=lambda r: (r[0], r[1])):
            yield tuple(rec)

    # ----------------------------------------------------------------------------------- running
    def run(self) -> None:
        windows = self._windows()
        needed = {e for _, events in windows if events for e in events if not e[0].startswith("@")}
        records = self._records()
        buffered: dict[tuple, bytes] = {}
        seen_max: dict[tuple, int] = {}
        exhausted = False

        def find(event) -> bytes | None:
            """The recorded payload of an event, reading on as far as needed; None when it is not there."""
            nonlocal exhausted
            while event not in buffered:
                port, source, seq = event
                if exhausted or (port[0] != "?" and seen_max.get((port, source), -1) > seq):
                    # A publisher's messages arrive in order: a later one came, this one did not (the recorder
                    # missed it). (Requests of one requester may cross, so for those only the end says so.)
                    return None
                rec = next(records, None)
                if rec is None:
                    exhausted = True
                    continue
                key = rec[:3]
                seen_max[key[:2]] = max(seen_max.get(key[:2], -1), key[2])
                if key in needed:
                    buffered[key] = rec[3]
            return buffered.pop(event)

        self.runner = Runner(self.service, self._publish, self._query)
        started = False
        for n, events in windows:
            if events is None:
                self._skip(n, f"emission #{n} is not in the recording (the recorder started late or dropped it)")
                continue
            missing = None
            for i, event in enumerate(events):
                port, source, seq = event
                if port == "@start":
                    started = True
                    self._starting(self.runner.start if self.from_start else self._start_before_recording, seq)
                elif port == "@tick":
                    self.counts.ticks += 1
                    self.runner.tick(seq)
                elif port.startswith("@"):
                    raise NotCheckable(f"it handled a {port} event live (work handed over by a driver thread), "
                                       "which a recording cannot reproduce")
                else:
                    payload = find(event)
                    if payload is None:
                        missing = event
                        break
                    why = unknown_type(payload, self._topic_of(port))
                    if why:  # handled live by a SculptBot that knew its version: this one cannot feed it
                        raise NotCheckable(why)
                    if not started:  # the recording lacks its start: begin from what it has
                        started = True
                        self._starting(self._start_unrecorded, n)
                    if port.startswith("?"):
                        self.counts.queries += 1
                        self._answer(port[1:], payload)
                    else:
                        self.counts.inputs += 1
                        self.runner.message(port, payload)
                if self.divergence:
                    return
            if missing is not None:
                self._skip(n, f"input {missing[0]!r} from {missing[1]} seq {missing[2]}, handled before emission "
                              f"#{n}, is not in the recording")
        for n in range(1, self.last_n + 1):
            if n in self.emissions and n not in self._compared and not self.divergence:
                e = self.emissions[n]
                self.divergence = (f"emission #{n}, the {e.where}: recorded, but the replay did not produce it"
                                   + self._degraded)
        self.errors = self.runner.errors

    def _refuse_other_files(self) -> None:
        """The files the recorded config names (the model's weights) must hold the bytes they held live
        (ServiceInfo.files): the same name with other weights in it diverged, and the report blamed the
        service. A recording made before ServiceInfo carried them is checked as before."""
        recorded = self.info.files or {}
        if not recorded:
            return
        try:
            here = self.service.file_digests()
        except OSError as exc:
            raise NotCheckable(f"a file its config names cannot be read here: {_reason(exc)}") from None
        for key in sorted(recorded):
            if key in here and here[key] != recorded[key]:
                short = lambda d: "+".join(part[:12] for part in str(d).split("+"))
                raise NotCheckable(f"its {key} here ({self.info.config.get(key) or 'the default'}) are not the "
                                   f"recorded run's (sha256 {short(recorded[key])}... recorded, {short(here[key])}... "
                                   "here): the check would compare other files; give it the recorded ones")

    def _topic_of(self, port: str) -> str:
        return self.info.queryables[port[1:]] if port.startswith("?") else self.info.inputs[port]

    def _starting(self, start, arg) -> None:
        """Run a start of the service: one that fails here (its weights are not on this machine, a device it
        names is absent) started live, so the check is refused, not failed."""
        try:
            start(arg)
        except (Divergence, NotCheckable):
            raise
        except Exception as exc:
            raise NotCheckable(f"its recorded config {_show(self.info.config)} does not load here: "
                               f"{_reason(exc)}") from None

    def _start_before_recording(self, stamp: int) -> None:
        """The recording holds the instance's start event but not what its start asked (its queries predate
        the recorder): start muted, with the recorded stamp (so the window's events match), and restore the
        state a retained output of the start recorded (a recorder fetches them when it starts). What start()
        emits is not compared; the window's other events are fed and its emission compared as usual."""
        causes = self.runner.ctx.causes
        self._muted = True
        try:
            self.runner.start(stamp)
            after = causes.emitted
            self._restore_retained(after)
        finally:
            self._muted = False
        self._compared.update(range(1, after + 1))
        if causes.emitted != after:  # the restore published again: numbering as live, where it did not
            causes.emitted, causes.events = after, []
        self._resume_outgoing(after + 1)

    def _restore_retained(self, up_to: int) -> None:
        """restore() the service from the last retained output it recorded numbered <= up_to, if any."""
        retained = {f"output {name}": name for name, out in self.service.outputs.items() if out.retained}
        kept = {}
        for m in sorted(self.emissions):
            if m <= up_to and self.emissions[m].what in retained:
                kept[retained[self.emissions[m].what]] = m
        for name, m in kept.items():
            self.service.restore(self.runner.ctx, name, decode(self.emissions[m].payload))
            self.counts.notes.append(f"started from its retained {self.info.outputs[name]} (emission #{m})")

    def _start_unrecorded(self, n: int) -> None:
        """Start the service when the recording lacks its start (and its first emissions): what start() emits
        cannot be compared (its recorded counterparts are missing), and numbering resumes at emission n. A
        service whose live state is a retained output is restored from the last one it published before
        emission n (a recorder fetches them when it starts), so its state is the live one, not a guess."""
        causes = self.runner.ctx.causes
        self._muted = True
        try:
            self.runner.start(self.emissions[n].log_time)
            self._restore_retained(n - 1)
        finally:
            self._muted = False
        self._compared.update(range(1, n))
        causes.emitted, causes.events = n - 1, []
        self._resume_outgoing(n)

    def _skip(self, n: int, why: str) -> None:
        """Emission n cannot be reproduced: go on from the next window with the replay numbered to match."""
        self.counts.skipped.append(why)
        self._compared.add(n)
        self.runner.ctx.causes.emitted = n
        self.runner.ctx.causes.events = []
        self._degraded = (f" (note: {len(self.counts.skipped)} stretch(es) before this could not be checked, so the "
                          "service's state may differ for that reason)")
        self._resume_outgoing(n + 1)

    def _match(self, produced, what: str) -> None:
        """Compare one emission of the replay with the recorded emission of the same number."""
        if self.divergence or self._muted:
            return
        n, runs = produced.header.cause
        rec = self.emissions.get(n)
        if rec is None:
            if n > self.last_n:
                self.counts.cut_off += 1  # after the last recorded emission: the instance or the recording ended
            return
        self._compared.add(n)
        try:
            if rec.what != what:
                raise Divergence(f"emission #{n}: recorded the {rec.where}, the replay made a {what.split('|')[0]}")
            if rec.runs != runs:
                raise Divergence(f"emission #{n}, the {rec.where}: recorded after events {rec.runs}, "
                                 f"replayed after {runs}")
            compare(f"emission #{n}, the {rec.where}", rec.payload, produced)
        except Divergence as exc:
            self.divergence = str(exc) + self._degraded
            return
        if what.startswith("output"):
            self.counts.outputs += 1
        else:
            self.counts.replies += 1

    def _publish(self, name: str, msg) -> None:
        self._match(msg, f"output {name}")

    def _answer(self, name: str, payload: bytes) -> None:
        tr_header = peek_schema(payload)[2]
        reply = self.runner.query(name, payload)
        if hasattr(reply, "header") and reply.header.cause:
            self._match(reply, f"reply ?{self.info.queryables[name]}|{tr_header.source}|{tr_header.seq}")

    def _query(self, topic, request, reply_cls, timeout):
        """The service's own queries, answered with what the recording says they got."""
        topic = topic.partition("?")[0]   # selector parameters are not part of the traced key
        if self._muted:  # a start the recording lacks: its queries' answers are not in it either
            raise QueryError("not in the recording (the instance started before it)", "timeout")
        seq, self._next_outgoing = self._next_outgoing, self._next_outgoing + 1
        pair = self._outgoing.get(seq, {})
        req, rep = pair.get("request"), pair.get("reply")
        where = f"outgoing query #{seq} on {topic}"
        if req is None and rep is not None and rep.role == "failed":
            self.counts.outgoing += 1   # live, it reached no queryable and failed as the querier traced
            err = decode(rep.payload, expect=ErrorReply)
            raise QueryError(err.error, err.kind)
        if req is None:
            if self._outgoing and seq < max(self._outgoing):
                self.counts.unanswered += 1  # live, it reached no queryable (no route yet, or lost): it failed there too
            raise QueryError(f"no recorded query #{seq} (it reached no queryable)", "timeout")
        if not self.divergence:
            try:
                if req.key != topic:
                    raise Divergence(f"{where}: the recording has it on {req.key}")
                compare(f"{where} (request)", req.payload, request)
                self.counts.outgoing += 1
            except Divergence as exc:
                self.divergence = str(exc) + self._degraded
        if rep is None:
            raise QueryError(f"no reply within {timeout} s (recorded)", "timeout")
        try:
            if rep.role in ("error", "failed"):
                err = decode(rep.payload, expect=ErrorReply)
                raise QueryError(err.error, err.kind)
            return decode(rep.payload, expect=reply_cls)
        except MessageError as exc:  # the recorded answer is not what this query expects
            if not self.divergence:
                self.divergence = f"{where}: the recorded reply does not fit ({exc})" + self._degraded
            raise QueryError(f"recorded reply unusable: {exc}", "failed") from None


@dataclass
class InstanceCheck:
    """The verdict on one recorded instance of a service."""
    service: str
    kind: str
    instance: str
    # "ok" | "divergence" | "refused" (it cannot be checked: not replayable, no causes, its config does not load
    # here, ...) | "empty" (it made no output or reply in the recording: nothing of it could be compared)
    verdict: str
    detail: str = ""  # the divergence, or why it was refused
    counts: Counts = field(default_factory=Counts)
    handler_errors: int = 0


@dataclass
class CheckResult:
    """What `replay --check` found; apps/commands/replay.py renders it. Checking stops at the first instance
    that diverges, as a test run stops at its first failure; an instance that cannot be checked is refused and
    the others are still checked."""
    path: str
    names: list[str]
    instances: list[InstanceCheck] = field(default_factory=list)
    problem: str = ""  # the recording as a whole could not be checked (damaged, empty, a service absent)
    warnings: list[str] = field(default_factory=list)

    @property
    def rc(self) -> int:
        """1: an instance diverged (whatever else was refused: that is a finding about the service); 2: the
        recording, an instance, or a named service as a whole (every instance of it "empty") could not be
        checked; 0: every instance checked reproduced its recording."""
        if any(i.verdict == "divergence" for i in self.instances):
            return 1
        if self.problem or any(i.verdict == "refused" for i in self.instances):
            return 2
        nothing_checked = [n for n in self.names
                           if all(i.verdict == "empty" for i in self.instances if i.service == n)]
        return 2 if nothing_checked else 0


def check(path: str, names: list[str]) -> CheckResult:
    """Re-execute every recorded instance of the named services against the recording, read once."""
    doubled = sorted({n for n in names if names.count(n) > 1})
    if doubled:
        raise ValueError(f"--check names {', '.join(doubled)} more than once")
    result = CheckResult(path, list(names))
    index = RecordingIndex.read(path)
    if index.corrupt:
        result.problem = (f"{path}: {index.corrupt[0]}; not checked (a damaged recording says nothing about the "
                          "services; `sculptbot recordings recover` keeps the intact chunks)")
        return result
    cut = (f" (the file ends early: {index.unfinished}; `sculptbot recordings recover` finishes it)"
           if index.unfinished else "")
    if not index.count:
        result.problem = f"{path}: no messages{cut}"
        return result
    if index.unfinished:   # a recorder killed mid-write: what it wrote is still a faithful record, so check it
        result.warnings.append(f"the recording ends early ({index.unfinished}): only the messages before that are "
                               "checked; `sculptbot recordings recover` finishes the file")
    if index.dropped:
        result.warnings.append(f"the recorder dropped {index.dropped} messages; what they held is reported as "
                               "not checkable")
    absent = [_absent(index, name) for name in names if name not in index.infos]
    if absent:  # every name is looked up before any check runs: a typo costs no wait
        result.problem = "; ".join(absent)
        return result
    for name in names:
        if name in index.unreadable_infos:
            result.warnings.append(f"{INFO}/{name} also holds a ServiceInfo this version cannot read "
                                   f"({index.unreadable_infos[name]}): that instance is not checked")
        for _log_time, info in index.infos[name]:
            verdict = _check_instance(index, info)
            result.instances.append(verdict)
            if verdict.verdict == "divergence":
                return result
    return result


def _absent(index: RecordingIndex, name: str) -> str:
    if name in index.unreadable_infos:
        return f"{INFO}/{name} holds a ServiceInfo this version cannot read: {index.unreadable_infos[name]}"
    return (f"{name}: no ServiceInfo on {INFO}/{name} in the recording (recorded services: "
            f"{', '.join(sorted(index.infos)) or 'none'})")


def _check_instance(index: RecordingIndex, info: ServiceInfo) -> InstanceCheck:
    verdict = InstanceCheck(info.service, info.kind, info.instance, "ok")
    try:
        chk = Check(index, info)
        chk.run()
    except NotCheckable as exc:
        verdict.verdict, verdict.detail = "refused", str(exc)
        return verdict
    except Exception as exc:  # the check itself failed: said for this instance, the others still checked
        verdict.verdict, verdict.detail = "refused", f"the check could not run: {_reason(exc)}"
        return verdict
    verdict.counts, verdict.handler_errors = chk.counts, chk.errors
    if chk.divergence:
        verdict.verdict, verdict.detail = "divergence", chk.divergence
    elif not (chk.counts.outputs or chk.counts.replies or chk.counts.outgoing):
        verdict.verdict = "empty"   # nothing compared (its one emission may be the retained state it started from)
    return verdict
