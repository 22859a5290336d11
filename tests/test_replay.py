"""Replay: timing of playback, and `--check` re-execution on honest and tampered recordings."""
from __future__ import annotations

import dataclasses
import os
import re
import subprocess
import threading
import time

import pytest

from sculptbot.runtime.bus import Bus
from sculptbot.runtime.messages import Header, decode, encode
from sculptbot.runtime.recordings import RecordingReader, RecordingWriter
from sculptbot.apps.commands.replay import render_check
from sculptbot.runtime.replay import PlayOptions, check, play
from sculptbot.interfaces import Heartbeat, QueryTrace, Tick
from tests.conftest import ROOT, sculptbot_cmd, start, stop
from tests.test_recorder import python, start_recorder, stop_recorder, wait_live

T0 = 1_700_000_000_000_000_000


def _two_second_recording(path):
    w = RecordingWriter(str(path))
    for i in range(21):  # 0.0, 0.1, ... 2.0 s
        t = T0 + i * 100_000_000
        w.write("demo/t", encode(Tick(count=i, value=float(i)).with_header(Header("rec", i + 1, t))), t)
        w.write("_heartbeat/x/1", encode(Heartbeat(service="x", instance="1", kind="k", state="running")
                                         .with_header(Header("1", i + 1, t))), t + 1)
    w.close()


def _replay_span(cfg, path, *flags) -> tuple[int, float, set]:
    """Run `sculptbot replay` in its own process; (messages received, first-to-last seconds, topics)."""
    bus = Bus(cfg)
    arrivals = []
    bus.subscribe("**", lambda topic, payload: arrivals.append((time.monotonic(), topic)), raw=True)
    try:
        time.sleep(0.3)
        result = subprocess.run(sculptbot_cmd("replay", str(path), *flags, *cfg.to_args()), cwd=ROOT,
                                capture_output=True, text=True, timeout=60)
        assert result.returncode == 0, result.stderr
        time.sleep(0.3)
    finally:
        bus.close()
    return len(arrivals), arrivals[-1][0] - arrivals[0][0], {t for _, t in arrivals}


def test_replay_timing_and_rate(router, tmp_path):
    path = tmp_path / "two_seconds.mcap"
    _two_second_recording(path)
    n, span, topics = _replay_span(router, path)
    assert n == 21 and topics == {"demo/t"}  # runtime topics are not replayed by default
    assert 1.6 < span < 3.5, span
    n, span, _ = _replay_span(router, path, "--rate", "2")
    assert n == 21 and 0.8 < span < 2.0, span
    n, span, topics = _replay_span(router, path, "--rate", "4", "--start-offset", "1.0", "--include-runtime")
    assert n == 22 and topics == {"demo/t", "_heartbeat/x/1"}, (n, topics)  # 1.0 s .. 2.0 s, both topics


def test_replay_loops_until_stopped(router, tmp_path):
    path = tmp_path / "two_seconds.mcap"
    _two_second_recording(path)
    bus = Bus(router)
    stop_event = threading.Event()
    try:
        timer = threading.Timer(1.2, stop_event.set)  # 10x speed: one pass takes 0.2 s
        timer.start()
        sent = play(bus, str(path), PlayOptions(rate=10, loop=True), stop=stop_event).sent
    finally:
        bus.close()
    assert sent > 3 * 21


QUERIER = r"""
import sys, time
import numpy as np
from sculptbot.runtime.bus import Bus, BusConfig, QueryError
from sculptbot.interfaces import Numbers, Total
bus = Bus(BusConfig(robot=sys.argv[1], connect=[sys.argv[2]]))
time.sleep(1.0)
for values in ([1.0, 2.0], [3.0], [], [0.5, 0.25, 4.0], [10.0, 20.0, 30.0]):  # [] is refused
    for attempt in range(40):
        try:
            bus.query("demo/sum", Numbers(values=np.array(values)), Total)
            break
        except QueryError as exc:
            if exc.kind != "timeout":
                break
            time.sleep(0.25)
bus.close()
"""


def _rewrite(src, dst, edit=lambda topic, payload: payload, extra=()):
    """Copy a recording record by record; edit(topic, payload) returns the payload to store. extra:
    [(topic, payload, log_time)] more messages written after the recording's own."""
    reader = RecordingReader(str(src))
    out = RecordingWriter(str(dst))
    from mcap.records import Message as McapMessage
    for rec in reader.records():
        if isinstance(rec, McapMessage):
            ch = reader.channels[rec.channel_id]
            payload = edit(ch.topic, reader.payload(ch, rec))   # as received (a spliced frame restored)
            out.write_raw(reader.schemas.get(ch.schema_id), ch, dataclasses.replace(rec, data=payload), payload)
    for topic, payload, log_time in extra:
        out.write(topic, payload, log_time)
    out.close()


def _tamper_nth(topic, n, change):
    seen = [0]

    def edit(t, payload):
        if t != topic:
            return payload
        seen[0] += 1
        return encode(change(decode(payload))) if seen[0] == n else payload
    return edit


def _check(path, *services):
    """`replay --check` in this process (the CLI is run once per test: process start-up costs seconds here)."""
    result = check(str(path), list(services))
    return result.rc, "\n".join(render_check(result))


def _check_cli(path, *services, env=None):
    r = subprocess.run(sculptbot_cmd("replay", str(path), "--check", *services), cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=120)
    return r.returncode, r.stdout + r.stderr


def test_check_honest_and_tampered(router, tmp_path):
    path = tmp_path / "pipeline.mcap"
    rec = start_recorder(router, path)
    procs = [start(router, "run", "doubler", cwd=ROOT), start(router, "run", "adder", cwd=ROOT)]
    try:
        wait_live(router, "doubler")
        wait_live(router, "adder")
        procs.append(start(router, "run", "ticker", "--set", "period_s=0.05", cwd=ROOT))
        python(QUERIER, router.robot, router.connect[0]).wait(60)
        wait_live(router, "ticker")
        time.sleep(1.0)
        stop(procs.pop())  # the ticker first, so the doubler's last outputs are recorded
        time.sleep(0.5)
    finally:
        for p in procs:
            stop(p)
        stop_recorder(rec)

    rc, out = _check_cli(path, "doubler", "adder")
    assert rc == 0, out
    assert "OK doubler" in out and "OK adder" in out and "5 queries" in out

    rc, out = _check(path, "ticker")
    assert rc == 2 and "not replayable" in out

    # The check reads the recording once, whatever it checks, and returns a result the CLI only renders.
    reads = []
    real = RecordingReader.messages
    monkey = pytest.MonkeyPatch()
    monkey.setattr(RecordingReader, "messages", lambda self, *a, **kw: (reads.append(a), real(self, *a, **kw))[1])
    try:
        result = check(str(path), ["doubler", "adder"])
    finally:
        monkey.undo()
    assert len(reads) == 1 and result.rc == 0 and not result.problem
    assert [(i.service, i.verdict) for i in result.instances] == [("doubler", "ok"), ("adder", "ok")]
    assert result.instances[1].counts.queries == 5 and result.instances[0].counts.outputs > 10

    doubled = tmp_path / "tampered_output.mcap"
    # The 20th output, or the last where a loaded machine's ticker made fewer in its second of ticking.
    nth = min(20, sum(1 for _ in RecordingReader(str(path)).messages(["demo/doubled"])))
    _rewrite(path, doubled, _tamper_nth("demo/doubled", nth, lambda m: dataclasses.replace(m, value=m.value + 1)))
    rc, out = _check_cli(doubled, "doubler")
    assert rc == 1, out
    assert "DIVERGENCE in doubler" in out and "demo/doubled" in out and "message #" in out and "value" in out

    # The first and second outputs are checked as strictly as any other: the recorded causes say exactly which
    # ticks the doubler handled, so nothing is aligned by guesswork. (An output answering a tick the recorder
    # missed, if any, cannot be checked: its input is not in the file.)
    ticks = {decode(r.payload).count for r in RecordingReader(str(path)).messages(["demo/ticks"])}
    outputs = [decode(r.payload).count for r in RecordingReader(str(path)).messages(["demo/doubled"])]
    first = next(i for i, count in enumerate(outputs, 1) if count in ticks)
    for n in (first, first + 1):
        early = tmp_path / f"tampered_output_{n}.mcap"
        _rewrite(path, early, _tamper_nth("demo/doubled", n, lambda m: dataclasses.replace(m, value=m.value + 1)))
        rc, out = _check(early, "doubler")
        assert rc == 1, out
        assert f"message #{n} " in out and "value" in out and "count" not in out, out

    def wrong_total(trace):
        if trace.role != "reply":
            return trace
        reply = decode(trace.payload)
        return dataclasses.replace(trace, payload=encode(dataclasses.replace(reply, total=reply.total + 1)))
    replies = [decode(r.payload, expect=QueryTrace) for r in RecordingReader(str(path)).messages(["_trace/demo/sum"])]
    nth = [i for i, t in enumerate(replies, 1) if t.role == "reply"][2]  # the third successful reply
    summed = tmp_path / "tampered_reply.mcap"
    _rewrite(path, summed, _tamper_nth("_trace/demo/sum", nth, wrong_total))
    rc, out = _check(summed, "adder")
    assert rc == 1, out
    assert "DIVERGENCE in adder" in out and "demo/sum" in out and "total" in out


# A service kind installed the way another package would add one: a module plus a dist-info whose entry point
# registers it in the "sculptbot.services" group. It queries the adder for every tick (outgoing queries).
RELAY = '''
import numpy as np
from sculptbot.interfaces import Numbers, Tick, Total
from sculptbot.runtime.service import Input, Output, Service


class Relay(Service):
    kind = "relay"

    def __init__(self, config=None, name=None):
        super().__init__(config, name)
        self.inputs = {"ticks": Input("demo/ticks", Tick, handler=self.relay)}
        self.outputs = {"totals": Output("demo/relayed", Total)}

    def relay(self, ctx, msg):
        request = Numbers(values=np.array([float(msg.count), msg.value]))
        ctx.publish("totals", ctx.query("demo/sum", request, Total, timeout=5.0))
'''


def _install_relay(directory):
    (directory / "relay_kind.py").write_text(RELAY)
    info = directory / "relay_kind-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: relay-kind\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[sculptbot.services]\nrelay = relay_kind:Relay\n")
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(directory), ROOT])}


def test_check_answers_outgoing_queries_from_the_recording(router, tmp_path, monkeypatch):
    plugin = tmp_path / "plugin"
    plugin.mkdir()
    env = _install_relay(plugin)
    monkeypatch.syspath_prepend(str(plugin))  # installs the relay kind in this process too
    path = tmp_path / "relay.mcap"
    rec = start_recorder(router, path)
    procs = [start(router, "run", "adder", cwd=ROOT)]
    try:
        wait_live(router, "adder")
        procs.append(start(router, "run", "relay", cwd=ROOT, env=env))
        wait_live(router, "relay")
        time.sleep(1.0)  # the relay's session learns the route to the adder
        procs.append(start(router, "run", "ticker", "--set", "period_s=0.1", cwd=ROOT))
        wait_live(router, "ticker")
        time.sleep(2.0)
        stop(procs.pop())
        time.sleep(0.5)
    finally:
        for p in procs:
            stop(p)
        stop_recorder(rec)

    rc, out = _check(path, "relay", "adder")
    assert rc == 0, out
    outgoing = int(re.search(r"(\d+) outgoing queries identical", out).group(1))
    assert "OK relay" in out and outgoing >= 10, out

    def bump(trace_role, field):
        def change(trace):
            if trace.role != trace_role:
                return trace
            inner = decode(trace.payload)
            value = getattr(inner, field)
            changed = dataclasses.replace(inner, **{field: value + 1})
            return dataclasses.replace(trace, payload=encode(changed))
        return change

    # The adder's 5th reply to the relay is wrong: the relay, fed that reply, publishes a different total.
    wrong_reply = tmp_path / "wrong_reply.mcap"
    _rewrite(path, wrong_reply, _tamper_nth("_trace/demo/sum", 10, bump("reply", "total")))
    rc, out = _check(wrong_reply, "relay")
    assert rc == 1 and "DIVERGENCE in relay" in out and "demo/relayed" in out and "total" in out, out

    # A recorded request that differs from the one the replayed relay makes.
    wrong_request = tmp_path / "wrong_request.mcap"
    _rewrite(path, wrong_request, _tamper_nth("_trace/demo/sum", 9, bump("request", "values")))
    rc, out = _check(wrong_request, "relay")
    assert rc == 1 and "outgoing query" in out and "(request)" in out and "values" in out, out


# A queryable that asks another service and, when that query gets no reply, answers its caller with the
# error (as the planner answers a plan request when the model is gone): the error's text is in a reply.
ASKER = '''
from sculptbot.interfaces import Numbers, Total
from sculptbot.runtime.ports import Endpoint
from sculptbot.runtime.service import Queryable, Service


class Asker(Service):
    kind = "asker"

    def __init__(self, config=None, name=None):
        super().__init__(config, name)
        self.queryables = {"ask": Queryable(Endpoint("demo/ask", Numbers, Total), self.ask)}

    def ask(self, ctx, request):
        return ctx.query("demo/sum", request, Total, timeout=1.5)
'''


def test_check_answers_a_query_that_got_no_reply_as_it_failed_live(router, tmp_path, monkeypatch):
    """No adder runs, so the asker's own queries fail in the asker (no reply came: nothing the adder could
    trace); the asker's bus traces that failure, and the replayed asker gets the same error, answers the
    same error reply, and checks OK."""
    plugin = tmp_path / "plugin"
    plugin.mkdir()
    (plugin / "asker_kind.py").write_text(ASKER)
    info = plugin / "asker_kind-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: asker-kind\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[sculptbot.services]\nasker = asker_kind:Asker\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(plugin), ROOT])}
    monkeypatch.syspath_prepend(str(plugin))
    path = tmp_path / "asker.mcap"
    rec = start_recorder(router, path)
    asker = start(router, "run", "asker", cwd=ROOT, env=env)
    errors = []
    try:
        wait_live(router, "asker")
        import numpy as np
        from sculptbot.interfaces import Numbers, Total
        from sculptbot.runtime.bus import QueryError
        with Bus(router) as bus:
            for i in range(2):
                with pytest.raises(QueryError) as failed:
                    bus.query("demo/ask", Numbers(values=np.array([1.0, float(i)])), Total, timeout=20)
                errors.append(str(failed.value))
        time.sleep(0.5)
    finally:
        stop(asker)
        stop_recorder(rec)
    assert all("demo/sum" in e and "no" in e for e in errors), errors
    traces = [decode(r.payload, expect=QueryTrace) for r in RecordingReader(str(path)).messages(["_trace/demo/sum"])]
    assert [t.role for t in traces] == ["failed", "failed"], traces   # traced by the asker, not by an adder
    rc, out = _check(path, "asker")
    assert rc == 0 and "OK asker" in out and "2 replies" in out, out


# --------------------------------------------------------------------------------- exact causes, offline

def _doubler_recording(path, ticks=30, service_missed=(), recorder_missed=(), tamper=None, recorder_started_ns=None):
    """A doubler's recording written directly, causes included as a live doubler stamps them: ticks 1..N at
    20 Hz, the doubler's output 1 ms after each tick it got. The service missed the ticks numbered in
    `service_missed`, the recorder those in `recorder_missed` (not their outputs). `tamper`: the n-th output
    whose tick the recording holds is recorded with a wrong value."""
    from sculptbot.runtime.example_services import Doubler
    from sculptbot.interfaces import ServiceInfo
    service = Doubler()
    inst = "d0ub1e4"
    w = RecordingWriter(str(path))
    if recorder_started_ns is not None:  # the recorder started then: after the doubler, if later than T0
        from sculptbot.runtime.recordings import START_METADATA
        w.add_metadata(START_METADATA, {"start_ns": recorder_started_ns})
    info = ServiceInfo(service="doubler", kind="doubler", instance=inst, config=service.config_dict(),
                       inputs={n: i.topic for n, i in service.inputs.items()},
                       outputs={n: o.topic for n, o in service.outputs.items()}, queryables={})
    w.write("_info/doubler", encode(info.with_header(Header(inst, 1, T0))), T0)
    seq, checked, window = 0, 0, [["@start", "", T0, T0]]
    for i in range(1, ticks + 1):
        t = T0 + i * 50_000_000
        if i not in recorder_missed:
            w.write("demo/ticks", encode(Tick(count=i, value=float(i)).with_header(Header("tkr", i, t))), t)
        if i not in service_missed:
            seq += 1
            value = 2.0 * i
            if i not in recorder_missed:
                checked += 1
                value += 1.0 if checked == tamper else 0.0
            cause = [seq, window + [["ticks", "tkr", i, i]]]
            window = []
            w.write("demo/doubled", encode(Tick(count=i, value=value).with_header(
                Header(inst, seq, t + 10**6, cause))), t + 10**6)
    w.close()


@pytest.mark.parametrize("service_missed, recorder_missed", [
    ((), ()), ((1,), ()), ((1, 2, 3, 4, 5), ()), ((), (1,)), ((), (1, 2, 3, 4)), ((1, 2), (1, 2, 3)),
    ((7, 8, 15), ()), ((), (6, 20)), ((3, 9), (4, 10, 11))])
@pytest.mark.parametrize("tamper", [None, 1, 2, 12])
def test_check_is_exact_and_never_hides_a_divergence(tmp_path, service_missed, recorder_missed, tamper):
    """Ticks the service missed (leading or in the middle) are not fed to it, ticks the recorder missed make
    their outputs uncheckable (said, not blamed), and a wrong output anywhere else is a divergence reported on
    that very output: the first one checked included."""
    path = tmp_path / "doubler.mcap"
    _doubler_recording(path, service_missed=service_missed, recorder_missed=recorder_missed, tamper=tamper)
    rc, out = _check(path, "doubler")
    unchecked = len(set(recorder_missed) - set(service_missed))
    if tamper is None:
        assert rc == 0 and "OK doubler" in out, out
        assert f"{30 - len(service_missed) - unchecked} outputs" in out, out
        assert ("not checkable" in out) == bool(unchecked), out
    else:
        assert rc == 1 and "DIVERGENCE in doubler" in out, out
        got = [i for i in range(1, 31) if i not in service_missed]  # the ticks it answered, in order
        tampered = [i for i in got if i not in recorder_missed][tamper - 1]
        assert f"message #{got.index(tampered) + 1} " in out and "value" in out and "count" not in out, out


def test_check_accepts_a_field_added_since_the_recording_at_its_default():
    """A recording from before ScoreRequest had z_weight: the replayed request holds the default (1.0), which
    is what decoding the recorded one gives, so it is no divergence; any other value is, and so is a field
    the recording has that the replay lacks."""
    import msgpack
    import numpy as np

    from sculptbot.interfaces import ScoreRequest
    from sculptbot.runtime.messages import encode
    from sculptbot.runtime.replay_check import Divergence, compare
    req = ScoreRequest(state=np.zeros((64, 3), np.float32), target=np.zeros((4, 3), np.float32),
                       actions=np.array([[0.6, 0.0, 0.23, 0.0, 0.02]]))
    old = msgpack.unpackb(encode(req), raw=False)
    del old["body"]["z_weight"]
    recorded = msgpack.packb(old, use_bin_type=True)
    compare("request", recorded, req)
    with pytest.raises(Divergence, match=r"z_weight \(recorded None, replayed 0.5\)"):
        compare("request", recorded, dataclasses.replace(req, z_weight=0.5))
    extra = msgpack.unpackb(encode(req), raw=False)
    extra["body"]["retired_field"] = 3
    with pytest.raises(Divergence, match="retired_field"):
        compare("request", msgpack.packb(extra, use_bin_type=True), req)


def test_check_outputs_of_unrecorded_inputs_are_not_compared(tmp_path):
    """An output answering a tick the recorder missed cannot be checked (its input is not in the file), so a
    change there passes, with a note; the next output is checked."""
    path = tmp_path / "doubler.mcap"
    _doubler_recording(path, recorder_missed=(1, 2, 3))
    unverifiable = tmp_path / "unverifiable.mcap"
    _rewrite(path, unverifiable, _tamper_nth("demo/doubled", 2, lambda m: dataclasses.replace(m, value=m.value + 1)))
    rc, out = _check(unverifiable, "doubler")
    assert rc == 0 and "3 stretch(es) not checkable" in out and "is not in the recording" in out, out
    first_checked = tmp_path / "first_checked.mcap"
    _rewrite(path, first_checked, _tamper_nth("demo/doubled", 4, lambda m: dataclasses.replace(m, value=m.value + 1)))
    rc, out = _check(first_checked, "doubler")
    assert rc == 1 and "message #4 " in out and "value" in out, out


def test_check_refuses_a_damaged_recording_and_blames_no_service(tmp_path):
    path = tmp_path / "doubler.mcap"
    _doubler_recording(path)
    data = bytearray(path.read_bytes())
    data[len(data) // 3] ^= 0xFF  # a byte inside the one chunk
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    rc, out = _check(damaged, "doubler")
    assert rc == 2 and "corrupt at byte" in out and "DIVERGENCE" not in out, out


def test_check_of_a_recording_cut_short_checks_what_it_holds_and_says_so(tmp_path):
    """A recorder killed mid-write leaves a file without its footer: the messages before the cut are still a
    faithful record, so they are checked, and the output says the file ends early and how to finish it."""
    path = tmp_path / "doubler.mcap"
    _doubler_recording(path)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:int(len(data) * 0.85)])
    rc, out = _check(cut, "doubler")
    assert rc == 0 and "the recording ends early (cut short at byte" in out and "recordings recover" in out, out
    assert "OK doubler" in out and "DIVERGENCE" not in out, out
    stub = tmp_path / "stub.mcap"
    stub.write_bytes(data[:len(data) // 20])   # cut before its first message
    rc, out = _check(stub, "doubler")
    assert rc == 2 and "no messages (the file ends early: cut short" in out, out


def test_playback_skips_a_damaged_chunk_and_says_so(router, tmp_path):
    path = tmp_path / "two_seconds.mcap"
    _two_second_recording(path)
    data = bytearray(path.read_bytes())
    data[len(data) // 3] ^= 0xFF  # inside the one chunk
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    bus = Bus(router)
    try:
        result = play(bus, str(damaged), PlayOptions(rate=20))
        sent, found = result.sent, result.damaged
    finally:
        bus.close()
    assert sent == 0 and found and "corrupt at byte" in found[0], found
    r = subprocess.run(sculptbot_cmd("replay", str(damaged), "--rate", "20", *router.to_args()), cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "DAMAGED: corrupt at byte" in r.stderr, r.stderr


@pytest.mark.parametrize("tamper", [None, 1, 2])
def test_an_instance_started_before_the_recording_is_checked_from_its_first_window(tmp_path, tamper):
    """The doubler started before the recorder (its info is older than the recording): its start cannot be
    re-run as it was, but the inputs of its first window are in the file, so its first output is checked."""
    path = tmp_path / "doubler.mcap"
    _doubler_recording(path, tamper=tamper, recorder_started_ns=T0 + 1)
    rc, out = _check(path, "doubler")
    if tamper is None:
        assert rc == 0 and "30 outputs" in out and "not checkable" not in out, out
    else:
        assert rc == 1 and f"message #{tamper} " in out and "value" in out, out


# --------------------------------------------------------------------------------- bad input, said as such

def _raw_edit(topic, **top):
    """An edit for _rewrite: the payloads on `topic` with their top-level fields (schema, version, ...) set."""
    import msgpack

    def edit(t, payload):
        if t != topic:
            return payload
        return msgpack.packb({**msgpack.unpackb(payload, raw=False), **top}, use_bin_type=True)
    return edit


def _body_edit(topic, **body):
    import msgpack

    def edit(t, payload):
        if t != topic:
            return payload
        message = msgpack.unpackb(payload, raw=False)
        message["body"].update(body)
        return msgpack.packb(message, use_bin_type=True)
    return edit


@pytest.mark.parametrize("topic", ["demo/ticks", "demo/doubled"])
def test_check_refuses_a_message_version_it_cannot_read_and_blames_no_service(tmp_path, topic):
    """A recording made by a newer SculptBot (its ticks or outputs are sculptbot.Tick v2): the replay could only
    feed or produce v1, which says nothing about the service: not checkable (2), never a divergence."""
    path = tmp_path / "doubler.mcap"
    _doubler_recording(path)
    future = tmp_path / "future.mcap"
    _rewrite(path, future, _raw_edit(topic, version=2))
    rc, out = _check(future, "doubler")
    assert rc == 2 and "DIVERGENCE" not in out, out
    assert f"not checkable: the recording holds sculptbot.Tick v2 on {topic}, this SculptBot knows v1" in out, out


@pytest.mark.parametrize("edit, reason", [(_raw_edit("_info/doubler", version=2), "unknown version 2"),
                                          (_body_edit("_info/doubler", config="notadict"), "config: expected map")])
def test_check_says_when_the_service_info_is_unreadable(tmp_path, edit, reason):
    path = tmp_path / "doubler.mcap"
    _doubler_recording(path)
    unreadable = tmp_path / "unreadable.mcap"
    _rewrite(path, unreadable, edit)
    rc, out = _check(unreadable, "doubler")
    assert rc == 2 and "_info/doubler holds a ServiceInfo this version cannot read: " in out and reason in out, out
    assert "no ServiceInfo" not in out, out


def _second_service_info(service, inst, config, t=T0 + 5):
    from sculptbot.interfaces import ServiceInfo
    info = ServiceInfo(service=service, kind="doubler", instance=inst, config=config,
                       inputs={"ticks": "demo/ticks"}, outputs={"doubled": "demo/doubled"}, queryables={})
    return (f"_info/{service}", encode(info.with_header(Header(inst, 1, t))), t)


def test_check_refuses_a_config_that_does_not_load_and_still_checks_the_others(tmp_path, monkeypatch):
    """A config that does not build here, or a start that fails here (weights missing on this machine), is
    refused for that instance, naming it (2); the other services' verdicts are still given."""
    path = tmp_path / "doubler.mcap"
    _doubler_recording(path)
    both = tmp_path / "both.mcap"
    _rewrite(path, both, extra=[_second_service_info("broken", "b40ken", {"factor": "abc"})])
    rc, out = _check(both, "broken", "doubler")
    assert rc == 2, out
    assert "REFUSED broken (instance b40ken): its recorded config {'factor': 'abc'} does not load here: " in out, out
    assert "factor must be a finite number" in out and "OK doubler" in out, out

    from sculptbot.runtime.example_services import Doubler

    def start_fails(self, ctx):
        raise FileNotFoundError("weights /gone.pt: no such file")
    monkeypatch.setattr(Doubler, "start", start_fails)
    rc, out = _check(path, "doubler")
    assert rc == 2 and "REFUSED doubler (instance d0ub1e4): its recorded config" in out, out
    assert "does not load here: weights /gone.pt: no such file (FileNotFoundError)" in out, out


def test_check_of_an_instance_with_no_emissions_says_nothing_was_checked(tmp_path):
    """An instance that made no output or reply is not reported OK: NOTHING TO CHECK. A named service none of
    whose instances could be compared exits 2; an idle instance beside checked ones does not change the exit."""
    path = tmp_path / "doubler.mcap"
    _doubler_recording(path)
    idle = tmp_path / "idle.mcap"
    _rewrite(path, idle, extra=[_second_service_info("idle", "1d1e", {}), _second_service_info("doubler", "d2", {})])
    rc, out = _check(idle, "idle")
    assert rc == 2 and "NOTHING TO CHECK idle (doubler, instance 1d1e)" in out and "OK idle" not in out, out
    rc, out = _check(idle, "doubler")
    assert rc == 0 and "OK doubler" in out and "NOTHING TO CHECK doubler (doubler, instance d2)" in out, out


def test_check_validates_every_name_before_checking_any(tmp_path, monkeypatch, capsys):
    from sculptbot.runtime import replay_check
    from tests.conftest import refused
    path = tmp_path / "doubler.mcap"
    _doubler_recording(path)
    runs = []
    monkeypatch.setattr(replay_check.Check, "run", lambda self: runs.append(self.info.service))
    rc, out = _check(path, "doubler", "nope", "neither")
    assert rc == 2 and "nope: no ServiceInfo" in out and "neither: no ServiceInfo" in out and not runs, out
    with pytest.raises(ValueError, match="doubler more than once"):
        check(str(path), ["doubler", "doubler"])
    refused(capsys, r"^sculptbot replay: error: --check names doubler more than once$",
            ["replay", str(path), "--check", "doubler", "doubler"])
    refused(capsys, r"^sculptbot replay: error: --rate, --loop apply only to playback",
            ["replay", str(path), "--check", "doubler", "--rate", "2", "--loop"])
    assert not runs


@pytest.mark.parametrize("flags, match", [
    (["--topics", "demo//t"], r"argument --topics: 'demo//t' is not a key expression \(Invalid"),
    (["--start-offset", "inf"], r"argument --start-offset: must be a number from 0 to 1e\+07 s, got inf"),
    (["--start-offset", "1e300"], r"argument --start-offset: must be a number"),
    (["--delay", "inf"], r"argument --delay/-d: must be a number from 0 to 60 s"),
    (["--delay", "-1"], r"argument --delay/-d: must be a number from 0 to 60 s, got -1"),
    (["--delay", "nan"], r"argument --delay/-d: must be a number"),
    (["--rate", "1e-300"], r"argument --rate/-r: must be a number from 0.001 to 1000, got 1e-300"),
    (["--rate", "0"], r"argument --rate/-r: must be a number"),
    (["--topics", "nothing/**"], r"--topics nothing/\*\* matches none of the recording's topics \(it holds "
                                 r"demo/t, 1 runtime topics, over 2.000 s\)$"),
    (["--topics", "sculptbot/rv1/demo/t"], r"matches none .* relative to the robot namespace"),
    (["--topics", "_heartbeat/**"], r"matches only runtime topics of the recording, which --include-runtime"),
    (["--start-offset", "2.5"], r"--start-offset 2.5 s is past the last message selected \(it holds demo/t, "),
])
def test_playback_flags_that_select_nothing_or_overflow_are_usage_errors(tmp_path, capsys, flags, match):
    """Refused at once (exit 2, one line naming the flag or what the recording holds), before connecting: no
    bus is given here, so a refusal after connecting would hang or fail otherwise."""
    import re
    from sculptbot.apps.cli import main
    path = tmp_path / "two_seconds.mcap"
    _two_second_recording(path)
    capsys.readouterr()
    try:
        rc = main(["replay", str(path), *flags, "--connect", "tcp/127.0.0.1:1"])
    except SystemExit as exc:  # argparse's own refusal (a flag's type)
        rc = exc.code
    said = [line for line in capsys.readouterr().err.splitlines() if line.startswith("sculptbot")]
    assert rc == 2 and len(said) == 1 and said[0].startswith("sculptbot replay: error: "), said
    assert re.search(match, said[0]) and "Error" not in said[0].replace("Invalid", ""), said


def test_playback_of_a_file_with_no_sculptbot_messages_is_refused(tmp_path, capsys):
    from tests.conftest import refused
    path = tmp_path / "foreign.mcap"
    w = RecordingWriter(str(path))
    w.write_foreign("/points", ("Points", "jsonschema", b"{}"), "json", b'{"x": 1}', T0)
    w.close()
    refused(capsys, r"holds no SculptBot bus messages, nothing to replay \(it holds /points \(json\)",
            ["replay", str(path), "--connect", "tcp/127.0.0.1:1"])


def test_playback_refuses_a_namespace_with_live_services(router, tmp_path, capsys):
    """Replayed messages would reach a live service as its own inputs: refused naming it, unless --into-live.
    A viewer (it shows what it is given) and a recorder (recording a replay is what it is for) are no reason
    to refuse. The recorded robot is named when it differs."""
    import threading
    from sculptbot.apps.cli import main
    from sculptbot.runtime.example_services import Adder, Doubler
    from sculptbot.runtime.recordings import START_METADATA
    from sculptbot.runtime.live import run_live
    from tests.conftest import refused
    path = tmp_path / "rv1.mcap"
    w = RecordingWriter(str(path))
    w.add_metadata(START_METADATA, {"robot": "rv1", "topics": "**", "start_ns": T0})
    w.write("demo/t", encode(Tick(count=1, value=1.0).with_header(Header("rec", 1, T0))), T0)
    w.close()
    argv = ["replay", str(path), "--delay", "0", *router.to_args()]
    stop = threading.Event()
    viewer = type("Viewing", (Doubler,), {"kind": "viewer"})(name="viewer")
    threads = [threading.Thread(target=run_live, args=(svc, router, stop, False)) for svc in (viewer, Adder())]
    live = Bus(router)
    try:
        live.liveliness_token("recorder")
        threads[0].start()
        _until(lambda: any(s == "viewer" for s, _ in live.live_services()))
        assert main(argv) == 0
        threads[1].start()
        _until(lambda: any(s == "adder" for s, _ in live.live_services()))
        line = refused(capsys, rf"services run live on robot {router.robot}: adder; .*--into-live", argv)
        assert "recorder" not in line and "viewer" not in line
        assert main([*argv, "--into-live"]) == 0
        err = capsys.readouterr().err
        assert f"note: recorded on robot rv1, replaying onto robot {router.robot}" in err and "replayed 1" in err
    finally:
        stop.set()
        for t in threads:
            if t.is_alive():
                t.join(10)
        live.close()


def _until(condition, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.1)


def test_playback_says_what_it_skipped_and_keeps_file_order(router, tmp_path):
    """Runtime topics and foreign channels skipped, payloads that are no SculptBot message sent as recorded,
    log times that go backwards sent in file order (counted), and a file that ends early: all said."""
    import msgpack
    path = tmp_path / "mixed.mcap"
    w = RecordingWriter(str(path), compression="none")
    for i, dt in enumerate([2, 0, 1]):  # log times go backwards after the first
        t = T0 + dt * 10_000_000
        w.write("demo/t", encode(Tick(count=i, value=0.0).with_header(Header("rec", i + 1, t))), t)
    w.write("demo/raw", msgpack.packb({"not": "sculptbot"}), T0 + 30_000_000)
    w.write("_heartbeat/x/1", encode(Heartbeat(service="x", instance="1", kind="k", state="running")
                                     .with_header(Header("1", 1, T0))), T0 + 31_000_000)
    w.write_foreign("/points", ("Points", "jsonschema", b"{}"), "json", b'{"x": 1}', T0 + 32_000_000)
    w.close()
    bus = Bus(router)
    try:
        result = play(bus, str(path), PlayOptions(rate=10))
        data = path.read_bytes()
        cut = tmp_path / "cut.mcap"
        cut.write_bytes(data[:len(data) - 40])
        cut_result = play(bus, str(cut), PlayOptions(rate=10))
    finally:
        bus.close()
    assert result.sent == 4 and result.out_of_order == 2 and result.undecodable == 1, result
    note = result.notes()
    assert len(note) == 1 and "1 on runtime topics (--include-runtime plays them)" in note[0], note
    assert "1 on channels of another encoding" in note[0] and "2 logged earlier" in note[0], note
    assert "1 payloads that are no SculptBot message were sent as recorded" in note[0], note
    assert cut_result.unfinished and any("the recording ends early" in n for n in cut_result.notes()), cut_result


def test_a_looped_one_message_recording_does_not_spin(router, tmp_path):
    path = tmp_path / "one.mcap"
    w = RecordingWriter(str(path))
    w.write("demo/t", encode(Tick(count=1, value=1.0).with_header(Header("rec", 1, T0))), T0)
    w.close()
    bus = Bus(router)
    stop_event = threading.Event()
    try:
        threading.Timer(0.5, stop_event.set).start()
        sent = play(bus, str(path), PlayOptions(loop=True), stop=stop_event).sent
    finally:
        bus.close()
    assert 1 <= sent <= 6, sent  # a pass lasts at least replay.LOOP_MIN_PERIOD_S (0.1 s)


def test_an_instance_whose_one_emission_is_the_state_it_started_from_has_nothing_to_check(monkeypatch):
    """A planner restored from its retained state and never asked anything was reported OK, "0 outputs, 0
    replies ... identical": nothing had been compared."""
    from types import SimpleNamespace
    from sculptbot.runtime import replay_check

    class Restored:   # what Check holds after running such an instance: one emission, the retained one
        def __init__(self, index, info):
            self.emissions = {1: object()}
            self.counts, self.errors, self.divergence = replay_check.Counts(inputs=1), 0, None

        def run(self):
            self.counts.notes.append("started from its retained planner/state (emission #1)")
    monkeypatch.setattr(replay_check, "Check", Restored)
    info = SimpleNamespace(service="planner", kind="planner", instance="abc")
    assert replay_check._check_instance(None, info).verdict == "empty"
    compared = type("Compared", (Restored,), {"run": lambda self: setattr(self.counts, "outputs", 1)})
    monkeypatch.setattr(replay_check, "Check", compared)
    assert replay_check._check_instance(None, info).verdict == "ok"


@pytest.mark.parametrize("signame, code", [("SIGINT", 130), ("SIGTERM", 143)])
def test_a_replay_ended_by_a_signal_says_it_was_cut_short(router, tmp_path, signame, code):
    """It used to exit 0 with "replayed 5 messages", as a whole replay does; then 130 for SIGTERM too,
    where every other command exits 143."""
    import signal
    path = tmp_path / "slow.mcap"
    w = RecordingWriter(str(path))
    t0 = 1_700_000_000_000_000_000
    for i in range(20):   # one tick a second
        t = t0 + i * 1_000_000_000
        w.write("demo/t", encode(Tick(count=i, value=0.0).with_header(Header("rec", i + 1, t))), t)
    w.close()
    got = threading.Event()
    with Bus(router) as bus:
        bus.subscribe("demo/t", lambda msg: got.set(), Tick)
        proc = start(router, "replay", str(path), "--delay", "0", stderr=subprocess.PIPE, text=True)
        assert got.wait(60), "the replay never played its first tick"   # playing now: 19 s still to go
    proc.send_signal(getattr(signal, signame))
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == code, err
    assert "interrupted before the end of the recording" in err


def test_check_takes_nan_for_equal_to_nan():
    """Before: a field the recording lacks failed when the replay held its default and that default was NaN
    (ScoreReply.noop_cd), and every divergence also named the NaN fields ("reconstructed_cd (recorded nan,
    replayed nan)"). NaN inside lists and maps counts as equal too."""
    import msgpack
    import numpy as np

    from sculptbot.interfaces import ScoreReply
    from sculptbot.runtime.replay_check import Divergence, compare, same_value
    reply = ScoreReply(cd=np.array([0.1, 0.2]), best=0, best_cd=0.1)
    assert np.isnan(reply.noop_cd) and np.isnan(reply.reconstructed_cd)
    old = msgpack.unpackb(encode(reply), raw=False)
    del old["body"]["noop_cd"]
    compare("reply", msgpack.packb(old, use_bin_type=True), reply)
    with pytest.raises(Divergence) as diverged:
        compare("reply", encode(reply), dataclasses.replace(reply, best_cd=0.2))
    assert "best_cd" in str(diverged.value) and "nan" not in str(diverged.value), diverged.value
    assert same_value([1.0, {"a": [float("nan")]}], (1.0, {"a": [float("nan")]}))
    assert not same_value({"a": float("nan")}, {"a": 0.0}) and not same_value([float("nan")], [])


class _Wire:
    """A stand-in for Bus in play(): keys it would publish, refusing any that is no key expression, as zenoh
    does ("Invalid Key Expr")."""

    def __init__(self):
        self.sent: list[str] = []

    def publisher(self, topic):
        import zenoh
        key = f"sculptbot/wire/{topic}"
        zenoh.KeyExpr(key)
        return type("Publisher", (), {"put_raw": lambda _self, payload: self.sent.append(topic)})()


def test_playback_skips_topics_that_are_no_bus_key_and_plays_the_rest(tmp_path):
    """Before: a recording with a topic "/view2/arm" played some messages, then died with "failed: Invalid
    Key Expr sculptbot/ROBOT//view2/arm" and no summary."""
    path = str(tmp_path / "slash.mcap")
    w = RecordingWriter(path)
    for i in range(6):
        topic = ["demo/t", "/view2/arm", "demo//x"][i % 3]
        w.write(topic, encode(Tick(count=i, value=0.0).with_header(Header("rec", i + 1, T0 + i))), T0 + i)
    w.close()
    wire = _Wire()
    result = play(wire, path, PlayOptions(rate=1000))
    assert wire.sent == ["demo/t", "demo/t"] and result.sent == 2, result
    note = result.notes()
    assert len(note) == 1 and "4 on topics that are no valid bus key (/view2/arm, demo//x), not sent" in note[0], note
    from sculptbot.runtime.replay import contents, refuse_empty_selection
    only = str(tmp_path / "only.mcap")
    w = RecordingWriter(only)
    w.write("/view2/arm", encode(Tick(count=0, value=0.0).with_header(Header("rec", 1, T0))), T0)
    w.close()
    with pytest.raises(ValueError, match="none of its topics is a valid bus key, nothing to replay"):
        refuse_empty_selection(contents(only), PlayOptions())


def test_playback_counts_msgpack_payloads_that_are_no_sculptbot_message(tmp_path):
    """Another tool's msgpack channel (a schema of its own, so not schemaless) was replayed without a word."""
    import msgpack
    from mcap.writer import Writer
    path = str(tmp_path / "foreign.mcap")
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        theirs = w.register_channel("demo/theirs", "msgpack", w.register_schema("other.Thing", "jsonschema", b"{}"))
        ours = w.register_channel("demo/t", "msgpack", w.register_schema("sculptbot.Tick", "jsonschema", b"{}"))
        for i in range(3):
            w.add_message(theirs, T0 + i, msgpack.packb({"x": i}), T0 + i)
        w.add_message(ours, T0 + 5, encode(Tick(count=1, value=0.0).with_header(Header("rec", 1, T0))), T0 + 5)
        w.finish()
    result = play(_Wire(), path, PlayOptions(rate=1000))
    assert result.sent == 4 and result.undecodable == 3, result
    assert "3 payloads that are no SculptBot message were sent as recorded" in result.notes()[0]


def test_check_refuses_when_a_file_the_config_names_holds_other_bytes_than_the_recorded_runs(tmp_path, monkeypatch):
    """The model's weights were recorded by name only: the same name with other weights in it diverged, and
    the report blamed the service. ServiceInfo.files holds their sha256; a mismatch is refused, naming it."""
    from sculptbot.runtime.example_services import Doubler
    path = tmp_path / "doubler.mcap"
    _doubler_recording(path)
    recorded = tmp_path / "with_files.mcap"
    _rewrite(path, recorded, _body_edit("_info/doubler", files={"weights": "a" * 64}))
    monkeypatch.setattr(Doubler, "file_digests", lambda self: {"weights": "b" * 64})
    rc, out = _check(recorded, "doubler")
    assert rc == 2 and "DIVERGENCE" not in out, out
    assert (f"REFUSED doubler (instance d0ub1e4): its weights here (the default) are not the recorded run's "
            f"(sha256 {'a' * 12}... recorded, {'b' * 12}... here)") in out, out
    monkeypatch.setattr(Doubler, "file_digests", lambda self: {"weights": "a" * 64})
    rc, out = _check(recorded, "doubler")
    assert rc == 0 and "OK doubler" in out, out
    rc, out = _check(path, "doubler")   # recorded before ServiceInfo carried files: checked as before
    assert rc == 0 and "OK doubler" in out, out
