"""The arm service's fault handling on the simulated FR3 (franky-sim: real franky client, real libfranka
protocol): a robot that vanishes while the gripper closes, a gripper that never answers, a reflex that
leaves the fingers low, SDK calls stuck for good, a client that stops waiting, grasp ids across a restart
with no custodian. Each test has a robot of its own where it breaks it.
"""
from __future__ import annotations

import contextlib
import itertools
import json
import logging
import signal
import subprocess
import threading
import time

import numpy as np
import pytest

from sculptbot.interfaces import ErrorReply, GraspLog, GraspRequest, GraspResult, Heartbeat
from sculptbot.runtime.bus import Bus, QueryError
from sculptbot.runtime.service import Harness
from sculptbot.runtime.live import run_live
from services.arm.ledger import LedgerFile
from services.arm.service import ArmService
from services.world.robot import SimRobot
from tests.conftest import ROOT, free_port, start, stop, wait_until
from tests.test_arm import assert_executed, fast_arm, grasp
from tests.test_recorder import wait_live

pytest.importorskip("franky")

SAFE_Z = 0.325  # the observation pose's height: the default safe height


@pytest.fixture
def sim():
    robot = SimRobot(host=None, realtime=0.0)
    robot.start()
    yield robot
    robot.stop()


def _withhold_the_gripper(sim: SimRobot) -> None:
    """The gripper's reply to the next close never comes (the world never releases its squeeze)."""
    sim.hold_gripper, sim.on_squeeze, sim.hold_timeout_s = True, (lambda ev: None), 1e9


def _answer_the_gripper(sim: SimRobot) -> None:
    sim.hold_gripper, sim.on_squeeze = False, None
    for ev in sim.squeezes():
        ev.release()


def test_robot_vanishing_while_the_gripper_closes_fails_fast_and_the_process_serves_on(router, sim, tmp_path):
    """The robot goes away mid-close (its sockets stay open, as with a pulled cable): the grasp fails within
    seconds, not at the 30 s gripper deadline, and the process goes on beating, answering and stopping on
    SIGTERM (freeing the wedged franky gripper used to freeze it for good, holding the GIL)."""
    _withhold_the_gripper(sim)
    log = open(tmp_path / "arm.log", "w")
    arm = start(router, "run", "arm", "--set", f"host={sim.address}", "--set", f"fingertip_offset_m={sim.fingertip_offset}",
                "--set", "realtime=ignore", "--set", "dynamics_factor=0.6", "--set", "gripper_speed=0.2",
                "--set", "approach_height=0.03", "--set", "reconnect_period_s=0.5", cwd=ROOT, stdout=log,
                stderr=subprocess.STDOUT)
    try:
        wait_live(router, "arm", timeout=60)
        with Bus(router) as bus:
            beats = []
            bus.subscribe("_heartbeat/arm/**", beats.append, Heartbeat)
            wait_until(lambda: beats and beats[-1].details.get("connected"), 30, "the arm did not connect")
            stopped = []

            def vanish():
                if sim.wait_squeeze(1, timeout=60) is not None:   # the fingers are closed, the reply withheld
                    time.sleep(0.3)
                    sim.stop()
                    stopped.append(time.monotonic())
            threading.Thread(target=vanish, daemon=True).start()
            result = bus.query("arm/grasp", GraspRequest(action=np.array([0.6, 0.0, 0.23, 0.0, 0.02])), GraspResult,
                               timeout=25)
            replied = time.monotonic()
            assert stopped and replied - stopped[0] < 8, (replied - stopped[0], result.error)
            assert not result.ok and "'close'" in result.error and "not recovered" in result.error, result.error
            n = len(beats)
            time.sleep(2.5)
            assert len(beats) >= n + 2 and beats[-1].state == "degraded", beats[-1]   # still beating
            with pytest.raises(QueryError) as refused:
                bus.query("arm/grasp", GraspRequest(action=np.array([0.6, 0.0, 0.23, 0.0, 0.02])), GraspResult,
                          timeout=5)
            assert refused.value.kind == "unavailable", refused.value
        arm.send_signal(signal.SIGTERM)
        assert arm.wait(15) == 0
    finally:
        stop(arm)
        log.close()
        print((tmp_path / "arm.log").read_text()[-3000:])


def test_a_gripper_that_never_answers_drops_the_connection_and_the_arm_reconnects_by_itself(sim):
    """A withheld gripper reply: past the deadline the gripper is wedged (franky would start no other gripper
    command before it), so the grasp fails "not recovered", health is not running, the connection is let go
    of and opened again by itself (the robot's single connection freed), and the next grasp runs."""
    _withhold_the_gripper(sim)
    # One deadline holds for every motion and the gripper: 10 s, not less, so that the moves before the close
    # finish in time on a loaded 2-core host (at 3 s the move above the clay once ran out first).
    svc = fast_arm(sim, motion_timeout_s=10.0, reconnect_period_s=0.3)
    h = Harness(svc)
    try:
        assert svc.wait_connected(60), svc.health()
        failed = grasp(h, [0.6, 0.0, 0.23, 0.0, 0.02])
        assert isinstance(failed, GraspResult) and not failed.ok, failed
        assert "'close'" in failed.error and "did not finish within 10 s" in failed.error, failed.error
        assert "not recovered" in failed.error, failed.error
        assert svc.health()[0] == "degraded"
        _answer_the_gripper(sim)
        # Reconnected, and healthy again before any grasp succeeded (connecting cleared the robot's errors).
        wait_until(lambda: svc.health()[0] == "running", 20, f"no reconnect: {svc.health()}")
        action = [0.59, 0.01, 0.235, 20.0, 0.025]
        assert_executed(grasp(h, action), action)
    finally:
        _answer_the_gripper(sim)
        svc.stop(h.runner.ctx)


def test_stuck_sdk_calls_and_no_robot_end_the_process_for_its_supervisor(sim):
    """A franky call that never returns, and the robot gone: the heartbeat says what to do, then the process
    exits with status 3 (here the exit is recorded instead) so that `sculptbot up` starts a fresh one."""
    svc = fast_arm(sim, reconnect_period_s=0.2, wedged_exit_s=1.0, connect_grace_s=0.0)
    exits = []
    svc._exit_process = exits.append
    h = Harness(svc)
    never = threading.Event()
    try:
        assert svc.wait_connected(60), svc.health()
        sim.stop()
        with svc._lock:
            with pytest.raises(Exception, match="no answer from the robot"):
                svc.backend._call(never.wait, "a call that never returns", timeout=0.2)
        wait_until(lambda: exits, 15, "no exit")
        assert exits == [3]
        state, details = svc.health()
        assert state == "degraded" and "a call that never returns" in details["stuck_calls"], details
        assert "restart the arm service" in details["robot"], details
    finally:
        never.set()
        svc.stop(h.runner.ctx)


def test_after_a_reflex_in_lift_the_fingers_rise_straight_up_and_a_low_start_rises_first(sim):
    """A reflex aborts the lift with the fingers just above the stage: they rise straight up to the safe
    height at once. A grasp that starts low (the arm left there) also rises first: no move cuts diagonally
    through the clay."""
    svc = fast_arm(sim)
    h = Harness(svc)
    try:
        assert svc.wait_connected(60), svc.health()
        n = len(sim.squeezes())

        def reflex_after_the_squeeze():
            if sim.wait_squeeze(n + 1, timeout=60) is not None:
                sim.inject_reflex()   # no arm motion during close and release: it aborts the lift
        threading.Thread(target=reflex_after_the_squeeze, daemon=True).start()
        action = [0.6, 0.0, 0.23, 0.0, 0.02]
        failed = grasp(h, action)
        # The fingers had closed: the grasp is made (ok), its error kept, so an episode counts it.
        assert failed.ok and failed.status == "failed_after_squeeze", (failed.status, failed.error)
        assert "during 'lift'" in failed.error and "reflex" in failed.error, failed.error
        assert "the squeeze was made before it" in failed.error, failed.error
        assert "rose straight up" in failed.error and "not recovered" not in failed.error, failed.error
        r = sim.readout()
        assert abs(r.tip[2] - SAFE_Z) < 0.004 and np.linalg.norm(r.tip[:2] - action[:2]) < 0.003, r.tip
        assert svc.health()[0] == "running"

        with svc._lock:   # leave the arm low, as a failure it could not rise from would
            svc.backend.move_cartesian([0.6, 0.0, 0.235], 0.0)
        before = len(h.outputs)
        low_start = [0.56, -0.03, 0.21, 0.0, 0.02]
        result = grasp(h, low_start)
        assert_executed(result, low_start)
        assert "rise" in result.timings_s
        states = [m for name, m in h.outputs[before:] if name == "state"]
        low = [s.position for s in itertools.takewhile(lambda s: s.position[2] < SAFE_Z - 0.01, states)]
        assert low and len(low) < len(states), "it never reached the safe height"
        assert all(np.linalg.norm(p[:2] - [0.6, 0.0]) < 0.003 for p in low), low   # straight up from (0.6, 0)
    finally:
        svc.stop(h.runner.ctx)


@contextlib.contextmanager
def _serving(svc, router):
    """svc live on the router's bus in a thread, until the block ends; live before the block begins: the
    CLI's main() closes the buses opened while it runs (sculptbot/apps/cli.py), and that would be the service's."""
    stop_live = threading.Event()
    thread = threading.Thread(target=run_live, args=(svc, router), kwargs={"stop": stop_live, "install_signals": False})
    thread.start()
    try:
        wait_live(router, "arm", timeout=30)
        yield
    finally:
        stop_live.set()
        thread.join(20)


def test_a_client_that_stops_waiting_gets_an_id_to_ask_again_and_asking_again_never_regrasps(router, sim, capsys):
    """`sculptbot arm grasp` names every grasp; its timeout says the grasp may still run and how to ask again
    (exit 1); asked again with that --id while it still runs, the command waits for its result (it used to be
    refused, "busy", exit 2); asked again after it, the arm answers from its ledger and nothing moves."""
    from sculptbot.apps.cli import main
    svc = fast_arm(sim)
    with _serving(svc, router):
        assert svc.wait_connected(60), svc.health()
        n = len(sim.squeezes())
        argv = ["arm", "grasp", "0.6", "0.01", "0.23", "10", "0.02", *router.to_args()]
        capsys.readouterr()
        assert main([*argv, "--timeout", "1"]) == 1
        err = capsys.readouterr().err
        assert "no reply within 1 s; the grasp may still be running" in err and "with the same --id" in err, err
        gid = err.split("grasp id ")[1].split()[0]
        assert f"--id {gid}" in err
        # Asked again: the grasp may still be running (the command then waits for it, tested on its own in
        # test_arm_grasp_asked_again_while_it_runs_waits_for_its_result) or have ended; either way its result.
        assert main([*argv, "--id", gid, "--timeout", "60"]) == 0
        out = json.loads(capsys.readouterr().out)
        assert out["ok"] and out["status"] == "already_executed" and out["grasp_id"] == gid, out
        assert main([*argv, "--id", gid, "--timeout", "30"]) == 0
        out = json.loads(capsys.readouterr().out)
        assert out["ok"] and out["status"] == "already_executed" and out["grasp_id"] == gid, out
        assert len(sim.squeezes()) == n + 1   # one grasp, though asked three times


def test_a_grasp_with_no_router_says_so_at_once(capsys):
    from sculptbot.apps.cli import main
    t0 = time.monotonic()
    assert main(["arm", "grasp", "0.6", "0", "0.23", "0", "0.02", "-e", f"tcp/127.0.0.1:{free_port()}"]) == 1
    err = capsys.readouterr().err
    assert "reached no router or peer" in err and "nothing was sent" in err, err
    assert time.monotonic() - t0 < 6


def test_the_ledger_file_keeps_grasp_ids_across_a_restart_without_a_custodian(sim, tmp_path, caplog):
    """With ledger_file, an arm restarted with no custodian answers a repeat from the file (nothing moves),
    and a grasp that was running when it died as interrupted; a torn last line is skipped with a warning."""
    path = tmp_path / "ledger" / "arm.jsonl"
    action = [0.61, -0.01, 0.24, -30.0, 0.03]
    svc = fast_arm(sim, ledger_file=str(path))
    h = Harness(svc)
    try:
        assert svc.wait_connected(60), svc.health()
        first = h.query("grasp", GraspRequest(action=np.array(action), grasp_id="f1"))
        assert first.ok and first.status == "executed", first
    finally:
        svc.stop(h.runner.ctx)
    with open(path, "a") as f:   # a grasp that was running when the arm died, then a torn line
        f.write(json.dumps({"id": "f2", "entry": {"status": "running", "phase": "above", "requested": action}}) + "\n")
        f.write('{"id": "f3", "entr')
    n = len(sim.squeezes())
    caplog.set_level(logging.WARNING)
    again = fast_arm(sim, ledger_file=str(path))
    h = Harness(again)
    try:
        assert any("line" in r.getMessage() and "skipped" in r.getMessage() for r in caplog.records), caplog.text
        assert not any("grasp ids sent before this start are unknown" in r.getMessage() for r in caplog.records)
        repeat = h.query("grasp", GraspRequest(action=np.array(action), grasp_id="f1"))
        assert repeat.ok and repeat.status == "already_executed" and np.allclose(repeat.executed, first.executed)
        interrupted = h.query("grasp", GraspRequest(action=np.array(action), grasp_id="f2"))
        assert interrupted.status == "interrupted_before_squeeze", interrupted
        assert len(sim.squeezes()) == n   # nothing moved
    finally:
        again.stop(h.runner.ctx)
    assert all(json.loads(line) for line in path.read_text().splitlines())   # rewritten whole at restore


def test_the_ledger_file_stays_bounded(tmp_path, monkeypatch):
    from services.arm import ledger
    monkeypatch.setattr(ledger, "KEEP", 5)
    monkeypatch.setattr(LedgerFile, "COMPACT_AFTER", 20)
    book, disk = ledger.GraspLedger(), LedgerFile(str(tmp_path / "l.jsonl"))
    for i in range(100):
        book.begin(f"g{i}", [0.6, 0.0, 0.23, 0.0, 0.02])
        disk.append(book, f"g{i}")
    assert len(disk.path.read_text().splitlines()) <= 20
    assert list(LedgerFile(str(disk.path)).load().entries) == [f"g{i}" for i in range(95, 100)]


def test_a_start_that_restores_no_ledger_says_earlier_grasp_ids_are_unknown(caplog):
    """No custodian and no ledger_file: a loud warning (a repeat would run again). A custodian that answers
    it keeps nothing (a first start) is no reason for one."""
    caplog.set_level(logging.WARNING)
    cfg = {"host": "127.0.0.9", "realtime": "ignore", "reconnect_period_s": 0.2}
    for responders, warned in (({}, True),
                               ({"_retained/arm/ledger/state": lambda req: ErrorReply(error="none kept", kind="none")},
                                False)):
        caplog.clear()
        svc = ArmService.from_config_dict(cfg)
        h = Harness(svc, responders=responders)
        try:
            said = [r for r in caplog.records if "grasp ids sent before this start are unknown" in r.getMessage()]
            assert bool(said) == warned and all(r.levelno == logging.WARNING for r in said), caplog.text
        finally:
            svc.stop(h.runner.ctx)


def test_kept_ledger_from_the_custodian_and_the_file_merge(tmp_path):
    """Both kept: the file wins for an id both know (it is written before each publish)."""
    path = tmp_path / "l.jsonl"
    action = [0.6, 0.0, 0.23, 0.0, 0.02]
    done = {"status": "done", "phase": "retreat", "requested": action, "executed": [0.6, 0.0, 0.2285, 0.0, 0.018],
            "error": ""}
    path.write_text(json.dumps({"id": "a", "entry": done}) + "\n")
    kept = GraspLog(entries={"a": {"status": "running", "phase": "close", "requested": action},
                             "b": {"status": "running", "phase": "descend", "requested": action}})
    svc = ArmService.from_config_dict({"host": "127.0.0.9", "realtime": "ignore", "ledger_file": str(path)})
    h = Harness(svc, responders={"_retained/arm/ledger/state": lambda req: kept})
    try:
        a = h.query("grasp", GraspRequest(action=np.array(action), grasp_id="a"))
        b = h.query("grasp", GraspRequest(action=np.array(action), grasp_id="b"))
        assert a.status == "already_executed" and b.status == "interrupted_before_squeeze", (a, b)
        assert isinstance(h.query("grasp", GraspRequest(action=np.array(action), grasp_id="c")), ErrorReply)
    finally:
        svc.stop(h.runner.ctx)


def test_arm_grasp_asked_again_while_it_runs_waits_for_its_result(router, capsys):
    """`sculptbot arm grasp ... --id GID` while that grasp still runs on the arm (its first client was
    interrupted): the arm refuses it, kind "running", until it ends; the command waits and prints the
    result, where it used to exit 2 "refused (busy)". An arm that answers "running" twice, then the result."""
    from sculptbot.apps.cli import main
    from sculptbot.interfaces import GraspRequest, GraspResult
    from sculptbot.runtime.live import run_live
    from sculptbot.runtime.service import Endpoint, Queryable, Refused, Service

    class RunningArm(Service):
        kind = "arm"

        def __init__(self):
            super().__init__(name="arm")
            self.queryables = {"grasp": Queryable(Endpoint("arm/grasp", GraspRequest, GraspResult), self.grasp)}
            self.asked = 0

        def grasp(self, ctx, req):
            self.asked += 1
            if self.asked <= 2:
                raise Refused(f"grasp {req.grasp_id} is still running; ask again for its result", kind="running")
            return GraspResult(requested=req.action, executed=req.action, grasp_id=req.grasp_id,
                               status="already_executed")

    arm, stop_live = RunningArm(), threading.Event()
    thread = threading.Thread(target=run_live, args=(arm, router), kwargs={"stop": stop_live, "install_signals": False})
    thread.start()
    try:
        wait_live(router, "arm", timeout=60)   # before main(): it closes the sessions opened while it runs
        capsys.readouterr()
        rc = main(["arm", "grasp", "0.6", "0.01", "0.23", "10", "0.02", "--id", "g1", "--timeout", "60",
                   *router.to_args()])
        printed = capsys.readouterr()
        assert rc == 0 and json.loads(printed.out)["status"] == "already_executed", printed
        assert "grasp g1 is still running on the arm; waiting for its result" in printed.err and arm.asked == 3
    finally:
        stop_live.set()
        thread.join(30)


def test_arm_grasp_says_error_for_a_bad_request_and_failed_for_a_robot_not_there(router, capsys):
    """The CLI's rule (sculptbot/apps/cli.py): wrong input is `error:`, exit 2; the cell's state is `failed:`,
    exit 1. `arm grasp` said "refused (unavailable)" with exit 2 for a robot that was not connected."""
    from sculptbot.apps.cli import main
    svc = ArmService.from_config_dict(dict(host="127.0.0.97", realtime="ignore", reconnect_period_s=0.5))
    with _serving(svc, router):
        capsys.readouterr()
        assert main(["arm", "grasp", "0.9", "0", "0.23", "0", "0.02", "--timeout", "20", *router.to_args()]) == 2
        err = capsys.readouterr().err
        assert "sculptbot arm grasp: error: refused (bad_request): " in err and "x=0.9 outside" in err, err
        assert main(["arm", "grasp", "0.6", "0", "0.23", "0", "0.02", "--timeout", "20", *router.to_args()]) == 1
        err = capsys.readouterr().err
        assert "sculptbot arm grasp: failed: refused (unavailable): robot at 127.0.0.97" in err, err
        with pytest.raises(SystemExit) as usage:   # argparse's own usage error
            main(["arm", "grasp", "0.6", "0", "0.23", "0", "0.02", "--id", "a\tb", *router.to_args()])
        assert usage.value.code == 2 and "printable characters" in capsys.readouterr().err


def test_arm_grasp_names_a_grasp_that_failed_on_the_robot_in_a_failed_line(router, sim, capsys):
    """A result with ok false printed only its JSON (exit 1): a person now reads one `failed:` line too."""
    from sculptbot.apps.cli import main
    svc = fast_arm(sim)
    with _serving(svc, router):
        assert svc.wait_connected(60), svc.health()
        sim.inject_gripper_failure("grasp")   # the fingers stop closing: the grasp fails on the robot
        capsys.readouterr()
        assert main(["arm", "grasp", "0.6", "0.01", "0.23", "10", "0.02", "--timeout", "60", *router.to_args()]) == 1
        captured = capsys.readouterr()
        assert json.loads(captured.out)["ok"] is False
        line = captured.err.strip().splitlines()[-1]
        assert line.startswith("sculptbot arm grasp: failed: grasp ") and "during 'close'" in line, captured.err
