"""Retained live state: the custodian keeps each service's "/state" output, a restarted service gets it back.

Live over a router: the planner's choice survives a restart of the planner, and a restarted custodian gets
the states back from the services' zenoh-ext caches. Offline (Harness): the world restores its clay.
"""
from __future__ import annotations

import dataclasses
import subprocess
import threading
import time

import msgpack

import numpy as np

from sculptbot.runtime.bus import Bus
from sculptbot.runtime.custodian import Custodian
from sculptbot.runtime.messages import decode
from sculptbot.interfaces import (CalibrationObjectPlace, ClayState, GroundTruthRequest, PlannerChoice, SqueezeRequest,
                                  Tick)
from sculptbot.runtime.service import Harness
from sculptbot.runtime.live import run_live
from services.planner.service import PlannerService
from tests.conftest import wait_until
from tests.test_recorder import wait_live


def _serve(service, cfg):
    stop = threading.Event()
    thread = threading.Thread(target=run_live, args=(service, cfg), kwargs={"stop": stop, "install_signals": False})
    thread.start()
    return stop, thread


def test_a_restarted_planner_carries_on_with_its_choice_and_the_custodian_survives_too(router):
    custodian_bus = Bus(router)
    custodian = Custodian(custodian_bus)
    client = Bus(router)
    stops = []
    try:
        first = PlannerService()
        stop, thread = _serve(first, router)
        stops.append((stop, thread))
        wait_live(router, "planner")
        use = client.publisher("planner/use", PlannerChoice)
        wait_until(lambda: (use.put(PlannerChoice(planner="random", options={"samples": 300})),
                        first.planner.name == "random")[1], 20, "the first planner to take the choice")
        wait_until(lambda: "planner/state" in custodian.kept(), 10, "the custodian to keep planner/state")
        stop.set()
        thread.join(20)

        second = PlannerService()  # configured for geometric, as the launcher would restart it
        stops.append(_serve(second, router))
        wait_until(lambda: second.planner.name == "random", 20, "the restarted planner to restore its choice")
        assert second.options["samples"] == 300

        # A stray message of another type and bytes that are no message at all, on the state topic: neither
        # becomes the planner's state (a restart used to fail on the Tick, every time).
        client.publisher("planner/state", Tick).put(Tick(count=1, value=1.0))
        client.session.put(client.key("planner/state"), b"\xc1 not a message")
        for n in range(20):   # types that do not exist: not kept, so what is kept stays bounded
            client.session.put(client.key("planner/state"), msgpack.packb(
                {"schema": f"made.Up{n}", "version": 1, "header": ["x", 0, 0], "body": {}}))
        wait_until(lambda: Tick.SCHEMA in custodian._last["planner/state"], 10, "the custodian to see the Tick")
        time.sleep(0.5)
        assert sorted(custodian._last["planner/state"]) == [PlannerChoice.SCHEMA, Tick.SCHEMA]
        stop, thread = stops.pop()
        stop.set()
        thread.join(20)
        third = PlannerService()
        stops.append(_serve(third, router))
        wait_until(lambda: third.planner.name == "random", 20, "a planner restarted after the stray state")
        assert third.options["samples"] == 300

        # The custodian itself restarts: it gets the state back from the live planner's cache (history).
        custodian.close()
        custodian_bus.close()
        custodian_bus = Bus(router)
        custodian = Custodian(custodian_bus)
        wait_until(lambda: "planner/state" in custodian.kept(), 10, "a new custodian to fetch the history")
        with custodian._lock:
            kept = decode(custodian._last["planner/state"][PlannerChoice.SCHEMA], expect=PlannerChoice)
        assert kept.planner == "random" and kept.options["samples"] == 300
    finally:
        for stop, thread in stops:
            stop.set()
            thread.join(20)
        custodian.close()
        custodian_bus.close()
        client.close()


def test_a_restarted_world_restores_its_clay_and_calibration_object():
    from services.world.service import WorldService
    config = WorldService.Config(fidelity="fast", simulate_robot=False, threads=1)
    world = WorldService(config)
    h = Harness(world)
    try:
        h.query("squeeze", SqueezeRequest(action=np.array([0.6, 0.0, 0.235, 30.0, 0.02])))
        h.query("calibration_place", CalibrationObjectPlace(yaw_deg=20.0))
        kept = [m for name, m in h.outputs if name == "state"][-1]
        assert isinstance(kept, ClayState) and kept.grasps == 1 and kept.calibration_yaw_deg == 20.0
        before = h.query("ground_truth", GroundTruthRequest(surface_points=512, seed=3))
    finally:
        world.stop(h.runner.ctx)

    restarted = WorldService(config)
    h2 = Harness(restarted, responders={"_retained/world/state": lambda req: kept})
    try:
        after = h2.query("ground_truth", GroundTruthRequest(surface_points=512, seed=3))
        assert after.grasps == 1 and np.array_equal(after.particles, before.particles)
        assert np.array_equal(after.surface, before.surface)
        assert restarted._calibration_pose is not None
        fresh = WorldService(config)  # nobody kept anything: the start cylinder
        h3 = Harness(fresh)
        try:
            assert h3.query("ground_truth", GroundTruthRequest(surface_points=512, seed=3)).grasps == 0
        finally:
            fresh.stop(h3.runner.ctx)
        damaged = dataclasses.replace(kept, x=np.where(np.arange(len(kept.x))[:, None] == 7, np.nan, kept.x))
        wary = WorldService(config)  # a kept clay with a NaN particle: reported, and the start cylinder
        h4 = Harness(wary, responders={"_retained/world/state": lambda req: damaged})
        try:
            assert "NaN or inf in x" in h4.runner.last_error and "starting without it" in h4.runner.last_error
            assert h4.query("ground_truth", GroundTruthRequest(surface_points=512, seed=3)).grasps == 0
        finally:
            wary.stop(h4.runner.ctx)
    finally:
        restarted.stop(h2.runner.ctx)


def test_a_frozen_service_is_listed_gone_from_the_custodians_memory_and_a_stopped_one_is_forgotten(router, tmp_path):
    """SIGSTOP freezes every thread of a service: its heartbeats stop, and seconds later (3-5 s) its
    liveliness token goes too. `status` then lists it from the custodian's last heartbeat, GONE, instead
    of not at all; a service that stops says so and is not listed."""
    import os
    import signal
    from sculptbot.runtime.status import collect
    from tests.conftest import start, stop as stop_proc
    custodian = start(router, "custodian")
    ticker = start(router, "run", "ticker", "--name", "frozen", stderr=subprocess.DEVNULL)
    quitter = start(router, "run", "doubler", "--name", "quitter", stderr=subprocess.DEVNULL)
    # A recorder heartbeats like a service and says it stops too: after every `sculpt`, `status` listed the
    # one it had stopped GONE ("frozen").
    recorder = start(router, "record", "-o", str(tmp_path / "r.mcap"), "--duration", "2", stderr=subprocess.DEVNULL)
    bus = Bus(router)
    try:
        def flags():
            return {r.service: r.flag for r in collect(bus, 0.5)[0]}
        wait_until(lambda: {"custodian": "", "frozen": "", "quitter": ""}.items() <= flags().items(), 30,
                   "the custodian and both tickers to be live")
        assert recorder.wait(60) == 0
        stop_proc(quitter)   # says it stops: forgotten
        os.kill(ticker.pid, signal.SIGSTOP)
        seen = []
        wait_until(lambda: seen.append(flags()) or seen[-1].get("frozen") == "GONE", 40,
                   "the frozen ticker to be listed GONE")
        assert "quitter" not in seen[-1] and "recorder" not in seen[-1] and seen[-1]["custodian"] == ""
        rows = {r.service: r for r in collect(bus, 0.5)[0]}
        assert rows["frozen"].state == "running" and "no token and no heartbeat for" in rows["frozen"].last_error
        assert rows["frozen"].heartbeat_age_s >= 5
    finally:
        os.kill(ticker.pid, signal.SIGCONT)
        for proc in (ticker, quitter, recorder, custodian):
            stop_proc(proc)
        bus.close()


def test_the_custodian_forgets_a_service_when_that_instance_stops_and_remembers_the_latest_64(router):
    from sculptbot.runtime.custodian import MAX_REMEMBERED
    from sculptbot.runtime.messages import encode
    from sculptbot.runtime.schemas import Heartbeat, LastSeenRequest
    bus = Bus(router)
    custodian = Custodian(bus)
    try:
        def beat(service, instance, state="running"):
            custodian._on_heartbeat("", encode(Heartbeat(service=service, instance=instance, kind="ticker",
                                                         state=state, last_error="x" * 2000)))
        beat("planner", "old")
        beat("planner", "new")          # restarted: the new instance is the one remembered
        beat("planner", "old", "stopping")   # the old one's late goodbye does not forget the new one
        seen = custodian._last_seen(LastSeenRequest()).seen
        assert seen["planner"]["instance"] == "new" and len(seen["planner"]["last_error"]) == 500
        beat("planner", "new", "stopping")
        assert "planner" not in custodian._last_seen(LastSeenRequest()).seen
        for n in range(MAX_REMEMBERED + 10):
            beat(f"s{n}", "i")
        seen = custodian._last_seen(LastSeenRequest()).seen
        assert len(seen) == MAX_REMEMBERED and "s0" not in seen and f"s{MAX_REMEMBERED + 9}" in seen
        encode(custodian._last_seen(LastSeenRequest()))   # within LastSeen's bound, with every error at its cut
    finally:
        custodian.close()
        bus.close()
