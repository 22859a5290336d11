"""The arm service on the simulated FR3: real franky client, real libfranka protocol, real MuJoCo arm.

Grasps execute and report the measured action; bad, out-of-range and concurrent grasps are refused before
anything moves; an injected reflex (franky-sim answers the Move with kReflexAborted, as a real robot does) is
reported and recovered from; with no robot at the address the service stays up, degraded, and replies errors.
"""
from __future__ import annotations

import random
import threading
import time

import numpy as np
import pytest

from sculptbot.runtime.bus import Bus, QueryError
from sculptbot.interfaces import ArmState, ErrorReply, GraspRequest, GraspResult
from sculptbot.runtime.service import Harness, Pending
from sculptbot.runtime.live import run_live
from services.arm.service import ArmService
from services.world.robot import SimRobot

pytest.importorskip("franky")

STAGE_Z = 0.2275 + 0.001


def fast_arm(sim: SimRobot, **kw) -> ArmService:
    """Quicker motions than the real-robot defaults, so a simulated grasp takes seconds. One flat config: the
    service's keys (approach_height) beside the franky backend's (host, dynamics_factor, ...)."""
    return ArmService.from_config_dict(dict(host=sim.address, fingertip_offset_m=sim.fingertip_offset,
                                            realtime="ignore", dynamics_factor=0.6, gripper_speed=0.2,
                                            approach_height=0.03, **kw))


@pytest.fixture(scope="module")
def sim():
    robot = SimRobot(host=None, realtime=0.0)
    robot.start()
    yield robot
    robot.stop()


@pytest.fixture(scope="module")
def arm(sim):
    svc = fast_arm(sim)
    h = Harness(svc)
    assert svc.wait_connected(60), svc.health()
    yield svc, h
    svc.stop(h.runner.ctx)


def grasp(h, action, **kw):
    return h.query("grasp", GraspRequest(action=np.asarray(action, float)), **kw)


def assert_executed(result: GraspResult, action, sim_event=None):
    x, y, z, rz, d = action
    assert result.ok, result.error
    exp = np.array([x, y, max(z, STAGE_Z), rz])
    assert np.allclose(result.executed[:3], exp[:3], atol=0.002), result.executed
    assert abs(result.executed[3] - rz) < 1.0
    assert abs(result.executed[4] - d) < 0.003  # franky-sim's fingers stop ~1.6 mm short of the goal
    if sim_event is not None:  # what the arm measured is what MuJoCo did
        assert np.allclose(result.executed[:3], sim_event.executed[:3], atol=0.0015)
        assert abs(result.executed[4] - sim_event.width) < 0.001


def test_grasp_executes_and_a_concurrent_one_is_refused(arm, sim):
    svc, h = arm
    action = [0.6, 0.01, 0.20, 30.0, 0.02]  # z below the stage: executed at the stage top + 1 mm
    n = len(sim.squeezes())
    pending = h.query_raw("grasp", _encoded(h, action), wait=False)
    assert isinstance(pending, Pending)
    busy = grasp(h, [0.58, -0.02, 0.24, -45.0, 0.01])
    assert isinstance(busy, ErrorReply) and busy.kind == "busy"
    result = h.runner.resolve("grasp", pending)
    assert_executed(result, action, sim.squeezes()[n])
    assert len(sim.squeezes()) == n + 1  # one close: the refused grasp never moved
    assert set(result.timings_s) >= {"above", "descend", "close", "release", "lift", "retreat", "total"}
    print("grasp timings (s):", {k: round(v, 2) for k, v in result.timings_s.items()})
    states = [m for name, m in h.outputs if name == "state"]
    assert {"above", "descend", "close", "open", "retreat", "idle"} <= {s.phase for s in states}
    assert len(states) > 10 and all(isinstance(s, ArmState) for s in states)
    # Back at the observation pose, open.
    r = sim.readout()
    assert np.linalg.norm(r.tip - [0.6, 0.0, 0.325]) < 0.003 and r.width > 0.075


def _at_rest(sim, timeout: float = 10.0):
    """The readout once the arm has stopped settling from whatever it did last (within 0.1 mm in 0.2 s)."""
    deadline = time.monotonic() + timeout
    prev = sim.readout()
    while time.monotonic() < deadline:
        time.sleep(0.2)
        now = sim.readout()
        if np.linalg.norm(now.tip - prev.tip) < 1e-4 and abs(now.width - prev.width) < 1e-4:
            return now
        prev = now
    return prev


@pytest.mark.parametrize("action, why", [
    ([np.nan, 0.0, 0.22, 0.0, 0.02], "NaN"),
    ([0.6, 0.0, np.inf, 0.0, 0.02], "NaN or infinity"),
    ([0.70, 0.0, 0.22, 0.0, 0.02], "x=0.7 outside"),
    ([0.6, 0.0, 0.22, 120.0, 0.02], "rz=120 outside"),
    ([0.6, 0.1, 0.10, 0.0, 0.09], "y=0.1 outside [-0.035, 0.035]; z=0.1 outside"),
    ([0.6, 0.0, 0.22, 0.0], "shape"),
])
def test_bad_actions_are_refused_and_nothing_moves(arm, sim, action, why):
    svc, h = arm
    before, n = _at_rest(sim), len(sim.squeezes())
    reply = grasp(h, action)
    assert isinstance(reply, ErrorReply) and reply.kind == "bad_request" and why in reply.error
    time.sleep(0.2)
    after = sim.readout()
    assert np.linalg.norm(after.tip - before.tip) < 0.0005 and abs(after.width - before.width) < 0.0005
    assert len(sim.squeezes()) == n and not svc._busy


def test_reflex_is_reported_and_recovered(arm, sim):
    svc, h = arm
    errors = svc.robot_errors
    sim.inject_reflex()  # aborts the grasp's first motion, as a collision reflex would
    failed = grasp(h, [0.59, 0.0, 0.23, 0.0, 0.02])
    assert isinstance(failed, GraspResult) and not failed.ok
    assert "reflex" in failed.error and "recovered" in failed.error and "not recovered" not in failed.error
    assert np.all(np.isnan(failed.executed))
    state, details = svc.health()
    assert state == "running" and details["robot_errors"] == errors + 1 and "reflex" in details["last_robot_error"]
    ok = grasp(h, [0.61, -0.015, 0.235, -60.0, 0.012])  # the service is still up and the robot works
    assert_executed(ok, [0.61, -0.015, 0.235, -60.0, 0.012])


def test_no_robot_degraded_and_errors_without_crashing():
    host = f"127.{random.randint(1, 254)}.{random.randint(0, 255)}.{random.randint(1, 254)}"  # nothing there
    svc = ArmService.from_config_dict({"host": host, "realtime": "ignore", "reconnect_period_s": 0.2})
    h = Harness(svc)
    try:
        deadline = time.monotonic() + 10
        while svc.connect_error == "not connected yet" and time.monotonic() < deadline:
            time.sleep(0.05)
        state, details = svc.health()
        assert state == "degraded" and "not connected" in details["robot"]
        reply = grasp(h, [0.6, 0.0, 0.23, 0.0, 0.02])
        assert isinstance(reply, ErrorReply) and reply.kind == "unavailable" and "not connected" in reply.error
        assert grasp(h, [np.nan] * 5).kind == "bad_request"  # input is still checked first
    finally:
        svc.stop(h.runner.ctx)


def test_live_grasp_over_the_bus_then_the_robot_vanishes(router):
    """Live, with the world's gripper hold on: the reply comes only after the world released the squeeze
    (so a render made after the reply shows squeezed clay). Then the robot goes away mid-session.
    A robot of its own: handing the module's robot from one client to the next was refused at times."""
    sim = SimRobot(host=None, realtime=0.0)
    sim.start()
    svc = fast_arm(sim, reconnect_period_s=0.5)
    released = []

    def squeeze_clay(ev):
        time.sleep(1.0)  # the world's clay simulation
        released.append(time.monotonic())
        ev.release()
    sim.on_squeeze, sim.hold_gripper = squeeze_clay, True
    stop = threading.Event()
    thread = threading.Thread(target=run_live, args=(svc, router), kwargs={"stop": stop, "install_signals": False})
    thread.start()
    try:
        assert svc.wait_connected(60), svc.health()  # the old client lets go of the sim server first
        with Bus(router) as bus:
            states = []
            bus.subscribe("arm/state", states.append, ArmState)
            time.sleep(0.3)
            action = [0.575, 0.02, 0.245, 75.0, 0.03]
            result = bus.query("arm/grasp", GraspRequest(action=np.array(action)), GraspResult, timeout=90)
            replied = time.monotonic()
            assert result.ok and sim.squeezes(), result.error   # a failed grasp's reason, not an IndexError
            assert_executed(result, action, sim.squeezes()[-1])
            assert len(released) == 1 and released[0] < replied and result.timings_s["close"] > 1.0
            time.sleep(0.3)
            assert len(states) > 10 and states[-1].phase == "idle"

            sim.stop()  # the robot vanishes: the grasp fails with the reason, the service stays up, degraded
            lost = bus.query("arm/grasp", GraspRequest(action=np.array(action)), GraspResult, timeout=60)
            assert not lost.ok and "NetworkException" in lost.error, lost.error
            time.sleep(1.0)
            state, details = svc.health()
            assert state == "degraded" and not details["connected"]
            with pytest.raises(QueryError, match="not connected") as refused:
                bus.query("arm/grasp", GraspRequest(action=np.array(action)), GraspResult, timeout=10)
            assert refused.value.kind == "unavailable"
    finally:
        sim.on_squeeze, sim.hold_gripper = None, False
        stop.set()
        thread.join(15)
        sim.stop()
    assert not thread.is_alive()


def _encoded(h, action):
    from sculptbot.runtime.messages import encode
    return encode(h._stamp(GraspRequest(action=np.asarray(action, float)), None))


def test_a_named_grasp_runs_once_and_an_interrupted_one_says_whether_it_squeezed(arm, sim):
    """A repeat of a grasp id is answered from the ledger without moving; the ledger is retained state, and a
    restarted arm answers the grasp its previous instance died in as interrupted, by phase."""
    from sculptbot.interfaces import GraspLog
    from services.arm.ledger import GraspLedger
    svc, h = arm
    action = [0.59, 0.0, 0.24, 10.0, 0.03]
    n = len(sim.squeezes())
    first = h.query("grasp", GraspRequest(action=np.asarray(action, float), grasp_id="ep1:0:0"))
    assert first.ok and first.status == "executed" and first.grasp_id == "ep1:0:0", first
    again = h.query("grasp", GraspRequest(action=np.asarray(action, float), grasp_id="ep1:0:0"))
    assert again.ok and again.status == "already_executed" and np.allclose(again.executed, first.executed)
    assert len(sim.squeezes()) == n + 1  # the repeat did not move the robot
    other = h.query("grasp", GraspRequest(action=np.array([0.58, 0.03, 0.24, 45.0, 0.04]), grasp_id="ep1:0:0"))
    assert isinstance(other, ErrorReply) and other.kind == "bad_request" and "already used" in other.error, other
    assert len(sim.squeezes()) == n + 1  # another action under a used id: refused, nothing moved
    logs = [m for name, m in h.outputs if name == "ledger"]
    assert logs[-1].entries["ep1:0:0"]["status"] == "done"
    assert [e.entries["ep1:0:0"]["phase"] for e in logs if "ep1:0:0" in e.entries][1:8] == \
        ["open", "above", "descend", "close", "release", "lift", "retreat"]
    # The action is kept from the start: a restart mid-grasp still knows what the id was used for.
    assert all(np.allclose(e.entries["ep1:0:0"]["requested"], action) for e in logs if "ep1:0:0" in e.entries)

    # What a restarted arm makes of its previous instance's ledger (restore runs it through the same code).
    for phase, status, ok in [("descend", "interrupted_before_squeeze", False),
                              ("close", "interrupted_during_squeeze", False),
                              ("lift", "interrupted_after_squeeze", True)]:
        ledger = GraspLedger.from_message(GraspLog(entries={"ep2:3:0": {"status": "running", "phase": phase}}))
        assert ledger.interrupt_running() == ["ep2:3:0"]
        answer = ledger.answer("ep2:3:0")
        assert answer.status == status and answer.ok == ok and "not run again" in answer.error, answer
    assert GraspLedger().answer("never-seen") is None  # unknown: it runs


def test_a_restarted_arm_restores_its_ledger_and_never_reruns_the_interrupted_grasp():
    """Service.restore on the arm: the custodian's copy of the ledger (here a responder) names a grasp that was
    running; asked again, the new instance answers it as interrupted before it even has a robot."""
    from sculptbot.interfaces import GraspLog
    kept = GraspLog(entries={"ep2:3:0": {"status": "running", "phase": "above"}})
    svc = ArmService.from_config_dict({"host": "127.0.0.9", "realtime": "ignore", "reconnect_period_s": 0.2})
    h = Harness(svc, responders={"_retained/arm/ledger/state": lambda req: kept})
    try:
        reply = h.query("grasp", GraspRequest(action=np.array([0.6, 0.0, 0.23, 0.0, 0.02]), grasp_id="ep2:3:0"))
        assert isinstance(reply, GraspResult) and reply.status == "interrupted_before_squeeze", reply
        assert not reply.ok and "not touched" in reply.error
        assert [m for name, m in h.outputs if name == "ledger"][-1].entries["ep2:3:0"]["status"] == "interrupted"
        fresh = h.query("grasp", GraspRequest(action=np.array([0.6, 0.0, 0.23, 0.0, 0.02]), grasp_id="ep2:4:0"))
        assert isinstance(fresh, ErrorReply) and fresh.kind == "unavailable"  # a new one needs the robot
    finally:
        svc.stop(h.runner.ctx)


def _restarted_arm(kept):
    """An arm with no robot whose previous instance left `kept` (a GraspLog) with the custodian."""
    svc = ArmService.from_config_dict({"host": "127.0.0.9", "realtime": "ignore", "reconnect_period_s": 0.2})
    return svc, Harness(svc, responders={"_retained/arm/ledger/state": lambda req: kept})


def test_a_grasp_id_is_never_answered_for_another_action():
    """The action is checked before the ledger, and a used grasp id asking for another action is refused
    (answering it from the ledger would report a grasp that never ran as done); a true retry is answered."""
    from sculptbot.interfaces import GraspLog
    first = [0.6, 0.0, 0.23, 0.0, 0.02]
    kept = GraspLog(entries={"ep5:0:0": {"status": "done", "phase": "retreat", "requested": first,
                                         "executed": [0.6, 0.0, 0.2285, 0.1, 0.018], "error": ""},
                             "ep5:1:0": {"status": "running", "phase": "above", "requested": first}})
    svc, h = _restarted_arm(kept)
    try:
        def ask(action, gid):
            return h.query("grasp", GraspRequest(action=np.array(action, float), grasp_id=gid))
        for gid in ("ep5:0:0", "ep5:1:0"):  # finished, and interrupted by the restart
            other = ask([0.58, 0.03, 0.24, 45.0, 0.04], gid)
            assert isinstance(other, ErrorReply) and other.kind == "bad_request", other
            assert (f"grasp_id '{gid}' was already used for action [0.6, 0, 0.23, 0, 0.02]; "
                    "this request asks for [0.58, 0.03, 0.24, 45, 0.04]") in other.error
            nan = ask([np.nan] * 5, gid)
            assert nan.kind == "bad_request" and "NaN" in nan.error, nan
            outside = ask([5.0] * 5, gid)
            assert outside.kind == "bad_request" and "outside the workspace limits" in outside.error, outside
        retry = ask(np.array(first) + 1e-9, "ep5:0:0")  # the same action, up to rounding
        assert isinstance(retry, GraspResult) and retry.ok and retry.status == "already_executed", retry
        assert np.allclose(retry.requested, first)
        interrupted = ask(first, "ep5:1:0")
        assert interrupted.status == "interrupted_before_squeeze" and np.allclose(interrupted.requested, first)
    finally:
        svc.stop(h.runner.ctx)


def test_malformed_entries_of_a_restored_ledger_are_dropped_with_a_warning(caplog):
    """Entries of the kept ledger that the arm could not have written are dropped, each with a warning naming
    the grasp id and what was wrong; the sound ones are kept, and the arm serves on."""
    import logging
    from sculptbot.interfaces import GraspLog
    action = [0.6, 0.0, 0.23, 0.0, 0.02]
    sound = {"status": "done", "phase": "retreat", "requested": action,
             "executed": [0.6, 0.0, 0.2285, 0.1, 0.018], "error": ""}
    failed = {"status": "failed", "phase": "above", "requested": action, "executed": [np.nan] * 5,
              "error": "robot error during 'above': reflex; recovered"}
    malformed = {"C": ({"status": "interrupted"}, "no phase"),
                 "B": ({"status": "done", "requested": [1, 2], "executed": "x"}, "requested [1, 2] is not 5"),
                 "N": ({**sound, "requested": [np.nan] * 5}, "is not 5 finite numbers"),
                 "X": ({**sound, "executed": "x"}, "executed 'x' is not 5 numbers"),
                 "I": ({**sound, "executed": [np.inf] * 5}, "executed [inf"),
                 "E": ({**sound, "error": 3}, "error 3 is not text"),
                 "P": ({"status": "running", "phase": 7}, "phase 7"),
                 "S": ({"status": "weird"}, "status 'weird'"),
                 "L": ([1, 2], "not a mapping")}
    kept = GraspLog(entries={"G": sound, "F": failed, **{gid: entry for gid, (entry, _) in malformed.items()}})
    caplog.set_level(logging.WARNING)
    svc, h = _restarted_arm(kept)
    try:
        warnings = [r.getMessage() for r in caplog.records if "malformed" in r.getMessage()]
        for gid, (_, why) in malformed.items():
            assert any(f"{gid!r}" in w and why in w for w in warnings), (gid, warnings)
        assert set(svc.ledger.entries) == {"G", "F"}
        assert set([m for name, m in h.outputs if name == "ledger"][-1].entries) == {"G", "F"}
        for gid in malformed:  # forgotten: each runs as a new grasp (here refused: there is no robot)
            reply = h.query("grasp", GraspRequest(action=np.array(action), grasp_id=gid))
            assert isinstance(reply, ErrorReply) and reply.kind == "unavailable", (gid, reply)
        for gid, ok in (("G", True), ("F", False)):
            known = h.query("grasp", GraspRequest(action=np.array(action), grasp_id=gid))
            assert isinstance(known, GraspResult) and known.status == "already_executed" and known.ok == ok, known
        assert h.runner.errors == len(malformed)  # the refusals above; nothing failed
    finally:
        svc.stop(h.runner.ctx)



def test_workspace_limits_and_periods_are_checked_before_anything_connects():
    """SAFETY: limits check_action could not read (one number, text) failed every grasp, a reversed range
    refused them all, and a range beyond the FR3's reach let it try for it; now the Config refuses them,
    naming the key, so `up --dry-run` and `sculptbot run arm` stop before connecting."""
    for values, match in (({"x_range": [0.5]}, r"x_range must be \[low, high\], two finite numbers"),
                          ({"x_range": ["a", "b"]}, r"x_range must be \[low, high\], two finite numbers"),
                          ({"y_range": [True, 0.03]}, "y_range must be"),
                          ({"rz_range": [float("nan"), 90]}, "rz_range must be"),
                          ({"x_range": [0.63, 0.55]}, "x_range must be .* low < high"),
                          ({"d_range": [0.02, 0.02]}, "d_range must be .* low < high"),
                          ({"d_range": [0.005, 0.09]}, r"d_range must lie within \[0, open_width"),
                          ({"observation": [0.6, 0]}, "observation must be the fingertips' .x, y, z."),
                          ({"observation": [0.6, 0, "up"]}, "observation must be"),
                          ({"observation": [0.6, 0, 0.1]}, "observation z must be above stage_top"),
                          ({"open_width": -0.08}, r"open_width must be in \(0, 0.08\]"),
                          ({"open_width": 0.2}, r"open_width must be in \(0, 0.08\]"),
                          ({"approach_height": 0}, "approach_height must be more than 0"),
                          ({"state_period_s": 0}, "state_period_s must be at least 0.001"),
                          ({"reconnect_period_s": -1}, "reconnect_period_s must be at least 0.1"),
                          ({"hold_closed_s": -1}, "hold_closed_s must be at least 0"),
                          ({"wedged_exit_s": -1}, "wedged_exit_s must be at least 0"),
                          ({"z_range": [0.0, 0.1]}, "z_range .* lies under stage_top"),
                          ({"x_range": [0, 5], "z_range": [-1, 1]}, "beyond its 0.855 m reach"),
                          ({"x_range": [550, 630]}, "beyond its 0.855 m reach"),   # millimetres
                          ({"observation": [0.6, 0, 1.5]}, "observation: .* beyond its 0.855 m reach"),
                          ({"topic": "a b/**"}, "topic must be a key prefix"),
                          ({"topic": "_live"}, "topic must be a key prefix"),
                          ({"topic": "arm/"}, "topic must be a key prefix")):
        with pytest.raises(ValueError, match=match):
            ArmService.check_config({"host": "127.0.0.9", **values})
    ArmService.check_config({"topic": "cell1/arm", "x_range": [0.5, 0.7], "z_range": [0.2, 0.3]})   # a wider cell
