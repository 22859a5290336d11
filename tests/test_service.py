"""Service base: logic tested with no bus (Harness), then the same services live over Zenoh."""
from __future__ import annotations

import dataclasses
import signal
import subprocess
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import pytest

from sculptbot.runtime.bus import Bus, QueryError
from sculptbot.runtime.example_services import Adder, Doubler, Ticker
from sculptbot.runtime.messages import encode
from sculptbot.interfaces import ErrorReply, Heartbeat, Numbers, Tick, Total
from sculptbot.runtime.ports import Topic
from sculptbot.runtime.live import run_live
from sculptbot.runtime.service import Endpoint, Harness, Input, Output, Pending, Queryable, Refused, Service
from tests.conftest import sculptbot_cmd, start, stop


def test_harness_feeds_messages_and_collects_outputs():
    h = Harness(Doubler.from_config_dict({"factor": 3.0}))
    out = h.send("ticks", Tick(count=1, value=2.0), at_ns=1000)
    assert [(name, m.value) for name, m in out] == [("doubled", 6.0)]
    assert out[0][1].header.stamp_ns == 1000  # event time, not wall clock


def test_harness_query_and_refusal():
    h = Harness(Adder())
    assert h.query("sum", Numbers(values=np.array([1.0, 2.0]))).total == 3.0
    err = h.query("sum", Numbers(values=np.array([np.nan])))
    assert isinstance(err, ErrorReply) and err.kind == "bad_request" and "NaN" in err.error


def test_malformed_input_is_counted_and_service_keeps_serving():
    h = Harness(Doubler())
    assert h.send_raw("ticks", b"\x00garbage") == []
    assert h.runner.errors == 1 and "malformed" in h.runner.last_error
    wrong_type = encode(Numbers(values=np.zeros(2)))
    assert h.send_raw("ticks", wrong_type) == []
    assert h.runner.errors == 2
    assert len(h.send("ticks", Tick(count=2, value=1.0))) == 1  # still serving


def test_malformed_request_gets_error_reply():
    h = Harness(Adder())
    err = h.query_raw("sum", b"\xc1")
    assert isinstance(err, ErrorReply) and err.kind == "bad_request"


def test_unknown_config_key_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown config keys.*'factr'"):
        Doubler.from_config_dict({"factr": 2})


def test_undeclared_output_is_an_error():
    class Sneaky(Doubler):
        def on_tick_message(self, ctx, msg):
            ctx.publish("elsewhere", msg)
    h = Harness(Sneaky())
    h.send("ticks", Tick(count=1, value=1.0))
    assert "no declared output" in h.runner.last_error


class Overflowing(Adder):
    """Adds, except that three numbers give a count msgpack cannot carry (2**70), and its health details
    cannot be encoded either: a handler's bad result must fail that one reply, not the service."""

    def add(self, ctx, request):
        total = super().add(ctx, request)
        return dataclasses.replace(total, count=2 ** 70) if request.values.size == 3 else total

    def health(self):
        return "running", {"big": 2 ** 70}


def test_a_reply_that_cannot_be_encoded_fails_that_query_and_the_service_goes_on():
    h = Harness(Overflowing())
    err = h.query("sum", Numbers(values=np.ones(3)))
    assert isinstance(err, ErrorReply) and err.kind == "failed" and "Total could not be encoded" in err.error
    assert h.runner.errors == 1
    assert h.query("sum", Numbers(values=np.ones(2))).total == 2.0


def test_a_live_service_survives_an_unencodable_reply_and_heartbeat(router):
    """Live, the reply is encoded by the loop itself: before, its OverflowError ended run_live (and the
    heartbeat's, every beat)."""
    stop_evt = threading.Event()
    thread = threading.Thread(target=run_live, args=(Overflowing(), router, stop_evt, False))
    thread.start()
    bus = Bus(router)
    beats = []
    bus.subscribe("_heartbeat/**", beats.append, Heartbeat)
    try:
        assert bus.query("demo/sum", Numbers(values=np.ones(2)), Total, timeout=30).total == 2.0
        with pytest.raises(QueryError, match="could not be encoded") as failed:
            bus.query("demo/sum", Numbers(values=np.ones(3)), Total)
        assert failed.value.kind == "failed"
        assert bus.query("demo/sum", Numbers(values=np.ones(4)), Total).total == 4.0
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and not beats:
            time.sleep(0.1)
        assert beats and "could not be encoded" in beats[-1].details["heartbeat"] and thread.is_alive()
    finally:
        stop_evt.set()
        thread.join(10)
        bus.close()
    assert not thread.is_alive()


class Remembering(Adder):
    """Keeps its running total on a retained output; a kept state it cannot adopt raises in restore."""
    def __init__(self, config=None, name=None):
        super().__init__(config, name)
        self.outputs = {"state": Output(Topic("demo/adder/state", Total, retained=True))}

    def restore(self, ctx, output, state):
        if state is not None and state.count < 0:
            raise ValueError(f"count {state.count} is negative")
        self.kept = state
        ctx.publish("state", state or Total(total=0.0, count=0))


def test_a_kept_state_that_cannot_be_restored_is_reported_and_the_service_starts_fresh():
    """Before, restore's exception stopped the start, and the custodian handed the same state to every
    restart: the service never came back."""
    h = Harness(Remembering(), {"_retained/demo/adder/state": lambda r: Total(total=5.0, count=-1)})
    assert h.service.kept is None and h.outputs[-1][1].count == 0
    assert h.runner.errors == 1 and "could not be restored (ValueError: count -1 is negative)" in h.runner.last_error
    assert h.query("sum", Numbers(values=np.ones(2))).total == 2.0
    good = Harness(Remembering(), {"_retained/demo/adder/state": lambda r: Total(total=5.0, count=2)})
    assert good.service.kept.total == 5.0 and good.runner.errors == 0


class Slow(Service):
    """Answers from a worker thread; refuses a second request while one runs."""
    kind = "slow-test"

    @dataclass
    class Config:
        seconds: float = 0.3

    queryables = {"work": Queryable(Endpoint("test/work", Numbers, Total), "work")}  # a method, by name

    def __init__(self, config=None, name=None):
        super().__init__(config, name)
        self.pool = ThreadPoolExecutor(1)
        self.busy = threading.Lock()

    def work(self, ctx, request):
        if not self.busy.acquire(blocking=False):
            raise Refused("busy with another request", "busy")

        def work():
            try:
                time.sleep(self.config.seconds)
                return Total(total=float(request.values.sum()), count=int(request.values.size))
            finally:
                self.busy.release()
        return Pending(self.pool.submit(work))


def test_pending_reply_and_busy_refusal_in_harness(caplog):
    h = Harness(Slow())
    first = h.query("work", Numbers(values=np.ones(3)), wait=False)
    assert isinstance(first, Pending)
    with caplog.at_level("WARNING"):
        second = h.query("work", Numbers(values=np.ones(3)))
    assert isinstance(second, ErrorReply) and second.kind == "busy"
    assert "refused a query on 'work' (busy): busy with another request" in caplog.text   # logged, not only answered
    assert h.runner.resolve("work", first).total == 3.0


def test_live_services_pubsub_query_heartbeat(router):
    stop_evt = threading.Event()
    services = [Ticker.from_config_dict({"period_s": 0.05}), Doubler(), Adder(), Slow()]
    threads = [threading.Thread(target=run_live, args=(s, router, stop_evt, False)) for s in services]
    for t in threads:
        t.start()
    bus = Bus(router)
    doubled, beats = [], []
    bus.subscribe("demo/doubled", doubled.append, Tick)
    bus.subscribe("_heartbeat/**", beats.append, Heartbeat)
    try:
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline and (len(doubled) < 5 or len(bus.live_services()) < 4):
            time.sleep(0.2)
        assert len(doubled) >= 5 and all(m.value == 2 * m.count for m in doubled)
        assert bus.query("demo/sum", Numbers(values=np.arange(4.0)), Total).total == 6.0
        with pytest.raises(QueryError, match="empty"):
            bus.query("demo/sum", Numbers(values=np.zeros(0)), Total)
        # A worker-thread reply, and a concurrent request refused while it runs.
        results = {}
        t = threading.Thread(target=lambda: results.setdefault(
            "first", bus.query("test/work", Numbers(values=np.ones(2)), Total)))
        t.start()
        time.sleep(0.1)
        with pytest.raises(QueryError) as busy:
            bus.query("test/work", Numbers(values=np.ones(2)), Total)
        assert busy.value.kind == "busy"
        t.join()
        assert results["first"].total == 2.0
        # Garbage on an input is logged and counted; the service keeps serving.
        bus.session.put(bus.key("demo/ticks"), b"\x01not a message")
        time.sleep(1.5)
        n = len(doubled)
        time.sleep(0.5)
        assert len(doubled) > n
        dbl = [b for b in beats if b.service == "doubler"]
        assert dbl[-1].errors >= 1 and "malformed" in dbl[-1].last_error and dbl[-1].state == "running"
        assert {("ticker", "running"), ("adder", "running")} <= {(b.service, b.state) for b in beats}
    finally:
        stop_evt.set()
        for t in threads:
            t.join(10)
        bus.close()
    assert not any(t.is_alive() for t in threads)


def test_sigterm_stops_a_service_process_cleanly(router):
    proc = start(router, "run", "adder", stderr=subprocess.PIPE)
    bus = Bus(router)
    try:
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline and not bus.live_services():
            time.sleep(0.2)
        assert [s for s, _ in bus.live_services()] == ["adder"]
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and bus.live_services():
            time.sleep(0.1)
        assert bus.live_services() == []
    finally:
        stop(proc)
        bus.close()


def test_an_input_on_a_retained_topic_gets_the_state_published_before_it_started(router):
    """A viewer started after the planner shows the planner in use: the last state comes on subscribing."""
    from sculptbot.runtime.live import run_live
    STATE = Topic("demo/kept/state", Total, retained=True)
    seen, stop_evt = [], threading.Event()

    class Watcher(Service):
        kind = "watcher"

        def __init__(self):
            super().__init__()
            self.inputs = {"state": Input(STATE, handler=lambda ctx, msg: seen.append(msg.total))}
    bus = Bus(router)
    thread = threading.Thread(target=run_live, args=(Watcher(), router, stop_evt), kwargs={"install_signals": False})
    try:
        bus.publisher(STATE.topic, Total, retained=True).put(Total(total=7.0, count=1))
        thread.start()
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and not seen:
            time.sleep(0.1)
        assert seen == [7.0]
    finally:
        stop_evt.set()
        thread.join(10)
        bus.close()


def test_a_latest_only_input_skips_to_the_newest_message_when_its_handler_is_slow(router):
    """The viewer's camera frames: a handler slower than the stream queued every frame, without bound."""
    from sculptbot.runtime.live import run_live
    TICKS = Topic("demo/fast", Tick)
    seen, release, stop_evt = [], threading.Event(), threading.Event()

    class Slow(Service):
        kind = "slow"

        def __init__(self):
            super().__init__()
            self.inputs = {"ticks": Input(TICKS, handler=self.on_tick_message, latest_only=True)}

        def on_tick_message(self, ctx, msg):
            seen.append(msg.count)
            release.wait(20)   # the first one holds the loop while the rest arrive
    bus = Bus(router)
    thread = threading.Thread(target=run_live, args=(Slow(), router, stop_evt), kwargs={"install_signals": False})
    thread.start()
    try:
        pub = bus.publisher(TICKS.topic, Tick)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and not seen:   # until it hears us (it subscribes as it starts)
            pub.put(Tick(count=0, value=0.0))
            time.sleep(0.1)
        for i in range(1, 51):
            pub.put(Tick(count=i, value=0.0))
        time.sleep(1.0)   # all delivered, while the handler still waits
        release.set()
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and seen[-1] != 50:
            time.sleep(0.05)
        assert seen[-1] == 50 and len(seen) <= 3, seen   # the held one, perhaps a 0 behind it, then the newest
    finally:
        release.set()
        stop_evt.set()
        thread.join(10)
        bus.close()


def test_a_query_a_service_holds_past_the_timeout_fails_as_a_timeout(router):
    """zenoh answers such a query with its own "Timeout" error: it was called a refusal ("error"), so
    `arm grasp` said "refused" while the grasp ran on."""
    held = []
    owner, asker = Bus(router), Bus(router)
    try:
        owner.keep(owner.session.declare_queryable(owner.key("demo/slow"), held.append))   # never answers
        with pytest.raises(QueryError, match="has the query and had not answered") as caught:
            asker.query("demo/slow", Numbers(values=np.arange(3.0)), Total, timeout=1.0)
        assert caught.value.kind == "timeout" and held
    finally:
        held.clear()
        asker.close()
        owner.close()


def test_a_port_zenoh_refuses_ends_the_service_process(router):
    """Before, the error was printed and the process hung on the open session's threads."""
    r = subprocess.run(sculptbot_cmd("run", "doubler", "--set", "input_topic=a$b", *router.to_args()),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "Invalid Key Expr" in r.stderr and "Traceback" not in r.stderr


def test_a_second_service_on_the_same_ports_is_refused_and_the_first_keeps_serving(router):
    """A twin (a second `up` of the same launch file, a service started by hand beside its launched one)
    would get half of the first's queries: it is refused before it declares anything, naming the owner."""
    first = start(router, "run", "adder", stderr=subprocess.PIPE, text=True)
    bus = Bus(router)
    try:
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline and not bus.live_services():
            time.sleep(0.2)
        twin = subprocess.run(sculptbot_cmd("run", "adder", "--name", "adder2", *router.to_args()),
                              capture_output=True, text=True, timeout=60)
        assert twin.returncode == 1
        assert f"'adder' (instance {bus.live_services()[0][1]}, pid {first.pid}" in twin.stderr
        assert "already serves demo/sum" in twin.stderr and "another --robot" in twin.stderr
        assert twin.stderr.strip().splitlines()[-1].startswith("sculptbot run: failed: adder2 (adder) refused on "
                                                               "robot namespace")   # the command's own last line
        assert [s for s, _ in bus.live_services()] == ["adder"]
        assert bus.query("demo/sum", Numbers(values=np.arange(3.0)), Total).total == 3.0
    finally:
        stop(first)
        bus.close()


def test_of_two_twins_started_together_exactly_one_serves(router):
    """Both ask for the live services at the same moment (threads released together): each must hear the
    other's claim. Before claims, both found no one and both served."""
    from sculptbot.runtime.live import run_live
    stops, codes, go = [threading.Event(), threading.Event()], [None, None], threading.Barrier(2)

    def twin(i):
        go.wait()
        codes[i] = run_live(Adder(), router, stops[i], install_signals=False)
    threads = [threading.Thread(target=twin, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    bus = Bus(router)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and codes == [None, None]:
            time.sleep(0.1)
        time.sleep(2.5)   # past the other's longest wait (port_conflicts.ASK_FOR_S): it must not give way too
        assert sorted(codes, key=str) == [1, None], codes   # one refused, one still serving
        assert bus.query("demo/sum", Numbers(values=np.arange(3.0)), Total).total == 3.0
    finally:
        for e in stops:
            e.set()
        for t in threads:
            t.join(30)
        bus.close()


def test_a_claim_gives_way_only_to_earlier_claims():
    from sculptbot.runtime.messages import Header
    from sculptbot.runtime.port_conflicts import claimed_before
    from sculptbot.runtime.schemas import ServiceInfo

    def info(instance, stamp_ns):
        return ServiceInfo(service="adder", kind="adder", instance=instance, config={}, inputs={}, outputs={},
                           queryables={"sum": "demo/sum"}).with_header(Header(instance, 0, stamp_ns))
    a, b, c, a_again = info("a", 10), info("b", 20), info("c", 20), info("a", 10)
    assert claimed_before(b, [a, b, c]) == [a]          # itself, and a later claim on a tie, do not count
    assert claimed_before(c, [a, b]) == [a, b]          # same stamp: the instance id decides
    assert claimed_before(a, [a_again, b, c]) == []


def test_port_conflicts_are_queryables_and_outputs_never_inputs():
    from sculptbot.runtime.port_conflicts import conflicts
    from sculptbot.runtime.schemas import ServiceInfo
    cam = ServiceInfo(service="cam0", kind="camera", instance="i1", config={}, inputs={"trigger": "camera/trigger"},
                      outputs={"frames": "camera/cam0/frames"}, queryables={}, pid=7, host="lab-pc")
    model = ServiceInfo(service="model", kind="model", instance="i2", config={}, inputs={},
                        outputs={}, queryables={"score": "model/score"}, pid=8, host="")
    assert conflicts("viewer", [], [], [cam, model]) == []                       # inputs only: any number
    assert conflicts("cam1", [], ["camera/cam1/frames"], [cam, model]) == []
    assert conflicts("spare", [], ["camera/cam0/frames"], [cam]) == [
        "'cam0' (instance i1, pid 7 on lab-pc) already publishes camera/cam0/frames"]
    assert conflicts("model", ["model/score", "model/predict"], [], [model]) == [
        "'model' (instance i2, pid 8 on an unnamed host) already serves model/score"]


def test_a_starting_service_waits_only_for_services_infos():
    """The recorder and the custodian hold liveliness tokens but answer no ServiceInfo: waiting for them
    made every service started beside a recorder wait the whole ASK_FOR_S."""
    from sculptbot.runtime.port_conflicts import awaited
    live = [("recorder", "r1"), ("model", "m1"), ("custodian", "c1"), ("cam0", "k1")]
    assert awaited(live) == {"m1", "k1"}


def test_typed_ports_carry_their_types():
    """A Topic or Endpoint (sculptbot/runtime/ports.py, the cell's in sculptbot/interfaces/topics.py) names a
    port and its types once: Input(TOPIC, handler=...), Output(TOPIC), Queryable(ENDPOINT, handler),
    ctx.query(ENDPOINT, r)."""
    import numpy as np

    from sculptbot.interfaces import topics
    from sculptbot.runtime.ports import Endpoint, Topic
    from sculptbot.runtime.schemas import Numbers, Tick, Total
    from sculptbot.runtime.service import Harness, Input, Output, Service

    TICKS, TOTALS = Topic("demo/ticks", Tick), Topic("demo/totals", Total)
    SUM = Endpoint("demo/sum", Numbers, Total)

    class Relay(Service):
        kind = "typed-relay"

        def __init__(self):
            super().__init__()
            self.inputs, self.outputs = {"ticks": Input(TICKS, handler=self.relay)}, {"totals": Output(TOTALS)}

        def relay(self, ctx, msg):
            ctx.publish("totals", ctx.query(SUM, Numbers(values=np.array([float(msg.count), msg.value]))))

    relay = Relay()
    assert relay.inputs["ticks"] == Input("demo/ticks", Tick, handler=relay.relay)
    assert relay.outputs["totals"].type is Total
    h = Harness(relay, responders={"demo/sum": lambda req: Total(total=float(req.values.sum()),
                                                                 count=len(req.values))})
    out = h.send("ticks", Tick(count=2, value=0.5))
    assert [(name, msg.total) for name, msg in out] == [("totals", 2.5)]
    assert Output(topics.PLANNER_STATE).retained and topics.MODEL_SCORE.reply.__name__ == "ScoreReply"


def test_a_port_without_a_handler_is_refused_at_start_naming_the_port():
    """Handlers sit on their ports: a service whose input or queryable has none fails before it serves."""
    class Deaf(Service):
        kind = "deaf-test"
        inputs = {"ticks": Input("demo/ticks", Tick)}

    with pytest.raises(TypeError, match=r"input 'ticks' \(demo/ticks\) declares no callable handler"):
        Harness(Deaf())

    class Bare(Service):
        kind = "bare-test"
        queryables = {"sum": Endpoint("demo/sum", Numbers, Total)}  # an Endpoint with no handler

    with pytest.raises(TypeError, match=r"queryable 'sum' must be declared as Queryable\(ENDPOINT, handler\), got Endpoint"):
        Harness(Bare())

    class Misnamed(Service):
        kind = "misnamed-test"
        queryables = {"sum": Queryable(Endpoint("demo/sum", Numbers, Total), "add_up")}

    with pytest.raises(TypeError, match=r"queryable 'sum' \(demo/sum\) declares no callable handler \(got 'add_up'\)"):
        Harness(Misnamed())


class Relay(Service):
    """Answers a sum by asking the adder for it again and again: a handler busy with queries for a long time
    (the planner's plan, one model query after another)."""
    kind = "relay"

    def __init__(self, config=None, name=None):
        super().__init__(config, name)
        self.queryables = {"relay": Queryable(Endpoint("demo/relay", Numbers, Total), self.relay)}
        self.asking = threading.Event()

    def relay(self, ctx, request: Numbers) -> Total:
        for _ in range(400):   # 40 s and more of queries, unless the stop ends them
            total = ctx.query("demo/sum", request, Total, timeout=10.0)
            self.asking.set()
            time.sleep(0.1)
        return total


def test_a_stop_ends_a_handler_busy_with_queries_at_its_next_query(router):
    """SIGTERM came while a handler was making one query after another: it used to run on to its end (or to
    `up`'s SIGKILL 10 s later) while its caller waited; now its next query fails, the caller gets an error
    reply saying the service is stopping, and the service exits."""
    adder_stop, relay_stop, codes = threading.Event(), threading.Event(), {}
    relay = Relay()
    threads = [threading.Thread(target=lambda: codes.update(adder=run_live(Adder(), router, adder_stop,
                                                                             install_signals=False))),
               threading.Thread(target=lambda: codes.update(relay=run_live(relay, router, relay_stop,
                                                                             install_signals=False)))]
    for t in threads:
        t.start()
    bus = Bus(router)
    failure = []
    try:
        asker = threading.Thread(target=lambda: failure.append(_query_error(bus)))
        asker.start()
        assert relay.asking.wait(60), "the relay never got its first sum"
        relay_stop.set()
        threads[1].join(20)
        assert not threads[1].is_alive() and codes["relay"] == 0
        asker.join(20)
        assert failure and "relay is stopping: demo/sum was not asked" in str(failure[0]), failure
        assert failure[0].kind == "unavailable"   # a caller retries such a reply (sculptbot/apps/cell.py)
    finally:
        adder_stop.set()
        relay_stop.set()
        for t in threads:
            t.join(30)
        bus.close()


def _query_error(bus):
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:   # the relay's queryable may not be routed yet at first
        try:
            bus.query("demo/relay", Numbers(values=np.arange(3.0)), Total, timeout=60)
            return None
        except QueryError as exc:
            if "stopping" in str(exc):
                return exc
            time.sleep(0.2)
    return None
