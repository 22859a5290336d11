"""A thin typed layer over zenoh-python.

Keys are namespaced per robot: topic "camera/cam0/frames" on robot "cell1" is the Zenoh key
"sculptbot/cell1/camera/cam0/frames". Runtime keys start with "_" (heartbeats, liveliness, query traces,
service info), so `sculptbot/<robot>/**` is everything a recorder needs.

The default session is local: peer mode, connecting to a router on 127.0.0.1:7447 (`sculptbot router`, which
`sculptbot up` starts), listening on a loopback port, multicast scouting off. Nothing leaves the machine
unless the user passes --connect/--listen/--config (BusConfig and those flags: sculptbot/runtime/session.py).
"""
from __future__ import annotations

import itertools
import logging
import queue
import threading
import time
import uuid
import weakref
from typing import Callable

import zenoh
import zenoh.ext

from sculptbot.runtime import messages
from sculptbot.runtime.messages import Header, MessageError, decode, encode, encode_into
from sculptbot.runtime.messages import new_header
from sculptbot.runtime.ports import Endpoint, Topic
from sculptbot.runtime.schemas import ErrorReply, QueryTrace, ServiceInfo
from sculptbot.runtime.session import BusConfig, describe, open_session

log = logging.getLogger("sculptbot.bus")

TRACE, HEARTBEAT, LIVE, INFO = "_trace", "_heartbeat", "_live", "_info"
RETAINED = "_retained"  # the custodian's queryable: _retained/<a retained output's topic> (custodian.py)
LAST_SEEN = "_last_seen"  # the custodian's queryable: the last heartbeat of each service it heard (custodian.py)


MISSING_AFTER_S = 8.0   # a query with no live service on its namespace fails after this (issue: within 10 s)
CHECK_EVERY_S = 2.0     # from then on, a pending query checks this often that its server is still live
# Processes that hold a liveliness token but answer no queries (and no info query): with only these live, no
# one is left to answer.
SILENT_SERVICES = frozenset({"recorder", "custodian"})


# Every Bus not closed yet: close_all() at a command's end (apps/cli.py), since a zenoh session left open
# (an interrupt between opening and the `with` that closes it) holds the interpreter's exit for ever.
_OPEN: "weakref.WeakSet[Bus]" = weakref.WeakSet()


def open_buses() -> set:
    return set(_OPEN)


def close_all(keep: set = frozenset()) -> None:
    """Close every Bus still open but those in `keep` (open_buses() before: what a caller's caller holds)."""
    for bus in list(_OPEN):
        if bus in keep:
            continue
        try:
            bus.close()
        except Exception as exc:
            log.debug("closing a bus left open: %s", exc)


class _ServerWatch:
    """Whether anyone is left to answer a query (Bus.query): looked up from MISSING_AFTER_S after it was sent,
    then every CHECK_EVERY_S, and only while this session reaches a router or peer (its own lost link hides
    every token). `pending`: a queryable has the query (zenoh's get is still open).

    Nothing has it (the get closed with no reply, and is re-sent): it fails at once when no service is live, or
    none serves the topic. Otherwise only at two looks in a row: no service but silent ones is live, or the
    instances that served the topic at an earlier look are all gone. While something has the query, a late
    info reply is no sign of anything (a busy service answers it late)."""

    def __init__(self, bus: "Bus", topic: str, start: float):
        self.bus, self.topic = bus, topic
        self.next = start + MISSING_AFTER_S
        self.servers: set[tuple[str, str]] | None = None   # (service, instance) serving the topic
        self.bad_once = False   # the last look already found no one to answer

    def problem(self, pending: bool) -> str | None:
        now = time.monotonic()
        if now < self.next:
            return None
        self.next = now + CHECK_EVERY_S
        if not self.bus.reached():
            self.bad_once = False
            return None
        immediate = not pending and self.servers is None   # the old rule of a query no one took: at once
        problem = self._look(pending)
        if problem is None or immediate:
            self.bad_once = False
            return problem
        if not self.bad_once:   # once more before giving up: a liveliness update may be on its way
            self.bad_once = True
            return None
        return problem

    def _look(self, pending: bool) -> str | None:
        key, robot = self.bus.key(self.topic), self.bus.cfg.robot
        live = set(self.bus.live_services(timeout=0.5))
        if self.servers is not None:
            if self.servers & live:
                return None
            went = ", ".join(sorted({s for s, _ in self.servers}))
            return (f"no reply on {key}: {went}, which had the query, went away before answering (its liveliness "
                    "token is gone: stopped, killed or restarting; a new instance did not get the query)")
        if not live:
            return (f"no reply on {key}: no service is running on robot namespace {robot!r} (no liveliness token "
                    f"after {MISSING_AFTER_S:.0f} s; is the cell up, and is --robot right?)")
        if self.topic.startswith("_"):   # the runtime's own keys: no service declares them
            return None
        names = {s for s, _ in live}
        none_serves = (f"no reply on {key}: no live service on robot namespace {robot!r} serves {self.topic} "
                       f"(live: {', '.join(sorted(names))}); is it running, or restarting?")
        if names <= SILENT_SERVICES:
            return none_serves
        serving = self.bus.serving(self.topic)
        if serving == [] and not pending:
            return none_serves
        self.servers = {(s, i) for s, i in live if s in (serving or ())} or None   # none seen live: look again
        return None


class QueryError(RuntimeError):
    """A query got an error reply, or no reply at all."""

    def __init__(self, text: str, kind: str = "error"):
        super().__init__(text)
        self.kind = kind


class LinkWatch:
    """Says in a service's log what its session reaches: a warning when it has reached no router or peer
    `after_s` after it started (again every `repeat_s` while that lasts), one when it loses every one it
    had, and a line when it reaches one again. Zenoh keeps reconnecting by itself; until it does, nothing is
    sent or received, and the service's heartbeats say "serving" to no one."""

    def __init__(self, bus: "Bus", logger: logging.Logger, after_s: float = 3.0, repeat_s: float = 60.0):
        self.bus, self.log, self.after_s, self.repeat_s = bus, logger, after_s, repeat_s
        self.started = self.next_warning = time.monotonic() + after_s
        self.was_reached = False
        self.warned = False

    def check(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        if self.bus.cfg.mode == "router":   # a router is what others reach; alone it waits for them
            return
        reached = self.bus.reached()
        where = describe(self.bus.cfg)
        if reached:
            if self.warned:
                self.log.info("reached a router or peer again [%s]", where)
            self.was_reached, self.warned = True, False
            return
        if self.was_reached:
            self.log.warning("lost every router and peer it reached [%s]; zenoh is reconnecting, and until then "
                             "nothing is sent or received", where)
            self.was_reached, self.warned, self.next_warning = False, True, now + self.repeat_s
        elif now >= self.next_warning:
            self.log.warning("has reached no router or peer %.0f s after starting [%s]: is `sculptbot up` or "
                             "`sculptbot router` running there, and --connect right? Still trying",
                             now - self.started + self.after_s, where)
            self.warned, self.next_warning = True, now + self.repeat_s


MSGPACK = "application/msgpack"
_encodings: dict[tuple, zenoh.Encoding] = {}


def encoding_for(schema: str | None = None, version: int | None = None) -> zenoh.Encoding:
    """The zenoh Encoding every put, query and reply carries: msgpack and the schema, e.g.
    "application/msgpack;sculptbot.PointCloud/1", so zenoh tools and bridges can tell types apart."""
    key = (schema, version)
    enc = _encodings.get(key)
    if enc is None:
        enc = _encodings[key] = zenoh.Encoding(f"{MSGPACK};{schema}/{version}" if schema else MSGPACK)
    return enc


def encoding_of(msg_or_payload) -> zenoh.Encoding:
    """The Encoding of a message, or of an encoded payload (its schema peeked; plain msgpack if it has none)."""
    if isinstance(msg_or_payload, (bytes, bytearray, memoryview)):
        try:
            schema, version, _ = messages.peek_schema(bytes(msg_or_payload))
        except MessageError:
            return encoding_for()
        return encoding_for(schema, version) if isinstance(schema, str) and isinstance(version, int) else encoding_for()
    return encoding_for(msg_or_payload.SCHEMA, msg_or_payload.VERSION)


class Publisher:
    """Typed publisher: fills in the header (instance id, per-publisher sequence, publish time)."""

    def __init__(self, bus: "Bus", topic: str, cls: type | None, retained: bool = False):
        self.bus, self.topic, self.cls = bus, topic, cls
        self.key = bus.key(topic)
        if retained:  # the last sample stays available to late joiners that ask for history
            self._pub = zenoh.ext.declare_advanced_publisher(
                bus.session, self.key, congestion_control=zenoh.CongestionControl.BLOCK,
                cache=zenoh.ext.CacheConfig(max_samples=1), publisher_detection=True)
        else:
            self._pub = bus.session.declare_publisher(self.key, congestion_control=zenoh.CongestionControl.BLOCK)
        self._seq = itertools.count(1)
        # A payload with a large array is encoded into this reused buffer (zenoh copies it during put): see
        # messages.encode_into. One buffer per publisher, the size of its last such message.
        self._buffer: bytearray | None = None
        self._buffer_lock = threading.Lock()

    def put(self, msg) -> messages.Message:
        if self.cls is not None and not isinstance(msg, self.cls):
            raise TypeError(f"publisher on {self.topic} sends {self.cls.__name__}, not {type(msg).__name__}")
        msg = msg.with_header(new_header(self.bus.instance, next(self._seq), self.bus.clock(), msg.header.cause))
        encoding = encoding_of(msg)
        if not self._buffer_lock.acquire(blocking=False):  # another thread is putting: no shared buffer
            self._pub.put(encode(msg), encoding=encoding)
            return msg
        try:
            payload = encode_into(msg, self._buffer)
            if type(payload) is bytearray:
                self._buffer = payload
            self._pub.put(payload, encoding=encoding)
        finally:
            self._buffer_lock.release()
        return msg

    def put_raw(self, payload: bytes) -> None:
        self._pub.put(payload, encoding=encoding_of(payload))

    def close(self):
        self._pub.undeclare()


class IncomingQuery:
    """A query received by a queryable. Reply exactly once; the reply and the request are traced."""

    def __init__(self, bus: "Bus", topic: str, zquery: zenoh.Query):
        self.bus, self.topic, self._q = bus, topic, zquery
        self.payload = zquery.payload.to_bytes() if zquery.payload is not None else b""
        self.request_header = Header()
        self.replied = False
        try:
            self.request_header = messages.peek_schema(self.payload)[2]
        except MessageError:
            pass  # decode() will report it properly to whoever handles the query
        self.bus.trace(topic, "request", self.request_header, self.payload)

    def decode(self, cls: type | None = None):
        return decode(self.payload, expect=cls)

    def reply(self, msg) -> None:
        msg = msg.with_header(Header(self.bus.instance, next(self.bus._reply_seq), self.bus.clock(), msg.header.cause))
        data = encode(msg)
        self._finish("reply", data, lambda: self._q.reply(self._q.key_expr, data, encoding=encoding_of(msg)))

    def reply_error(self, text: str, kind: str = "error", cause=()) -> None:
        """`cause`: the Header.cause of the service's ErrorReply (service.Causes), kept for replay."""
        data = encode(ErrorReply(error=text, kind=kind).with_header(
            Header(self.bus.instance, next(self.bus._reply_seq), self.bus.clock(), cause)))
        self._finish("error", data, lambda: self._q.reply_err(data, encoding=encoding_for(ErrorReply.SCHEMA,
                                                                                            ErrorReply.VERSION)))

    def _finish(self, role: str, data: bytes, send: Callable) -> None:
        if self.replied:
            raise RuntimeError(f"query on {self.topic} answered twice")
        self.replied = True
        try:
            send()
        finally:
            self._q.drop()  # finalise now, or the caller waits for its full timeout
        self.bus.trace(self.topic, role, self.request_header, data)


class Bus:
    """One zenoh session, namespaced by robot, with typed publish/subscribe and query/reply."""

    def __init__(self, cfg: BusConfig | None = None, instance: str | None = None,
                 clock: Callable[[], int] = time.time_ns, session: zenoh.Session | None = None):
        self.cfg = cfg or BusConfig()
        self.instance = instance or uuid.uuid4().hex[:12]
        self.clock = clock
        self.session = session or open_session(self.cfg)
        self.prefix = f"sculptbot/{self.cfg.robot}"
        self._query_seq = itertools.count(1)
        self._reply_seq = itertools.count(1)
        self._trace_pubs: dict[str, Publisher] = {}
        self._trace_lock = threading.Lock()
        self._declared: list = []
        self._live: set | None = None  # liveliness tokens seen, once live_services() is first called
        self._live_setup = threading.Lock()
        _OPEN.add(self)

    # ----------------------------------------------------------------------------------- keys
    def key(self, topic: str) -> str:
        return f"{self.prefix}/{topic}"

    def topic_of(self, key: str) -> str:
        return key[len(self.prefix) + 1:] if key.startswith(self.prefix + "/") else key

    # ----------------------------------------------------------------------------------- pub/sub
    def publisher(self, topic: str | Topic, cls: type | None = None, retained: bool = False) -> Publisher:
        """retained=True: a zenoh-ext advanced publisher that keeps its last sample for late joiners. A typed
        Topic (ports.py) brings its type and retention."""
        if isinstance(topic, Topic):
            topic, cls, retained = topic.topic, cls or topic.type, retained or topic.retained
        pub = Publisher(self, topic, cls, retained)
        self._declared.append(pub)
        return pub

    def subscribe(self, topic: str | Topic, callback: Callable, cls: type | None = None, raw: bool = False,
                  history: bool = False):
        """callback(msg) per sample; with raw=True, callback(topic, payload_bytes). Runs on zenoh's thread:
        keep it short (enqueue and return), or the session's receive path stalls. history=True: a zenoh-ext
        advanced subscriber that first gets what retained publishers (service.Output retained) cached. A typed
        Topic (ports.py) brings its type."""
        if isinstance(topic, Topic):
            topic, cls = topic.topic, cls if cls is not None or raw else topic.type
        def on_sample(sample: zenoh.Sample):
            payload = sample.payload.to_bytes()
            if raw:
                callback(self.topic_of(str(sample.key_expr)), payload)
                return
            try:
                msg = decode(payload, expect=cls)
            except MessageError as exc:
                log.warning("dropping malformed message on %s: %s", sample.key_expr, exc)
                return
            callback(msg)
        if history:
            sub = zenoh.ext.declare_advanced_subscriber(
                self.session, self.key(topic), on_sample,
                history=zenoh.ext.HistoryConfig(detect_late_publishers=True))
        else:
            sub = self.session.declare_subscriber(self.key(topic), on_sample)
        self._declared.append(sub)
        return sub

    # ----------------------------------------------------------------------------------- queries
    def queryable(self, topic: str, on_query: Callable[[IncomingQuery], None]):
        """on_query(IncomingQuery) runs on zenoh's thread; it may hand the query to another thread, which must
        then reply (or reply_error)."""
        qbl = self.session.declare_queryable(self.key(topic), lambda q: on_query(IncomingQuery(self, topic, q)))
        self._declared.append(qbl)
        return qbl

    def serve(self, topic: str, handler: Callable, request_cls: type | None = None):
        """A queryable answering on zenoh's thread: handler(request) -> reply message. Errors become replies."""
        def on_query(q: IncomingQuery):
            try:
                q.reply(handler(q.decode(request_cls)))
            except MessageError as exc:
                q.reply_error(f"bad request on {topic}: {exc}", "bad_request")
            except Exception as exc:  # the service stays up; the caller learns why
                log.exception("query handler on %s failed", topic)
                q.reply_error(f"{type(exc).__name__}: {exc}", "failed")
        return self.queryable(topic, on_query)

    def query(self, topic: str | Endpoint, request, reply_cls: type | None = None, timeout: float = 5.0):
        """Send a typed request; return the typed reply. Raises QueryError for an error reply or no reply.

        A session that has just opened may not know the route to a queryable yet, and zenoh then returns
        no reply at once: such a query is re-sent until `timeout` has passed. From MISSING_AFTER_S on, it
        fails at once ("missing") when no one is left to answer (_ServerWatch): no service holds a liveliness
        token on this robot namespace (a wrong --robot, or no cell running), none serves the topic, or the
        instances that served it when the query was sent have gone (killed, restarted: their query is lost),
        instead of waiting out a long timeout. topic: a
        name (`key?a=b`: with selector parameters, which the queryable may read), or a typed Endpoint (ports.py:
        then its reply type unless reply_cls is given)."""
        if isinstance(topic, Endpoint):
            topic, reply_cls = topic.topic, reply_cls or topic.reply
        topic, _, parameters = topic.partition("?")   # "key?a=b": selector parameters ride with the key
        selector = self.key(topic) + (f"?{parameters}" if parameters else "")
        req = request.with_header(Header(self.instance, next(self._query_seq), self.clock(), request.header.cause))
        payload = encode(req)
        start = time.monotonic()
        deadline = start + timeout
        watch = _ServerWatch(self, topic, start)

        def failed(text: str, kind: str) -> QueryError:
            # No reply came, so no queryable traced one: say on the trace key what this query got, so that a
            # recording holds it and a replayed service's query fails the same way (replay_check.py).
            try:
                self.trace(topic, "failed", req.header, encode(ErrorReply(error=text, kind=kind).with_header(
                    Header(self.instance, 0, self.clock(), req.header.cause))))
            except Exception as exc:   # a closing session: the caller still learns why its query failed
                log.debug("could not trace the failed query on %s: %s", topic, exc)
            return QueryError(text, kind)
        while True:
            # The replies come through a queue, so that a long wait can look up between them whether anyone
            # is left to answer (a killed cell: its queries would otherwise wait out their whole timeout).
            replies: queue.SimpleQueue = queue.SimpleQueue()
            self.session.get(selector, payload=payload, encoding=encoding_of(req),
                             timeout=max(deadline - time.monotonic(), 0.01),
                             handler=zenoh.handlers.Callback(lambda r, q=replies: q.put(r),
                                                             lambda q=replies: q.put(None)))
            while True:
                try:
                    reply = replies.get(timeout=min(CHECK_EVERY_S, max(deadline - time.monotonic(), 0.01)))
                except queue.Empty:
                    problem = watch.problem(pending=True)
                    if problem:
                        raise failed(problem, "missing") from None
                    continue
                if reply is None:   # every queryable has answered, or zenoh's timeout has passed
                    break
                if reply.ok is not None:
                    return decode(reply.ok.payload.to_bytes(), expect=reply_cls)
                try:
                    err = decode(reply.err.payload.to_bytes(), expect=ErrorReply)
                except MessageError:
                    text = reply.err.payload.to_bytes().decode(errors="replace")
                    if text == "Timeout":   # zenoh's own: a queryable got it and had not answered by the timeout
                        raise failed(f"no reply on {self.key(topic)} within {timeout} s: the service has the "
                                     "query and had not answered (it may still be working on it)", "timeout") from None
                    raise QueryError(text) from None
                raise QueryError(err.error, err.kind)
            if deadline - time.monotonic() < 0.05:
                raise failed(f"no reply on {self.key(topic)} within {timeout} s (is the service running?)", "timeout")
            problem = watch.problem(pending=False)   # no route yet (a session just opened), or no one serves it
            if problem:
                raise failed(problem, "missing")
            time.sleep(0.05)

    def service_infos(self, timeout: float = 1.0) -> list[ServiceInfo]:
        """The ServiceInfo of each live service, as each answers for itself on its own key (one get, to every
        queryable, unconsolidated; sculptbot/runtime/live.py run_live answers it)."""
        infos = []
        for reply in self.session.get(self.key(f"{INFO}/*/*"), target=zenoh.QueryTarget.ALL,
                                      consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout):
            if reply.ok is None:
                continue
            try:
                infos.append(decode(reply.ok.payload.to_bytes(), expect=ServiceInfo))
            except MessageError:
                continue
        return infos

    def serving(self, topic: str, timeout: float = 1.0) -> list[str] | None:
        """The live services whose ServiceInfo declares queryable `topic` (None if no info could be read)."""
        infos = self.service_infos(timeout)
        return [i.service for i in infos if topic in (i.queryables or {}).values()] if infos else None

    # ----------------------------------------------------------------------------------- runtime keys
    def trace(self, topic: str, role: str, request_header: Header, payload: bytes) -> None:
        with self._trace_lock:
            pub = self._trace_pubs.get(topic)
            if pub is None:
                pub = self._trace_pubs[topic] = self.publisher(f"{TRACE}/{topic}", QueryTrace)
            pub.put(QueryTrace(key=topic, role=role, request_source=request_header.source,
                                           request_seq=request_header.seq, payload=payload))

    def keep(self, declared):
        """Hold a zenoh declaration made on self.session (a raw queryable, a subscriber): undeclared by close()."""
        self._declared.append(declared)
        return declared

    def liveliness_token(self, service: str):
        token = self.session.liveliness().declare_token(self.key(f"{LIVE}/{service}/{self.instance}"))
        self._declared.append(token)
        return token

    def live_services(self, timeout: float = 1.0) -> list[tuple[str, str]]:
        """(service, instance) for every liveliness token under this robot.

        Kept current by a liveliness subscriber (declared on the first call, with history), because a
        liveliness get alone sometimes answers empty at once with zenoh 1.10.2 (seen about one call in
        five); the first call also asks with a get, and waits up to `timeout` for the answers."""
        with self._live_setup:   # one thread sets it up; the others wait for it filled, not an empty set
            if self._live is None:
                live: set = set()

                def on_token(sample: zenoh.Sample):
                    parts = self.topic_of(str(sample.key_expr)).split("/")
                    if len(parts) == 3:
                        with self._trace_lock:
                            (live.add if sample.kind == zenoh.SampleKind.PUT else live.discard)((parts[1], parts[2]))
                self._declared.append(self.session.liveliness().declare_subscriber(
                    self.key(f"{LIVE}/**"), on_token, history=True))
                for reply in self.session.liveliness().get(self.key(f"{LIVE}/**"), timeout=timeout):
                    if reply.ok is not None:
                        on_token(reply.ok)
                self._live = live
        with self._trace_lock:
            return sorted(self._live)

    def live_services_heard(self, within_s: float = 3.0) -> list[tuple[str, str]]:
        """live_services, where an empty answer is taken only after this session has had `within_s` to hear
        the tokens: a fresh session's first answer can be empty before its router has told it anything (a
        launch then took a served namespace for a free one). For decisions on "no one is there"."""
        deadline = time.monotonic() + within_s
        while True:
            live = self.live_services(timeout=min(1.0, within_s))
            if live or time.monotonic() >= deadline:
                return live
            time.sleep(0.1)

    def reached(self) -> bool:
        """Whether this session is connected to a router or a peer now (what `sculptbot status` checks)."""
        info = self.session.info
        return bool(list(info.routers_zid()) or list(info.peers_zid()))

    def close(self) -> None:
        for d in reversed(self._declared):
            try:
                d.undeclare()
            except Exception:
                pass
        self._declared.clear()
        _OPEN.discard(self)
        self.session.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
