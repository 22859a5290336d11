"""A service live on the bus (`run_live`): one event loop over a queue that zenoh's callbacks fill.

The steps, in order (each a function below):
1. announce: answer info queries with this instance's claim, and refuse to start if a twin already holds
   one of its queryables or outputs (sculptbot/runtime/port_conflicts.py);
2. declare ports: publishers, subscriptions (latest_only inputs keep only their newest payload) and
   queryables, each of which only puts an event on the queue;
3. start the service, heartbeat, take a liveliness token;
4. serve: one thread takes events in arrival order and runs their handlers (sculptbot/runtime/service.py's
   Runner), beats, ticks, and touches `up`'s watchdog file, until SIGINT/SIGTERM or `stop`.
"""
from __future__ import annotations

import os
import queue
import socket
import threading
import time

import zenoh

from sculptbot.runtime.bus import HEARTBEAT, INFO, Bus, BusConfig, LinkWatch, encoding_of
from sculptbot.runtime.messages import Header, encode
from sculptbot.runtime.port_conflicts import claimed_before, conflicts, live_infos
from sculptbot.runtime.schemas import ErrorReply, Heartbeat, ServiceInfo
from sculptbot.runtime.service import WATCHDOG_ENV, Pending, Runner, Service, Stopping
from sculptbot.runtime.signals import on_stop_signal


def _watchdog_beat(path: str | None, busy_for: float = 0.0) -> None:
    """Replace the watchdog file (whole: `up` never reads a half-written one); its text: for how many more
    seconds, from now, a running handler said it would be busy. A duration, not a time: clock steps do not
    move it."""
    if path:
        tmp = f"{path}.{threading.get_ident()}.tmp"   # one per thread: a worker's query may beat too
        try:
            with open(tmp, "w") as fh:
                fh.write(f"{busy_for:.3f}" if busy_for > 0 else "")
            os.replace(tmp, path)
        except OSError:   # `up` gone or its folder removed: nobody to tell, keep serving
            pass


class _Newest:
    """The newest unhandled payload of each latest_only input: one event on the loop's queue per input
    at most, whatever the rate (zenoh's threads put, the loop takes)."""

    def __init__(self, events: queue.SimpleQueue):
        self.events, self.payloads, self.skipped = events, {}, {}
        self.lock = threading.Lock()

    def put(self, name: str, payload: bytes) -> None:
        with self.lock:
            waiting = name in self.payloads
            self.payloads[name] = payload
            if waiting:
                self.skipped[name] = self.skipped.get(name, 0) + 1
        if not waiting:
            self.events.put(("newest", name))

    def take(self, name: str) -> bytes:
        with self.lock:
            return self.payloads.pop(name)


def _announce(service: Service, bus: Bus) -> ServiceInfo | None:
    """Answer info queries from now on; None when a twin already serves one of this service's ports."""
    info = ServiceInfo(service=service.name, kind=service.kind, instance=bus.instance,
                       config=service.config_dict(),
                       inputs={n: i.topic for n, i in service.inputs.items()},
                       outputs={n: o.topic for n, o in service.outputs.items()},
                       queryables={n: q.topic for n, q in service.queryables.items()},
                       pid=os.getpid(), host=socket.gethostname(), files=service.file_digests() or None)
    # The info is answered from now on, stamped with this claim's time: of two twins starting at once, each
    # sees the other's claim and the later one is refused (sculptbot/runtime/port_conflicts.py).
    claim = info.with_header(Header(bus.instance, 0, bus.clock()))
    info_key = bus.key(f"{INFO}/{service.name}/{bus.instance}")
    info_bytes = encode(claim)

    def answer_info(q: zenoh.Query):  # late recorders ask for the info they missed
        q.reply(info_key, info_bytes, encoding=encoding_of(info))  # our own key: replies to a wildcard get are told apart by key
        q.drop()
    bus.keep(bus.session.declare_queryable(info_key, answer_info))

    queryables = [q.topic for q in service.queryables.values()]
    outputs = [o.topic for o in service.outputs.values()]
    # Only queryables and outputs are exclusive: a service with neither (a viewer) starts without asking.
    taken = conflicts(service.name, queryables, outputs, claimed_before(claim, live_infos(bus))) \
        if queryables or outputs else []
    if taken:   # before any port is declared: a refused twin never answers a query or publishes
        service.start_problem = f"refused on robot namespace {bus.cfg.robot!r}: {'; '.join(taken)}"
        service.log.error("%s refused to start on robot namespace %r: %s. Two would split its queries or "
                          "interleave its messages; stop the other, or start this one with another --robot",
                          service.name, bus.cfg.robot, "; ".join(taken))
        return None
    return info


def _declare_ports(service: Service, bus: Bus, events: queue.SimpleQueue, newest: _Newest) -> dict:
    """The service's publishers by output name; every subscription and queryable only queues an event."""
    pubs = {name: bus.publisher(out.topic, out.type, retained=out.retained) for name, out in service.outputs.items()}
    for name, inp in service.inputs.items():   # a retained topic's last state comes first (zenoh-ext cache)
        deliver = ((lambda _topic, payload, name=name: newest.put(name, payload)) if inp.latest_only else
                   (lambda _topic, payload, name=name: events.put(("msg", name, payload))))
        bus.subscribe(inp.topic, deliver, raw=True, history=inp.retained)
    for name, ep in service.queryables.items():
        bus.queryable(ep.topic, lambda q, name=name: events.put(("query", name, q)))
    return pubs


class _Heartbeats:
    """The service's heartbeat: its state, the runner's counts, the service's own health details."""

    def __init__(self, service: Service, bus: Bus, runner: Runner, newest: _Newest):
        self.service, self.runner, self.newest = service, runner, newest
        self.instance = bus.instance
        self.pub = bus.publisher(f"{HEARTBEAT}/{service.name}/{bus.instance}", Heartbeat)
        self.t0 = time.monotonic()

    def send(self, state: str) -> None:
        try:
            health_state, details = self.service.health()
        except Exception as exc:
            health_state, details = "degraded", {"health": f"health() failed: {type(exc).__name__}: {exc}"}
        if state == "running":
            state = health_state
        if self.newest.skipped:
            details = {**details, "skipped_for_newer": dict(self.newest.skipped)}
        try:
            self._beat(state, details)
        except Exception as exc:   # details that cannot be encoded: say so, and keep beating (and serving)
            self._beat(state, {"heartbeat": f"details could not be encoded: {type(exc).__name__}: {exc}"[:500]})

    def _beat(self, state: str, details: dict) -> None:
        r, s = self.runner, self.service
        self.pub.put(Heartbeat(service=s.name, instance=self.instance, kind=s.kind, state=state,
                               last_error=r.last_error[:500], uptime_s=time.monotonic() - self.t0,
                               handled=r.handled, errors=r.errors, period_s=s.heartbeat_period_s, details=details))


def _handle(runner: Runner, events: queue.SimpleQueue, newest: _Newest, ev: tuple) -> None:
    """Run one event's handler; a query's reply (or error) goes back to its asker."""
    if ev[0] == "msg":
        runner.message(ev[1], ev[2])
    elif ev[0] == "newest":
        runner.message(ev[1], newest.take(ev[1]))
    elif ev[0] == "call":
        runner.call(ev[1], time.time_ns())
    elif ev[0] in ("query", "done"):   # "done": a Pending reply's future has resolved
        name, q = ev[1], ev[2]
        reply = runner.query(name, q.payload) if ev[0] == "query" else runner.resolve(name, ev[3])
        if isinstance(reply, Pending):
            reply.future.add_done_callback(lambda _f, n=name, q=q, p=reply: events.put(("done", n, q, p)))
        elif isinstance(reply, ErrorReply):
            q.reply_error(reply.error, reply.kind, cause=reply.header.cause)
        else:
            try:
                q.reply(reply)
            except Exception as exc:   # that query fails, not the service (the Harness does the same)
                err = runner.unsendable(name, reply, exc)
                q.reply_error(err.error, err.kind, cause=err.header.cause)


def _serve(service: Service, bus: Bus, runner: Runner, events: queue.SimpleQueue, newest: _Newest,
           beats: _Heartbeats, stop: threading.Event) -> None:
    """The loop: beat and tick on time, otherwise handle the next event, until `stop`."""
    next_hb = next_tick = time.monotonic()
    links = LinkWatch(bus, service.log)   # a service that reaches no one says so, rather than "serving" to nobody
    watchdog = os.environ.get(WATCHDOG_ENV)
    busy_until = [0.0]   # monotonic: the latest end any handler has declared since the loop last beat

    def declare_busy(seconds: float) -> None:   # Context.busy; a shorter declaration never cuts a longer one
        busy_until[0] = max(busy_until[0], time.monotonic() + max(0.0, float(seconds)))
        _watchdog_beat(watchdog, busy_until[0] - time.monotonic())
    runner.ctx._busy = declare_busy if watchdog else None
    while not stop.is_set():
        now = time.monotonic()
        if now >= next_hb:
            beats.send("running")
            links.check(now)
            busy_until[0] = 0.0   # the loop runs: whatever was declared is over
            _watchdog_beat(watchdog)
            next_hb = now + service.heartbeat_period_s
        if service.tick_period_s and now >= next_tick:
            runner.tick(time.time_ns())
            next_tick = max(next_tick + service.tick_period_s, now)
        wake = min(next_hb, next_tick) if service.tick_period_s else next_hb
        try:
            ev = events.get(timeout=max(0.0, wake - time.monotonic()))
        except queue.Empty:
            continue
        _handle(runner, events, newest, ev)


def run_live(service: Service, bus_cfg: BusConfig | None = None, stop: threading.Event | None = None,
             install_signals: bool = True) -> int:
    """Serve until SIGINT/SIGTERM (or `stop` is set). One thread runs every handler, in arrival order.
    Returns the exit status: 0 after a stop, 1 when refused (a twin serves its ports) or its start failed."""
    bus = Bus(bus_cfg or BusConfig())
    events: queue.SimpleQueue = queue.SimpleQueue()
    stop = stop or threading.Event()
    info = _announce(service, bus)
    if info is None:
        bus.close()
        return 1
    if install_signals and threading.current_thread() is threading.main_thread():
        on_stop_signal(lambda: (stop.set(), events.put(("wake",))))   # no lock taken in the handler
    newest = _Newest(events)
    try:   # a port zenoh refuses (a key expression with '$' or '#' in it) ends the service, not its exit:
        # an open session's threads would keep the process alive
        pubs = _declare_ports(service, bus, events, newest)
    except Exception:
        bus.close()
        raise
    def query(topic, req, cls, timeout):
        # A handler still at work when the stop came (a plan making one model query after another) ends at its
        # next query, with an error reply its caller may retry on the next instance: it would otherwise run
        # on until `up` gave up waiting and killed the process (10 s), its caller learning nothing meanwhile.
        if stop.is_set():
            raise Stopping(f"{service.name} is stopping: {topic} was not asked")
        return bus.query(topic, req, cls, timeout)
    runner = Runner(service, lambda name, msg: pubs[name].put(msg), query, lambda fn: events.put(("call", fn)))
    bus.publisher(f"{INFO}/{service.name}", ServiceInfo).put(info)
    beats = _Heartbeats(service, bus, runner, newest)
    beats.send("starting")
    try:
        runner.start(time.time_ns())
    except Exception as exc:
        service.start_problem = f"start failed: {type(exc).__name__}: {exc}"
        runner._fail(service.start_problem)
        beats.send("error")
        bus.close()
        return 1
    bus.liveliness_token(service.name)
    service.log.info("%s (%s) serving as %s on robot %s", service.name, service.kind, bus.instance, bus.cfg.robot)
    try:
        _serve(service, bus, runner, events, newest, beats, stop)
    finally:
        try:
            beats.send("stopping")
        except Exception as exc:   # its session closed under it (an in-process caller's close_all): no one to tell
            service.log.debug("no stopping heartbeat: %s", exc)
        try:
            service.stop(runner.ctx)
        except Exception:
            service.log.exception("stop failed")
        bus.close()
    return 0
