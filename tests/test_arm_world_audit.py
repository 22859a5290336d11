"""Faults and bad commands a researcher driving the arm through the simulated world meets: grasp ids that are
blank or hold control characters, one grasp id asked for while it runs, a gripper that fails to close or to
open, the arm process killed mid-squeeze and restarted (the ledger answers for that grasp, the new instance
opens the fingers and lifts them out of the clay, the next grasp runs), and the simulated robot killed while
the arm is idle and started again (the arm notices, refuses grasps as unavailable, and reconnects quietly).
"""
from __future__ import annotations

import logging
import random
import signal
import subprocess
import time

import msgpack
import numpy as np
import pytest

from sculptbot.interfaces import ErrorReply, GraspLog, GraspRequest, GraspResult, Heartbeat
from sculptbot.runtime.bus import Bus, QueryError
from sculptbot.runtime.custodian import Custodian
from sculptbot.runtime.messages import decode, encode
from sculptbot.runtime.service import Harness, Pending
from services.arm.backend import quat_to_yaw_deg
from services.arm.service import ArmService
from services.world.robot import SimRobot
from tests.conftest import ROOT, start, stop, wait_until
from tests.test_arm import _encoded, assert_executed, fast_arm, grasp
from tests.test_recorder import wait_live

pytest.importorskip("franky")

SAFE_Z = 0.325  # the observation height: the default safe height
ACTION = [0.6, 0.0, 0.23, 0.0, 0.02]


def _nowhere() -> str:
    return f"127.{random.randint(1, 254)}.{random.randint(0, 255)}.{random.randint(1, 254)}"  # nothing there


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


def test_malformed_grasp_requests_are_refused_naming_what_was_wrong():
    svc = ArmService.from_config_dict({"host": _nowhere(), "realtime": "ignore", "reconnect_period_s": 0.2})
    h = Harness(svc)
    try:
        good = msgpack.unpackb(_encoded(h, ACTION), raw=False)

        def raw(**body):
            return h.query_raw("grasp", msgpack.packb({**good, "body": {**good["body"], **body}}, use_bin_type=True))
        for reply, match in ((raw(action=[0.6, 0.0, 0.23, 0.0, 0.02]), "GraspRequest.action: expected array"),
                             (raw(grasp_id=7), "GraspRequest.grasp_id: expected str, got int"),
                             (raw(speed=1.0), "unknown fields ['speed']")):
            assert isinstance(reply, ErrorReply) and reply.kind == "bad_request" and match in reply.error, reply
        # A blank id reads as none at all in logs and replies; a newline splits the log line naming it.
        for gid in ("   ", "ep1:0\n0", "ep1\t0"):
            reply = h.query("grasp", GraspRequest(action=np.array(ACTION), grasp_id=gid))
            assert isinstance(reply, ErrorReply) and reply.kind == "bad_request", (gid, reply)
            assert f"grasp_id {gid!r} must be printable text" in reply.error and "nothing moved" in reply.error
        # A value just outside a limit is written in full, not rounded onto the limit ("rz=-90 outside [-90, 90]").
        reply = h.query("grasp", GraspRequest(action=np.array([0.6, 0.0, 0.23, -90.0000001, 0.02])))
        assert "rz=-90.0000001 outside [-90, 90]" in reply.error, reply
        # Still serving: a sound request gets as far as the (absent) robot.
        reply = h.query("grasp", GraspRequest(action=np.array(ACTION), grasp_id="ep1:0:0"))
        assert isinstance(reply, ErrorReply) and reply.kind == "unavailable", reply
    finally:
        svc.stop(h.runner.ctx)


def test_a_grasp_id_asked_for_while_it_runs_is_answered_running_and_runs_once(arm, sim):
    svc, h = arm
    n = len(sim.squeezes())
    pending = h.query_raw("grasp", encode(h._stamp(GraspRequest(action=np.array(ACTION), grasp_id="run1"), None)),
                          wait=False)
    assert isinstance(pending, Pending)
    again = h.query("grasp", GraspRequest(action=np.array(ACTION), grasp_id="run1"))
    assert isinstance(again, ErrorReply) and again.kind == "running", again
    other_action = h.query("grasp", GraspRequest(action=np.array([0.58, 0.02, 0.24, 30.0, 0.03]), grasp_id="run1"))
    assert isinstance(other_action, ErrorReply) and other_action.kind == "bad_request", other_action
    assert "already used" in other_action.error
    other_grasp = h.query("grasp", GraspRequest(action=np.array(ACTION), grasp_id="run2"))
    assert isinstance(other_grasp, ErrorReply) and other_grasp.kind == "busy", other_grasp
    first = h.runner.resolve("grasp", pending)
    assert_executed(first, ACTION)
    repeat = h.query("grasp", GraspRequest(action=np.array(ACTION), grasp_id="run1"))
    assert repeat.status == "already_executed" and np.allclose(repeat.executed, first.executed), repeat
    assert len(sim.squeezes()) == n + 1   # asked four times, squeezed once; run2 never started
    assert "run2" not in svc.ledger.entries


def test_a_gripper_that_fails_to_close_fails_the_grasp_and_the_fingers_leave_the_clay(arm, sim):
    svc, h = arm
    n = len(sim.squeezes())
    sim.inject_gripper_failure("grasp")
    failed = grasp(h, [0.59, 0.01, 0.23, 15.0, 0.02])
    assert isinstance(failed, GraspResult) and not failed.ok and failed.status == "failed", failed
    assert "during 'close'" in failed.error and "Command failed" in failed.error, failed.error
    assert "the clay may be squeezed" in failed.error and "rose straight up" in failed.error, failed.error
    r = sim.readout()
    assert abs(r.tip[2] - SAFE_Z) < 0.004 and r.width > 0.075, (r.tip, r.width)
    assert len(sim.squeezes()) == n and svc.health()[0] == "running"
    assert_executed(grasp(h, ACTION), ACTION)


def test_a_gripper_that_fails_to_open_after_the_squeeze_opens_before_rising(arm, sim):
    """The release fails: the squeeze was made (ok, failed_after_squeeze); the fingers are opened again
    before they rise, so they never carry clay up."""
    svc, h = arm
    with svc._lock:   # open at the start (as any grasp leaves them): the release is then the grasp's first move
        svc._open_if_needed(None)
    sim.inject_gripper_failure("move")
    result = grasp(h, [0.61, -0.01, 0.235, -20.0, 0.025])
    assert result.ok and result.status == "failed_after_squeeze", (result.status, result.error)
    assert "during 'release'" in result.error and "Command failed" in result.error, result.error
    assert "rose straight up" in result.error and "not recovered" not in result.error, result.error
    r = sim.readout()
    assert abs(r.tip[2] - SAFE_Z) < 0.004 and r.width > 0.075, (r.tip, r.width)


def _arm_process(router, sim, log):
    return start(router, "run", "arm", "--set", f"host={sim.address}", "--set",
                 f"fingertip_offset_m={sim.fingertip_offset}", "--set", "realtime=ignore", "--set",
                 "dynamics_factor=0.6", "--set", "gripper_speed=0.2", "--set", "approach_height=0.03",
                 "--set", "reconnect_period_s=0.5",
                 # The simulated FR3 lags on a loaded machine: a settle past 2 s failed a grasp 1 run in 4 while
                 # two test suites shared the 2 cores ("unreachable or blocked?"); timing is not what is tested.
                 "--set", "settle_timeout_s=10", cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)


def test_an_arm_killed_mid_squeeze_is_answered_from_the_ledger_and_its_successor_clears_the_clay(router, tmp_path):
    """SIGKILL while the fingers are closed on the clay. The new instance answers that grasp id as interrupted
    (never run again), opens the fingers and rises straight up out of the clay by itself, and the next grasp
    runs; the robot squeezed once per grasp."""
    sim = SimRobot(host=None, realtime=0.0)
    sim.start()
    custodian_bus = Bus(router)
    custodian = Custodian(custodian_bus)
    log = open(tmp_path / "arm.log", "w")
    arm = again = None

    def kept_phase():
        with custodian._lock:
            kept = custodian._last.get("arm/ledger/state", {}).get(GraspLog.SCHEMA)
        return kept and decode(kept, expect=GraspLog).entries.get("k1", {}).get("phase")

    def kill_mid_squeeze(ev):   # the world's hand-over: fingers closed and at rest, the gripper's reply withheld
        wait_until(lambda: kept_phase() == "close", 10, "the custodian to keep the grasp in 'close'")
        arm.send_signal(signal.SIGKILL)
        arm.wait(10)
        ev.release()
    try:
        arm = _arm_process(router, sim, log)
        wait_live(router, "arm", timeout=60)
        with Bus(router) as bus:
            beats = []
            bus.subscribe("_heartbeat/arm/**", beats.append, Heartbeat)
            wait_until(lambda: beats and beats[-1].details.get("connected"), 60, "the arm to connect")
            sim.hold_gripper, sim.on_squeeze = True, kill_mid_squeeze
            with pytest.raises(QueryError):   # the arm died under the query; re-sent, it found none live
                bus.query("arm/grasp", GraspRequest(action=np.array(ACTION), grasp_id="k1"), GraspResult, timeout=60)
            assert arm.returncode == -signal.SIGKILL and len(sim.squeezes()) == 1
            sim.hold_gripper, sim.on_squeeze = False, None
            low = sim.readout()
            assert low.tip[2] < 0.24 and low.width < 0.03, (low.tip, low.width)   # left in the clay, closed

            again = _arm_process(router, sim, log)
            wait_live(router, "arm", timeout=60)
            answer = wait_until(lambda: _ask(bus, "k1"), 30, "the new arm to answer k1")
            assert answer.status == "interrupted_during_squeeze" and not answer.ok, answer
            assert "not run again" in answer.error
            # Cleared by itself, no grasp asked: fingers open, straight up from where they were.
            cleared = wait_until(lambda: (r := sim.readout()).width > 0.075 and abs(r.tip[2] - SAFE_Z) < 0.004 and r,
                                 30, "the new arm to open the fingers and rise")
            assert np.linalg.norm(cleared.tip[:2] - low.tip[:2]) < 0.003, (cleared.tip, low.tip)
            nxt = wait_until(lambda: _ask(bus, "k2", [0.59, 0.01, 0.235, -30.0, 0.025]), 60, "the next grasp")
            assert nxt.status == "executed", nxt
            assert_executed(nxt, [0.59, 0.01, 0.235, -30.0, 0.025])
            assert "rise" not in nxt.timings_s   # nothing left to rise from
            assert len(sim.squeezes()) == 2 and _ask(bus, "k1").status == "interrupted_during_squeeze"
    finally:
        for proc in (arm, again):
            if proc is not None:
                stop(proc)
        log.close()
        custodian.close()
        custodian_bus.close()
        sim.stop()
        print((tmp_path / "arm.log").read_text()[-3000:])


def _ask(bus, gid, action=ACTION):
    """The arm's reply to grasp `gid`, or None while it is not there yet (missing, not connected)."""
    try:
        return bus.query("arm/grasp", GraspRequest(action=np.array(action), grasp_id=gid), GraspResult, timeout=60)
    except QueryError as exc:
        if exc.kind in ("missing", "unavailable"):
            return None
        raise


def test_a_robot_gone_while_the_arm_is_idle_is_noticed_and_its_return_waited_for_quietly(caplog):
    """The simulated world killed between grasps: the arm notices by itself (it used to say connected, then
    failed the next grasp on its first read), refuses grasps as unavailable with the reason, and waits for
    the robot at INFO (it warned at once to restart the arm service); a robot back on that address is
    reconnected and grasps again."""
    sim = SimRobot(host=None, realtime=0.0)
    sim.start()
    address = sim.address
    grace = 4.0
    svc = fast_arm(sim, reconnect_period_s=0.3, connect_grace_s=grace)
    h = Harness(svc)
    back = None
    try:
        assert svc.wait_connected(60), svc.health()
        caplog.set_level(logging.INFO, logger=svc.log.name)
        time.sleep(grace + 0.5)   # past the grace counted from the start: only one counted from the drop is quiet
        dropped = time.time()     # the clock log records carry
        sim.stop()
        wait_until(lambda: not svc.health()[1]["connected"], 20, "the arm to notice the robot is gone")
        state, details = svc.health()
        assert state == "degraded" and details["robot"].startswith("not connected for"), details
        refused = grasp(h, ACTION)
        assert isinstance(refused, ErrorReply) and refused.kind == "unavailable", refused
        assert "not connected (" in refused.error and "()" not in refused.error, refused.error
        def tries():   # connect attempts that failed since the drop
            return [r for r in caplog.records if r.created >= dropped and "robot not reachable" in r.getMessage()]
        wait_until(tries, 30, "a failed reconnect")   # before the robot is back: else none need fail
        back = SimRobot(host=address, realtime=0.0)
        back.start()
        assert svc.wait_connected(60), svc.health()
        assert tries()[0].levelno == logging.INFO, [(r.levelname, r.getMessage()) for r in tries()]
        assert all(r.created >= dropped + grace for r in caplog.records
                   if r.levelno >= logging.WARNING and "restart the arm" in r.getMessage())
        assert any("reconnected to the robot" in r.getMessage() for r in caplog.records), caplog.text
        action = [0.6, -0.01, 0.235, 40.0, 0.03]
        assert_executed(grasp(h, action), action)
    finally:
        svc.stop(h.runner.ctx)
        if back is not None:
            back.stop()
        sim.stop()


def test_a_close_cut_short_by_a_new_client_does_not_withhold_the_next_gripper_reply():
    """The world's gripper hold engages as the fingers start closing and waits for the squeeze; a client that
    dies mid-close (its successor opening the fingers before they came to rest) fires none. The opening's
    reply used to be withheld for hold_timeout_s (30 s in the world: as long as the arm's own deadline, which
    then took the gripper for wedged and dropped the connection)."""
    import franky
    from services.arm.franky_backend import _abandon, release_connections
    sim = SimRobot(host=None, realtime=0.0, hold_gripper=True, hold_timeout_s=30.0)
    sim.on_squeeze = lambda ev: ev.release()
    sim.start()
    try:
        first = franky.Gripper(sim.address)
        assert first.move(0.08, 0.2)
        closing = first.grasp_async(0.02, 0.02, 60.0, 1.0, 1.0)   # slow: 3 s to close
        wait_until(lambda: sim._hold_closing, 10, "the hold to engage")
        _abandon(first, closing)   # the client dies (never freed: services/arm/franky_backend.py)
        assert release_connections(sim.address) >= 1
        second = franky.Gripper(sim.address)
        opening = second.move_async(0.08, 0.2)
        assert opening.wait(10) and opening.get(), "the opening's reply was withheld"
        assert len(sim.squeezes()) == 0 and sim.readout().width > 0.075
        _abandon(second, opening)
        release_connections(sim.address)
    finally:
        sim.stop()


def test_the_hand_is_cleared_when_the_interrupted_grasp_is_known_only_after_the_robot_connected(sim, tmp_path,
                                                                                               monkeypatch):
    """restore() (which finds the grasp the previous instance died in) runs after start(), whose reconnector
    may connect first (a slow custodian or ledger file): the hand was then left in the clay, and cleared
    unasked at some later reconnect. Now the idle arm clears it."""
    from services.arm.ledger import GraspLedger, LedgerFile
    _leave_the_hand_low(sim)
    path = tmp_path / "ledger.jsonl"
    book, disk = GraspLedger(), LedgerFile(str(path))
    book.begin("k9", ACTION)
    disk.append(book, "k9")   # running when that instance died
    merge = ArmService._merge_ledger_file

    def slow_merge(self):   # the ledger read ends only once the robot is connected
        assert self.wait_connected(60)
        merge(self)
    monkeypatch.setattr(ArmService, "_merge_ledger_file", slow_merge)
    svc = fast_arm(sim, ledger_file=str(path), reconnect_period_s=0.3)
    h = Harness(svc)
    try:
        assert sim.readout().tip[2] < SAFE_Z - 0.05   # still low when the robot connected
        cleared = wait_until(lambda: (r := sim.readout()).width > 0.075 and abs(r.tip[2] - SAFE_Z) < 0.004 and r,
                             30, "the idle arm to clear the hand")
        assert cleared and not svc._interrupted
    finally:
        svc.stop(h.runner.ctx)


def _leave_the_hand_low(sim) -> None:
    low = fast_arm(sim)
    h = Harness(low)
    try:
        assert low.wait_connected(60), low.health()
        with low._lock:   # where a killed instance may leave the hand: low in the clay, over the stage
            # At the yaw it has: a turn as well (from the last test's -90 degrees) outlasted the settle time
            # under load, "fingertips stopped 0.7 mm / 4.7 deg from the target".
            yaw = quat_to_yaw_deg(low.backend.tcp_pose()[1])
            low.backend.move_cartesian([0.6, 0.0, SAFE_Z], yaw, None)
            low.backend.gripper_move(low.config.open_width, None)
            low.backend.move_vertical(0.24, None)
    finally:
        low.stop(h.runner.ctx)


def test_the_hand_is_cleared_after_a_second_crash_that_came_before_the_clear(sim, tmp_path):
    """The instance after a crash mid-grasp marks that grasp interrupted; if it dies too before the robot
    connects, the third one used to see an interrupted grasp, not a running one, and left the hand in the
    clay. The mark `clear_pending` stays in the ledger until the hand is clear: the third clears it, and
    drops the mark, so a fourth does not move."""
    from services.arm.ledger import GraspLedger, LedgerFile
    _leave_the_hand_low(sim)
    path = tmp_path / "ledger.jsonl"
    book, disk = GraspLedger(), LedgerFile(str(path))
    book.begin("k7", ACTION)
    book.phase("k7", "close")
    assert book.interrupt_running() == ["k7"]   # what the second instance wrote before it died
    disk.append(book, "k7")
    svc = fast_arm(sim, ledger_file=str(path), reconnect_period_s=0.3)
    h = Harness(svc)
    try:
        cleared = wait_until(lambda: (r := sim.readout()).width > 0.075 and abs(r.tip[2] - SAFE_Z) < 0.004 and r,
                             30, "the arm to clear the hand after the twice-interrupted grasp")
        assert cleared
        wait_until(lambda: LedgerFile(str(path)).load().awaiting_clear() == [], 10, "the mark dropped on disk")
        assert svc.ledger.answer("k7").status == "interrupted_during_squeeze"   # still answered as before
    finally:
        svc.stop(h.runner.ctx)


def test_the_clear_mark_is_checked_like_every_kept_field():
    from services.arm.ledger import GraspLedger, entry_problem
    book = GraspLedger()
    book.begin("k1", ACTION)
    book.interrupt_running()
    entry = book.entries["k1"]
    assert entry["clear_pending"] is True and entry_problem(entry) == "" and book.awaiting_clear() == ["k1"]
    assert entry_problem({**entry, "clear_pending": "yes"}) == "clear_pending 'yes' is not true or false"
    book.cleared("k1")
    assert book.awaiting_clear() == [] and "clear_pending" not in book.entries["k1"]


def test_a_grasp_accepted_while_the_idle_poll_lost_the_robot_is_refused_unavailable_and_forgotten(sim, tmp_path):
    """The idle poll holds the robot for its state read; a grasp accepted meanwhile waits for it. When that read
    lost the connection, the grasp used to run on the dropped connection and fail on the robot. Now it is
    refused `unavailable`, nothing moved, and its id is forgotten (in the ledger file too): the caller's retry
    of the same id runs once the arm has reconnected."""
    from services.arm.ledger import LedgerFile
    path = tmp_path / "ledger.jsonl"
    svc = fast_arm(sim, ledger_file=str(path), reconnect_period_s=30.0)   # the poller sleeps through the test
    h = Harness(svc)
    try:
        assert svc.wait_connected(60), svc.health()
        squeezes = len(sim.squeezes())
        svc.ledger.begin("old", ACTION)
        svc.ledger.interrupt_running()   # an earlier instance's grasp, the hand not yet cleared after it
        with svc._lock:   # the idle poll's read, under way
            pending = h.query("grasp", GraspRequest(action=np.array(ACTION), grasp_id="p1"), wait=False)
            assert isinstance(pending, Pending)
            svc.backend.close("the idle poll's read lost the robot")
        reply = h.runner.resolve("grasp", pending)
        assert isinstance(reply, ErrorReply) and reply.kind == "unavailable", reply
        assert "not connected" in reply.error and "nothing moved" in reply.error
        assert "p1" not in svc.ledger.entries and "p1" not in LedgerFile(str(path)).load().entries
        assert len(sim.squeezes()) == squeezes
        assert svc.ledger.awaiting_clear() == ["old"] and svc._interrupted == ["old"]   # kept: nothing moved
        with svc._lock:   # as the reconnector would, 30 s on
            svc.backend.connect()
        again = h.query("grasp", GraspRequest(action=np.array(ACTION), grasp_id="p1"))
        assert isinstance(again, GraspResult) and again.ok and again.status == "executed", again
        assert svc.ledger.awaiting_clear() == []   # this grasp began clear of the clay: the mark is dropped
        assert LedgerFile(str(path)).load().awaiting_clear() == []
    finally:
        svc.stop(h.runner.ctx)
