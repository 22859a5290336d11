"""Bus layer: flags, namespacing, typed query errors."""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import pytest

from sculptbot.runtime.bus import Bus, BusConfig, QueryError
from sculptbot.runtime.session import DEFAULT_ROUTER, add_bus_args, config_from_args, zenoh_config
from sculptbot.interfaces import Numbers, Tick, Total


def _parse(*argv):
    p = argparse.ArgumentParser()
    add_bus_args(p)
    return config_from_args(p.parse_args(list(argv)))


def test_default_config_is_loopback_only_without_multicast():
    cfg = _parse()
    assert cfg.connect == [DEFAULT_ROUTER] and cfg.listen == ["tcp/127.0.0.1:0"] and not cfg.multicast_scouting
    conf = json.loads(zenoh_config(cfg).get_json("scouting/multicast/enabled"))
    assert conf is False
    assert json.loads(zenoh_config(cfg).get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]


def test_standard_flags():
    cfg = _parse("--mode", "client", "-e", "tcp/10.0.0.2:7447", "-l", "tcp/0.0.0.0:7448", "--robot", "cell2",
                 "--multicast-scouting", "--no-shm")
    assert (cfg.mode, cfg.connect, cfg.listen, cfg.robot) == ("client", ["tcp/10.0.0.2:7447"],
                                                              ["tcp/0.0.0.0:7448"], "cell2")
    assert cfg.multicast_scouting and cfg.shared_memory is False
    peer = BusConfig(**{**cfg.__dict__, "mode": "peer"})
    assert _parse(*peer.to_args()) == peer  # the launcher passes configs on as flags
    # A client listens nowhere: its flags leave --listen out (it would only be warned about as unused).
    assert "--listen" not in cfg.to_args() and _parse(*cfg.to_args()) == BusConfig(**{**cfg.__dict__,
                                                                                      "listen": BusConfig().listen})


def test_robot_namespaces_keys(router):
    a = Bus(BusConfig(robot="alpha", connect=router.connect))
    b = Bus(BusConfig(robot="beta", connect=router.connect))
    got_a, got_b = [], []
    try:
        assert a.key("x/y") == "sculptbot/alpha/x/y"
        a.subscribe("demo", got_a.append, Tick)
        b.subscribe("demo", got_b.append, Tick)

        time.sleep(1.0)
        pub = a.publisher("demo", Tick)
        for i in range(3):
            pub.put(Tick(count=i, value=0.0))
        time.sleep(0.5)
        assert [m.count for m in got_a] == [0, 1, 2] and [m.header.seq for m in got_a] == [1, 2, 3]
        assert got_b == []
    finally:
        a.close()
        b.close()


def test_query_without_queryable_times_out_with_clear_error(router):
    with Bus(router) as bus:
        with pytest.raises(QueryError, match="no reply") as exc:
            bus.query("nobody/home", Numbers(values=np.zeros(1)), Total, timeout=0.5)
        assert exc.value.kind == "timeout"


def test_serve_replies_errors_for_bad_requests(router):
    with Bus(router) as bus:
        bus.serve("sum", lambda req: Total(total=float(req.values.sum()), count=req.values.size), Numbers)

        time.sleep(0.3)
        assert bus.query("sum", Numbers(values=np.ones(3)), Total).total == 3.0
        with pytest.raises(QueryError, match="bad request") as exc:
            bus.query("sum", Tick(count=1, value=1.0), Total)
        assert exc.value.kind == "bad_request"


def test_large_messages_through_a_reused_publisher_buffer(router):
    """Camera-sized frames go through the publisher's reused encode buffer (zenoh copies it at put): back to
    back, of two sizes, each arrives intact; a small message on the same publisher too."""
    from sculptbot.runtime.messages import Header, decode, encode
    from sculptbot.interfaces import CameraFrame, CameraIntrinsics

    def frame(i, h=480, w=640):
        rng = np.random.default_rng(i)
        return CameraFrame(camera="c", frame=i, capture_ns=i, intrinsics=CameraIntrinsics(w, h, 1., 1., 1., 1.),
                           color=rng.integers(0, 255, (h, w, 3), dtype=np.uint8),
                           depth_mm=rng.integers(0, 2000, (h, w), dtype=np.uint16))
    a = Bus(BusConfig(robot=router.robot, connect=router.connect))
    b = Bus(BusConfig(robot=router.robot, connect=router.connect))
    got = []
    try:
        b.subscribe("frames", got.append, CameraFrame)
        time.sleep(1.0)
        pub = a.publisher("frames", CameraFrame)
        sent = [frame(1), frame(2), frame(3, 240, 320), frame(4), frame(5, 2, 2)]
        stamped = [pub.put(f) for f in sent]
        deadline = time.monotonic() + 10
        while len(got) < len(sent) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert [m.frame for m in got] == [1, 2, 3, 4, 5] and [m.header.seq for m in got] == [1, 2, 3, 4, 5]
        for s, m in zip(stamped, got):
            assert encode(m) == encode(s)  # byte for byte, header included
            assert not m.depth_mm.flags.writeable
        assert decode(encode(stamped[0])).header == Header(a.instance, 1, stamped[0].header.stamp_ns)
    finally:
        a.close()
        b.close()


def test_every_put_query_and_reply_names_msgpack_and_its_schema(router):
    """Zenoh tools and bridges tell types apart by the sample's Encoding, e.g.
    application/msgpack;sculptbot.Tick/1 (sculptbot/runtime/bus.py encoding_for)."""
    import queue as queue_
    seen: queue_.SimpleQueue = queue_.SimpleQueue()
    asked: queue_.SimpleQueue = queue_.SimpleQueue()
    with Bus(router) as bus:
        bus.keep(bus.session.declare_subscriber(bus.key("enc/ticks"), lambda s: seen.put(str(s.encoding))))
        bus.serve("enc/sum", lambda req: (asked.put(req), Total(total=float(req.values.sum()), count=1))[1], Numbers)
        raw_query = bus.session.declare_queryable(bus.key("enc/raw"), lambda q: (asked.put(str(q.encoding)),
                                                                                 q.reply(q.key_expr, b"x"), q.drop()))
        bus.keep(raw_query)
        time.sleep(0.3)
        pub = bus.publisher("enc/ticks", Tick)
        time.sleep(0.3)
        pub.put(Tick(count=1, value=1.0))
        pub.put_raw(b"not a message")
        assert seen.get(timeout=5) == "application/msgpack;sculptbot.Tick/1"
        assert seen.get(timeout=5) == "application/msgpack"
        replies = list(bus.session.get(bus.key("enc/sum"), payload=bus_encode(Numbers(values=np.ones(2)))))
        assert [str(r.ok.encoding) for r in replies] == ["application/msgpack;sculptbot.Total/1"]
        from sculptbot.runtime.messages import MessageError
        with pytest.raises(MessageError):
            bus.query("enc/raw", Numbers(values=np.ones(2)), Total, timeout=2.0)  # b"x" does not decode
        while True:
            item = asked.get(timeout=5)
            if isinstance(item, str):
                assert item == "application/msgpack;sculptbot.Numbers/1"
                break
        errors = list(bus.session.get(bus.key("enc/sum"), payload=bus_encode(Tick(count=1, value=1.0))))
        assert [str(r.err.encoding) for r in errors] == ["application/msgpack;sculptbot.ErrorReply/1"]


def bus_encode(msg):
    from sculptbot.runtime.messages import Header, encode
    return encode(msg.with_header(Header("test", 1, 1)))


def test_a_config_files_mode_and_endpoints_are_used_unless_a_flag_gives_them(tmp_path):
    f = tmp_path / "client.json5"
    f.write_text('{mode: "client", connect: {endpoints: ["tcp/10.0.0.9:7000"]}, '
                 'listen: {endpoints: {peer: ["tcp/127.0.0.1:7001"]}}, scouting: {multicast: {enabled: true}}}')
    cfg = _parse("--config", str(f))
    assert (cfg.mode, cfg.connect, cfg.multicast_scouting) == ("client", ["tcp/10.0.0.9:7000"], True)
    assert json.loads(zenoh_config(cfg).get_json("connect/endpoints")) == ["tcp/10.0.0.9:7000"]
    cfg = _parse("--config", str(f), "--mode", "peer", "-e", "tcp/10.0.0.2:7447", "--no-multicast-scouting")
    assert (cfg.mode, cfg.connect, cfg.listen, cfg.multicast_scouting) == (
        "peer", ["tcp/10.0.0.2:7447"], ["tcp/127.0.0.1:7001"], False)   # the file's listen, for its peer mode
    (tmp_path / "empty.json5").write_text("{}")
    assert _parse("--config", str(tmp_path / "empty.json5")) == BusConfig(config_file=str(tmp_path / "empty.json5"))


@pytest.mark.parametrize("text, why", [("{mode: ", "cannot read it"), ("{mode: 42}", "cannot read it")])
def test_an_unreadable_config_file_is_named(tmp_path, text, why):
    f = tmp_path / "bad.json5"
    f.write_text(text)
    with pytest.raises(ValueError, match=f"--config {f}: zenoh {why}"):
        _parse("--config", str(f))


@pytest.mark.parametrize("flag, value, why", [("-e", "tcp/127.0.0.1:99999", "port in 1..65535"),
                                              ("-l", "udp/1.2.3.4:70000", "port in 1..65535"),
                                              ("-e", "tcp/127.0.0.1:0", "nothing can be connected to"),
                                              ("-e", "tcp/127.0.0.1:port", "port in 1..65535")])
def test_endpoint_ports_are_checked_when_parsed(capsys, flag, value, why):
    with pytest.raises(SystemExit):
        _parse(flag, value)
    assert why in capsys.readouterr().err
    assert _parse("-l", "tcp/127.0.0.1:0").listen == ["tcp/127.0.0.1:0"]   # any free port, to listen on


def test_a_session_that_reaches_nobody_says_so_and_says_when_it_loses_its_router(router, caplog):
    import logging
    from sculptbot.runtime.bus import LinkWatch
    from tests.conftest import free_port
    alone = Bus(BusConfig(robot=router.robot, connect=[f"tcp/127.0.0.1:{free_port()}"]))
    try:
        watch = LinkWatch(alone, logging.getLogger("t.alone"), after_s=0.0)
        watch.check()
        assert not alone.reached() and "has reached no router or peer" in caplog.text
        assert alone.cfg.connect[0] in caplog.text        # naming where it looked
    finally:
        alone.close()
    caplog.clear()
    linked = Bus(router)
    try:
        watch = LinkWatch(linked, logging.getLogger("t.linked"), after_s=0.0)
        deadline = time.monotonic() + 10
        while not linked.reached() and time.monotonic() < deadline:
            time.sleep(0.1)
        watch.check()
        assert linked.reached() and not caplog.text
        linked.session.close()   # as a link that dies: the session has nobody now
        watch.check()
        assert "lost every router and peer" in caplog.text
    finally:
        linked.close()


SLOW_SERVICE = '''
import sys, threading, time
from dataclasses import dataclass
from sculptbot.interfaces import Numbers, Total
from sculptbot.runtime.bus import BusConfig
from sculptbot.runtime.live import run_live
from sculptbot.runtime.ports import Endpoint
from sculptbot.runtime.service import Queryable, Service

class Stuck(Service):
    """Takes every query and never answers (a handler wedged for good)."""
    kind = "stuck"

    @dataclass
    class Config:
        pass

    def __init__(self):
        super().__init__(None, "stuck")
        self.queryables = {"sum": Queryable(Endpoint("demo/stuck", Numbers, Total), self.hold)}

    def hold(self, ctx, request):
        if sys.argv[3] == "busy":   # the whole process busy across the query's first look (8 s), then an answer
            time.sleep(6.0)
            pow(3, 30_000_000)   # one C call holding the GIL: the info query is answered late, or not at all
            time.sleep(2.0)
            return Total(total=float(request.values.sum()), count=int(request.values.size))
        threading.Event().wait()

run_live(Stuck(), BusConfig(robot=sys.argv[1], connect=[sys.argv[2]]))
'''


def test_a_query_whose_server_dies_holding_it_fails_soon_not_at_its_timeout(router, tmp_path):
    """A killed cell used to leave a grasp query waiting its full 120 s: zenoh never closes a query whose
    queryable vanished. Now the query looks, while it waits, whether the instance that has it is still live."""
    import subprocess
    import sys
    import threading

    from tests.test_recorder import wait_live
    script = tmp_path / "stuck.py"
    script.write_text(SLOW_SERVICE)
    proc = subprocess.Popen([sys.executable, str(script), router.robot, router.connect[0], "stuck"])
    try:
        wait_live(router, "stuck", timeout=60)
        with Bus(router) as bus:
            # Killed after the query's first look (8 s), which found the instance serving it.
            threading.Timer(11.0, proc.kill).start()
            t0 = time.monotonic()
            with pytest.raises(QueryError) as lost:
                bus.query("demo/stuck", Numbers(values=np.ones(2)), Total, timeout=120)
            elapsed = time.monotonic() - t0
    finally:
        proc.kill()
        proc.wait(10)
    assert lost.value.kind == "missing" and "stuck, which had the query, went away" in str(lost.value), lost.value
    assert 11 < elapsed < 30, elapsed


def test_a_query_with_only_a_recorder_live_fails_naming_who_is(router):
    """A recorder holds a liveliness token but serves nothing: it used to keep a query waiting its timeout."""
    with Bus(router) as recorder, Bus(router) as bus:
        recorder.liveliness_token("recorder")
        t0 = time.monotonic()
        with pytest.raises(QueryError) as none:
            bus.query("arm/grasp", Numbers(values=np.ones(2)), Total, timeout=60)
        elapsed = time.monotonic() - t0
    assert none.value.kind == "missing" and "serves arm/grasp (live: recorder)" in str(none.value), none.value
    assert elapsed < 20, elapsed


def test_a_long_query_to_a_server_too_busy_to_answer_its_info_still_gets_its_reply(router, tmp_path):
    """The first version of the watch failed such a query at 8 s ("no live service serves it"): the busy
    server answered the info query late, another service in time."""
    import subprocess
    import sys

    from sculptbot.runtime.example_services import Adder
    from sculptbot.runtime.live import run_live
    from tests.test_recorder import wait_live
    import threading
    script = tmp_path / "busy.py"
    script.write_text(SLOW_SERVICE)
    proc = subprocess.Popen([sys.executable, str(script), router.robot, router.connect[0], "busy"])
    stop = threading.Event()
    adder = threading.Thread(target=run_live, args=(Adder(), router), kwargs={"stop": stop, "install_signals": False})
    adder.start()
    try:
        wait_live(router, "stuck", timeout=60)
        wait_live(router, "adder", timeout=60)
        with Bus(router) as bus:
            reply = bus.query("demo/stuck", Numbers(values=np.ones(2)), Total, timeout=90)
        assert reply.total == 2.0
    finally:
        stop.set()
        adder.join(20)
        proc.kill()
        proc.wait(10)
