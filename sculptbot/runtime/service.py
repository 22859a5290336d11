"""One way to write a service.

A service declares its inputs (subscriptions), outputs (publications) and queryables; each input and
queryable carries its own handler (`Input(TOPIC, handler=self.on_trigger)`, `Queryable(ENDPOINT,
self.plan)`), so nothing dispatches on port names. It never touches the bus itself: it gets a Context with `publish`, `query` and `now_ns`. The same
handlers then run three ways:

- live (`run_live`, sculptbot/runtime/live.py): one event loop over a queue the zenoh callbacks fill, heartbeats, liveliness, signals;
- in tests (`Harness`): feed messages and queries by hand, collect outputs, no bus at all;
- in `replay --check`: fed from a recording, with the recording's clock.

`ctx.now_ns` is event time: the publish time of the message or query being handled (the tick time for
ticks). Services that want to be replayable take time and random seeds from their inputs only.
"""
from __future__ import annotations

import dataclasses
import logging
import threading
import time
import traceback
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import Any, Callable, ClassVar

from sculptbot.runtime import config_types
from sculptbot.runtime.bus import RETAINED, QueryError
from sculptbot.runtime.messages import Header, MessageError, decode, encode
from sculptbot.runtime.ports import Endpoint, Topic
from sculptbot.runtime.schemas import ErrorReply, RetainedRequest

RESTORE_TIMEOUT_S = 1.5  # how long a starting service waits for the custodian (none: a fresh start)
# Set by `up` (launch.py): a file the event loop touches at each heartbeat once serving, so that `up` can tell
# a hung service (its token alive, its loop stuck) from a busy one and restart it.
WATCHDOG_ENV = "SCULPTBOT_WATCHDOG_FILE"
QUERY_WAIT_GRACE_S = 3.0   # while a handler waits on a query, a beat each second says it is busy this much longer


def retained_selector(topic: str, cls) -> str:
    """What a starting service asks the custodian (custodian.py) for the last `cls` state on `topic`."""
    schema = getattr(cls, "SCHEMA", "")
    return f"{RETAINED}/{topic}" + (f"?schema={schema}" if schema else "")


def _from_topic(port, fields: tuple[str, ...]) -> None:
    """Input(TOPIC) / Output(TOPIC): take the topic name and types of a typed Topic (ports.py)."""
    if isinstance(port.topic, Topic):
        typed = port.topic
        for name in fields:
            object.__setattr__(port, name, getattr(typed, name))


# A handler: a callable, or the name of a method of the service (for class-level port declarations).
Handler = Callable | str


@dataclass(frozen=True)
class Input:
    """A subscription: a topic name and its type, or a typed Topic (sculptbot/interfaces/topics.py), and
    its handler, called as handler(ctx, msg)."""
    topic: str
    type: type | None = None
    handler: Handler | None = None
    retained: bool = False   # a service's live state (a retained Output's topic): its last one is had on subscribing
    # Live, keep only the newest message not yet handled: a handler slower than the stream (a viewer's
    # camera frames) skips to the latest instead of queueing without bound. Skips are counted in the heartbeat.
    latest_only: bool = False

    def __post_init__(self):
        _from_topic(self, ("topic", "type", "retained"))


@dataclass(frozen=True)
class Queryable:
    """A served endpoint (sculptbot/runtime/ports.py Endpoint) and its handler, called as
    handler(ctx, request); it returns the endpoint's reply type, or a Pending, or raises Refused."""
    endpoint: Endpoint
    handler: Handler

    @property
    def topic(self) -> str:
        return self.endpoint.topic

    @property
    def request(self) -> type | None:
        return self.endpoint.request

    @property
    def reply(self) -> type | None:
        return self.endpoint.reply


@dataclass(frozen=True)
class Output:
    """`retained`: the output carries the service's live state (its topic ends in "/state"). Live, it is
    published with a zenoh-ext cache, so late joiners get the last one; the custodian (custodian.py) keeps it,
    and a restarted instance gets it back at start (Service.restore) without anyone re-sending it."""
    topic: str
    type: type | None = None
    retained: bool = False

    def __post_init__(self):
        _from_topic(self, ("topic", "type", "retained"))
        if self.retained and not self.topic.endswith("/state"):
            raise ValueError(f"a retained output's topic ends in '/state' (the custodian's key), not {self.topic!r}")


class Refused(Exception):
    """Raise from a handler to refuse a request with a clear reason (becomes an error reply)."""

    def __init__(self, text: str, kind: str = "bad_request"):
        super().__init__(text)
        self.kind = kind


class Stopping(Refused):
    """What a handler's query raises once its service has been told to stop (sculptbot/runtime/live.py): the
    handler ends there, and its caller gets an "unavailable" error reply, which it may ask the next instance."""

    def __init__(self, text: str):
        super().__init__(text, kind="unavailable")


class Pending:
    """Return this from a query handler to answer later (from a worker thread): the event loop stays free, so the
    service can refuse or serve other requests meanwhile. The reply is `future`'s result (or its exception,
    which becomes an error reply)."""

    def __init__(self, future):
        self.future = future


class Service:
    """Base class. Subclasses set `kind`, a `Config` dataclass, and the port dicts (in __init__ when the
    topics depend on the config)."""
    kind: ClassVar[str] = "service"
    replayable: ClassVar[bool] = True  # outputs are a function of inputs: `replay --check` applies

    @dataclass
    class Config:
        pass

    inputs: dict[str, Input] = {}
    outputs: dict[str, Output] = {}
    queryables: dict[str, Queryable] = {}
    tick_period_s: float | None = None  # on_tick is called this often in live mode
    heartbeat_period_s: float = 1.0

    def __init__(self, config=None, name: str | None = None):
        self.config = config if config is not None else self.Config()
        self.name = name or self.kind
        self.log = logging.getLogger(f"sculptbot.{self.name}")
        self.start_problem = ""   # why run_live returned 1 (refused, or its start failed): `sculptbot run` says it

    # Lifecycle hooks: override what the service needs (message and query handlers sit on their ports).
    def start(self, ctx: "Context") -> None: ...
    def on_tick(self, ctx: "Context") -> None: ...
    def stop(self, ctx: "Context") -> None: ...
    def restore(self, ctx: "Context", output: str, state) -> None:
        """After start, for each retained output: adopt `state`, the last one the previous instance published
        (the custodian kept it), or with None (nothing kept: a fresh start) publish the fresh state. Either
        way publish it: until then the custodian still holds the previous instance's, which a crash between
        start and restore must not lose."""

    def health(self) -> tuple[str, dict]:
        """(state, details) for the heartbeat; "degraded" when something is wrong but serving goes on."""
        return "running", {}

    @classmethod
    def check_config(cls, config: dict, name: str | None = None) -> "Service.Config":
        """The Config of a config mapping (a launch file's, --set's), or a ValueError naming every key Config
        lacks, or the first value of the wrong kind or range (sculptbot/runtime/config_types.py). `name` is
        the instance's (`--name`, a launch entry's `name:`), for a Config that takes its own name from it (the
        camera's); others ignore it."""
        fields = {f.name for f in dataclasses.fields(cls.Config)}
        unknown = set(config) - fields
        if unknown:
            raise ValueError(f"{cls.kind}: unknown config keys {sorted(unknown)} (known: {sorted(fields)})")
        return config_types.build(cls.kind, cls.Config, dict(config))

    @classmethod
    def from_config_dict(cls, config: dict | None, name: str | None = None) -> "Service":
        """The service `sculptbot run` starts: its config checked in form and on this machine."""
        return cls(cls.checked_here(cls.check_config(config or {}, name=name)), name=name)

    @classmethod
    def checked_here(cls, checked):
        """`checked`, once its Config's `check_here()`, where it has one, found nothing this machine lacks (a
        file the config names, the model's GPU: config_types.NotHere, named as check_config's errors are).
        check_config alone judges the form: a config may be checked for another machine."""
        try:
            getattr(checked, "check_here", lambda: None)()
        except ValueError as exc:
            raise config_types._named(exc, f"{cls.kind}: config {exc}") from None
        return checked

    def config_dict(self) -> dict:
        return dataclasses.asdict(self.config)

    def file_digests(self) -> dict:
        """{config key: sha256} of the files the config names whose bytes the recording does not hold (the
        model's weights): ServiceInfo.files, which `replay --check` compares with the files it would load."""
        return {}


class Context:
    """What a handler may do: publish declared outputs, query other services, read event time."""

    def __init__(self, service: Service, publish: Callable, query: Callable, post: Callable | None = None):
        self.service = service
        self._publish, self._query = publish, query
        self._post = post
        self._busy: Callable[[float], None] | None = None   # run_live's: tells `up`'s watchdog
        self.now_ns = 0
        self.log = service.log
        self.causes = Causes()

    def busy(self, seconds: float) -> None:
        """The handler now running will keep the event loop from beating for up to `seconds` more (a long
        simulation): `up`'s watchdog (launch.py) adds that much before it takes the silence for a hang.
        A query says so by itself, second by second while it waits."""
        if self._busy is not None:
            self._busy(seconds)

    def post(self, fn: Callable[["Context"], None]) -> None:
        """Run fn(ctx) on the service's event-loop thread, in order with its other events. For work that
        another thread (a driver callback) hands over and that must run where the handlers run (Taichi,
        for one, compiles kernels only on the thread that initialised it). Without a loop, runs it now."""
        if self._post is None:
            fn(self)
        else:
            self._post(fn)

    def publish(self, output: str, msg) -> None:
        if output not in self.service.outputs:
            raise KeyError(f"{self.service.kind} has no declared output {output!r}")
        self._publish(output, self.causes.stamp(msg))

    def query(self, topic: str | Endpoint, request, reply_cls: type | None = None, timeout: float = 10.0):
        """topic: a name, or a typed Endpoint (then its reply type unless reply_cls is given)."""
        if isinstance(topic, Endpoint):
            topic, reply_cls = topic.topic, reply_cls or topic.reply
        request = self.causes.mark(request)
        if self._busy is None:
            return self._query(topic, request, reply_cls, timeout)
        # Waiting on another service is not a hang of this one: a thread says so every second while the query
        # waits. Not the whole timeout up front: a process stopped mid-query would then be spared minutes.
        waited = threading.Event()

        def still_waiting():   # ends with the query's own timeout: a query stuck past it shields nothing
            until = time.monotonic() + timeout
            while not waited.wait(1.0) and time.monotonic() < until:
                self.busy(QUERY_WAIT_GRACE_S)
        self.busy(QUERY_WAIT_GRACE_S)
        beat = threading.Thread(target=still_waiting, name="watchdog-query-wait", daemon=True)
        beat.start()
        try:
            return self._query(topic, request, reply_cls, timeout)
        finally:
            waited.set()


class Causes:
    """What an instance handled since it last emitted: stamped on each output and reply as Header.cause.

    Every event the Runner handles is noted (an input message by its publisher and sequence number, a query
    by its requester and request number, start, a tick by its time); each emission takes the events noted
    since the previous one, numbered. So the emissions of one instance, in order, list exactly the events it
    handled up to its last emission, which `replay --check` feeds it again (see replay.py). Consecutive
    messages of one publisher on one input are one run, so a steady stream costs one entry per emission."""

    def __init__(self):
        self.emitted = 0
        self.events: list[list] = []
        self._lock = threading.Lock()  # a worker thread may publish while the loop notes an event

    def note(self, port: str, source: str, seq: int) -> None:
        with self._lock:
            last = self.events[-1] if self.events else None
            if (last is not None and last[0] == port and last[1] == source and last[3] + 1 == seq
                    and not port.startswith("@")):  # "@tick" and the like carry a time, not a sequence
                last[3] = seq
            else:
                self.events.append([port, source, seq, seq])

    def mark(self, request):
        """An outgoing request, stamped [n, []]: made before emission n (it consumes no events). replay --check
        uses it to find the request a stretch it could not feed ends at."""
        with self._lock:
            return request.with_header(Header(cause=[self.emitted + 1, []]))

    def stamp(self, msg):
        with self._lock:
            self.emitted += 1
            cause, self.events = [self.emitted, self.events], []
        return msg.with_header(Header(cause=cause))


class Runner:
    """Decodes inputs, calls handlers, turns every failure into an error count and (for queries) an error
    reply. Shared by the live loop, the test harness and replay checking."""

    def __init__(self, service: Service, publish: Callable, query: Callable, post: Callable | None = None):
        self.service = service
        self.ctx = Context(service, publish, query, post)
        self.handled = self.errors = 0
        self.last_error = ""
        # Every input and queryable names its handler: checked here, so a service missing one fails to start.
        self._handlers = {**{name: self._resolve(f"input {name!r}", port) for name, port in service.inputs.items()},
                          **{f"?{name}": self._resolve(f"queryable {name!r}", port)
                             for name, port in service.queryables.items()}}

    def _resolve(self, what: str, port) -> Callable:
        if not isinstance(port, (Input, Queryable)):
            wanted = "Queryable(ENDPOINT, handler)" if isinstance(port, Endpoint) or what.startswith("queryable") \
                else "Input(TOPIC, handler=...)"
            raise TypeError(f"{self.service.kind}: {what} must be declared as {wanted}, got {type(port).__name__}")
        handler = port.handler
        if isinstance(handler, str):
            handler = getattr(self.service, handler, None)
        if not callable(handler):
            raise TypeError(f"{self.service.kind}: {what} ({port.topic}) declares no callable handler "
                            f"(got {port.handler!r})")
        return handler

    def _fail(self, text: str) -> None:
        self.errors += 1
        self.last_error = text
        self.service.log.error(text)

    def start(self, now_ns: int) -> None:
        """For each retained output, the last state of the previous instance from the custodian (an ordinary
        outgoing query: a recording holds its answer, so replay restores the same), asked before
        service.start, whose own first state would replace it; then service.start, then service.restore (with
        None when nothing was kept)."""
        self.ctx.now_ns = now_ns
        self.ctx.causes.note("@start", "", now_ns)
        kept = {}
        for name, out in self.service.outputs.items():
            if not out.retained:
                continue
            try:
                kept[name] = self.ctx.query(retained_selector(out.topic, out.type),
                                            RetainedRequest(service=self.service.name, topic=out.topic),
                                            out.type, timeout=RESTORE_TIMEOUT_S)
            except QueryError as exc:  # none kept ("none"), or no custodian on this bus: a fresh start
                if exc.kind == "none":
                    self.service.log.debug("no retained %s: %s", out.topic, exc)
                elif exc.kind in ("timeout", "missing"):   # said: after a restart, this is where state is lost
                    self.service.log.info("no custodian answered for %s within %.1f s: starting without a kept "
                                          "state", out.topic, RESTORE_TIMEOUT_S)
                else:
                    self.service.log.warning("no retained %s: %s", out.topic, exc)
            except MessageError as exc:   # what the custodian kept is not this output's state: start fresh
                self.service.log.warning("not restoring %s: the kept state is not a %s (%s); starting fresh",
                                         out.topic, out.type.__name__, exc)
        self.service.start(self.ctx)
        for name, out in self.service.outputs.items():
            if not out.retained:
                continue
            if name not in kept:
                self.service.restore(self.ctx, name, None)
                continue
            self.service.log.warning("restoring %s from the previous instance (kept by the custodian)", out.topic)
            try:
                self.service.restore(self.ctx, name, kept[name])
            except Exception as exc:   # a kept state this instance cannot adopt must not stop every restart
                self._fail(f"the kept {out.topic} could not be restored ({type(exc).__name__}: {exc}); "
                           f"starting without it\n{traceback.format_exc()}")
                self.service.restore(self.ctx, name, None)

    def message(self, name: str, payload: bytes) -> None:
        spec = self.service.inputs[name]
        try:
            msg = decode(payload, expect=spec.type)
        except MessageError as exc:
            self._fail(f"malformed message on input {name!r} ({spec.topic}): {exc}")
            return
        self.ctx.now_ns = msg.header.stamp_ns
        self.ctx.causes.note(name, msg.header.source, msg.header.seq)
        try:
            self._handlers[name](self.ctx, msg)
            self.handled += 1
        except Refused as exc:  # the message was refused for a reason the service gave: counted, no traceback
            self.errors += 1
            self.last_error = f"{name}: {exc}"
            self.service.log.error("refused a message on %r: %s", name, exc)
        except Exception as exc:
            self._fail(f"handling {name!r} failed: {type(exc).__name__}: {exc}\n{traceback.format_exc()}")

    def query(self, name: str, payload: bytes):
        """Returns the reply message, or an ErrorReply."""
        spec = self.service.queryables[name]
        try:
            request = decode(payload, expect=spec.request)
        except MessageError as exc:
            self._fail(f"malformed request on {name!r} ({spec.topic}): {exc}")
            return ErrorReply(error=f"bad request on {spec.topic}: {exc}", kind="bad_request")
        self.ctx.now_ns = request.header.stamp_ns
        self.ctx.causes.note(f"?{name}", request.header.source, request.header.seq)
        return self._answer(name, lambda: self._handlers[f"?{name}"](self.ctx, request))

    def resolve(self, name: str, pending: Pending):
        """The reply of a finished Pending (or an ErrorReply for its exception)."""
        return self._answer(name, pending.future.result)

    def _answer(self, name: str, produce: Callable):
        """Run a handler (or collect a worker's result) and turn it into a reply: the declared reply type,
        a Pending to answer later, or an ErrorReply (a refusal, or any failure, which is also counted)."""
        spec = self.service.queryables[name]
        try:
            reply = produce()
            if isinstance(reply, Pending):
                return reply
            if spec.reply is not None and not isinstance(reply, spec.reply):
                raise TypeError(f"handler returned {type(reply).__name__}, declared {spec.reply.__name__}")
            self.handled += 1
        except Refused as exc:   # answered with the reason; logged too, as a refused message is
            self.errors += 1
            self.last_error = str(exc)
            self.service.log.warning("refused a query on %r (%s): %s", name, exc.kind, exc)
            reply = ErrorReply(error=str(exc), kind=exc.kind)
        except Exception as exc:
            self._fail(f"query {name!r} failed: {type(exc).__name__}: {exc}\n{traceback.format_exc()}")
            reply = ErrorReply(error=f"{type(exc).__name__}: {exc}", kind="failed")
        return self.ctx.causes.stamp(reply)

    def unsendable(self, name: str, reply, exc: Exception) -> ErrorReply:
        """The error reply for a reply that cannot be encoded (an int beyond 64 bits, an array of str): counted,
        so that one query fails and the service goes on."""
        text = f"query {name!r}: its {type(reply).__name__} could not be encoded: {type(exc).__name__}: {exc}"
        self._fail(text)
        return ErrorReply(error=text, kind="failed").with_header(Header(cause=reply.header.cause))

    def tick(self, now_ns: int) -> None:
        self.ctx.now_ns = now_ns
        self.ctx.causes.note("@tick", "", now_ns)
        try:
            self.service.on_tick(self.ctx)
        except Exception as exc:
            self._fail(f"tick failed: {type(exc).__name__}: {exc}\n{traceback.format_exc()}")

    def call(self, fn: Callable, now_ns: int) -> None:
        """Run work posted with ctx.post."""
        self.ctx.now_ns = now_ns
        self.ctx.causes.note("@call", "", now_ns)
        try:
            fn(self.ctx)
        except Exception as exc:
            self._fail(f"posted work failed: {type(exc).__name__}: {exc}\n{traceback.format_exc()}")


# --------------------------------------------------------------------------------------------- registry

def service_kinds() -> dict[str, Any]:
    return {ep.name: ep for ep in entry_points(group="sculptbot.services")}


def load_service_class(kind: str) -> type[Service]:
    kinds = service_kinds()
    if kind not in kinds:
        raise KeyError(f"unknown service kind {kind!r}; installed kinds: {sorted(kinds)}")
    return kinds[kind].load()


# --------------------------------------------------------------------------------------------- testing

class Harness:
    """Run a service's logic with no bus: feed it messages and queries, collect what it publishes.

    Messages go through the real codec (encoded, then decoded by the Runner) so tests see what the bus
    would deliver. `responders` answer the service's own outgoing queries: {topic: fn(request) -> reply}."""

    def __init__(self, service: Service, responders: dict[str, Callable] | None = None, start_ns: int = 1):
        self.service = service
        self.responders = responders or {}
        self.outputs: list[tuple[str, Any]] = []
        self._seq: dict[str, int] = {}
        self.now_ns = start_ns
        self.runner = Runner(service, self._publish, self._query)
        self.runner.start(start_ns)

    def _publish(self, output: str, msg) -> None:
        self._seq[output] = self._seq.get(output, 0) + 1
        # Through the codec and back, as a subscriber would see it.
        msg = decode(encode(msg.with_header(Header("harness", self._seq[output], self.runner.ctx.now_ns))))
        self.outputs.append((output, msg))

    def _query(self, topic, request, reply_cls, timeout):
        topic = topic.partition("?")[0]   # a selector's parameters (retained_selector's schema) aside
        if topic not in self.responders:
            raise QueryError(f"no responder for {topic} in this harness", "timeout")
        reply = self.responders[topic](decode(encode(request)))
        if isinstance(reply, ErrorReply):
            raise QueryError(reply.error, reply.kind)
        return reply

    def _stamp(self, msg, at_ns):
        self.now_ns = at_ns if at_ns is not None else self.now_ns + 1
        return msg.with_header(Header("test", 0, self.now_ns))

    def send(self, name: str, msg, at_ns: int | None = None) -> list:
        """Deliver one message to input `name`; return what the service published in response."""
        return self.send_raw(name, encode(self._stamp(msg, at_ns)))

    def send_raw(self, name: str, payload: bytes) -> list:
        before = len(self.outputs)
        self.runner.message(name, payload)
        return self.outputs[before:]

    def query(self, name: str, request, at_ns: int | None = None, wait: bool = True):
        """Send a query; return the reply (an ErrorReply when refused or failed)."""
        return self.query_raw(name, encode(self._stamp(request, at_ns)), wait)

    def query_raw(self, name: str, payload: bytes, wait: bool = True):
        """With wait=False a deferred (Pending) answer is returned as is, to test concurrent requests."""
        reply = self.runner.query(name, payload)
        if isinstance(reply, Pending):
            if not wait:
                return reply
            reply = self.runner.resolve(name, reply)
        try:
            data = encode(reply)
        except Exception as exc:
            data = encode(self.runner.unsendable(name, reply, exc))
        return decode(data)

    def tick(self, at_ns: int | None = None) -> list:
        before = len(self.outputs)
        self.now_ns = at_ns if at_ns is not None else self.now_ns + 1
        self.runner.tick(self.now_ns)
        return self.outputs[before:]
