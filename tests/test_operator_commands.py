"""The operator's commands under bad conditions: `sculptbot status` (a degraded service's reason readable, a
wrong --robot named), `sculptbot calibrate` (an unwritable --out, --manual with no one at stdin, a camera lost
mid-capture, Ctrl-C while the object comes off the stage, Ctrl-C while open3d loads), `sculptbot arm grasp`
interrupted, and `collect` with an --out that is not its dataset."""
from __future__ import annotations

import builtins
import dataclasses
import io
import os
import queue
import signal
import time

import numpy as np
import pytest

from sculptbot.runtime.schemas import Heartbeat
from sculptbot.runtime.status import format_details, format_rows, status_rows
from tests import test_dataset_file
from tests.conftest import refused

unwritable = test_dataset_file.unwritable   # the fixture: a folder this process cannot write in


def heartbeat(service: str, state: str, details: dict, last_error: str = "") -> Heartbeat:
    return Heartbeat(service=service, instance="i1", kind=service, state=state, uptime_s=10.0, handled=3, errors=0,
                     last_error=last_error, period_s=1.0, details=details)


def test_status_shows_why_a_service_is_degraded_first_and_whole_below_the_table():
    why = ("round 2: no cloud: the colour threshold selects nothing (LAB min (None, None, None), max (None, -5.0, "
           "None)) among 45736 pixels with depth in the stage volume's range")
    rows = status_rows([("fusion", "i1"), ("world", "i1")],
                       {("fusion", "i1"): (heartbeat("fusion", "degraded", {"rounds": 16, "errors": 15, "flagged": 0,
                                                                             "pending": [], "problem": why}), 0.2),
                        ("world", "i1"): (heartbeat("world", "running", {"grasps": 2}), 0.3)}, 1.5)
    fusion = rows[0]
    assert fusion.last_error.startswith(f"problem: {why}; rounds: 16"), fusion.last_error   # counters after
    table = format_rows(rows)
    line = next(t for t in table.splitlines() if t.startswith("fusion"))
    assert "problem: round 2: no cloud" in line and line.endswith("..."), line   # a cut text says so
    details = format_details(rows)
    assert details.startswith("fusion/i1 (degraded): problem: round 2") and "world" not in details, details
    assert " ".join(details.split()).endswith("stage volume's range; rounds: 16; errors: 15; flagged: 0; pending: []")
    assert format_details(rows[1:]) == ""   # a running service has nothing below the table


def test_status_of_an_empty_namespace_names_where_services_run(router, capsys):
    from sculptbot.apps.cli import main
    from sculptbot.runtime.bus import Bus
    elsewhere = dataclasses.replace(router, robot=router.robot + "-cell")
    with Bus(elsewhere) as other:
        other.liveliness_token("cam0")
        capsys.readouterr()
        assert main(["status", "--timeout", "0.5", *router.to_args()]) == 0
    out = capsys.readouterr().out
    assert f"no services on robot {router.robot!r}" in out, out
    assert f"{elsewhere.robot!r}" in out and "--robot " in out, out


def test_calibrate_refuses_an_unwritable_out_and_manual_with_no_input_before_anything_is_placed(
        unwritable, router, capsys, monkeypatch, tmp_path):
    line = refused(capsys, rf"calibrate: error: --out .*cal.yaml: cannot write in {unwritable} ",
                   ["calibrate", "--out", str(unwritable / "cal.yaml"), "--robot", "nobody-here"])
    assert ".cal.yaml." not in line, line   # the folder, not a temporary file's name
    monkeypatch.setattr("sys.stdin", io.StringIO(""))   # stdin at its end: `< /dev/null`, a script
    line = refused(capsys, r"calibrate: error: --manual waits for Enter .* which is closed",
                   ["calibrate", "--manual", "--out", str(tmp_path / "cal.yaml"), *router.to_args()])
    assert not (tmp_path / "cal.yaml").exists()


class _Publisher:
    def __init__(self):
        self.sent = []

    def put(self, msg):
        self.sent.append(int(msg.count))


def test_a_capture_round_that_a_camera_never_completes_says_which_and_keeps_what_came():
    """_capture_round gives up after --timeout with IncompleteRound: the cameras that did deliver, by round."""
    from sculptbot.apps.cli import build_parser
    from sculptbot.apps.commands.calibrate import IncompleteRound, _capture_round
    from sculptbot.interfaces import CameraFrame
    from services.world import scene
    cam = scene.default_camera("cam0")
    frames: queue.SimpleQueue = queue.SimpleQueue()
    got = CameraFrame(camera="cam0", frame=5, capture_ns=1, intrinsics=cam.intrinsics,
                      color=np.zeros((4, 4, 3), np.uint8), depth_mm=np.zeros((4, 4), np.uint16))
    frames.put(got)
    args = build_parser().parse_args(["calibrate", "--timeout", "0.6", "--retrigger", "0.2"])
    trigger = _Publisher()
    with pytest.raises(IncompleteRound, match=r"no complete round within 0.6 s \(missing cam1\)") as caught:
        _capture_round(None, trigger, frames, ["cam0", "cam1"], 5, args)
    assert caught.value.got == {"cam0": got} and caught.value.tried.start == 5 and trigger.sent[0] == 5


def test_a_camera_lost_mid_capture_fails_alone_and_keeps_its_pose(tmp_path, capsys):
    """_register with a camera that stopped delivering (lost): the others are registered and written, the lost
    one is named with why and keeps the pose it had, exit 1."""
    from sculptbot.apps.cli import build_parser
    from sculptbot.apps.commands.calibrate import _register
    from sculptbot.interfaces import CameraFrame
    from services.fusion import calibrate
    from services.world import render, scene
    out = tmp_path / "cal.yaml"
    calibrate.save(str(out), {"cam1": calibrate.Registration(np.eye(4) * 3, 1.0, 0.0, 100)}, note="before")
    state = scene.SceneState(calibration_pose=scene.calibration_object_pose(scene.CALIB_YAW_DEG))
    cam0, cam1 = scene.default_camera("cam0"), scene.default_camera("cam1")

    def frame(cam, seed):
        color, depth = render.render(state, cam, seed=seed)
        return CameraFrame(camera=cam.name, frame=1, capture_ns=1, intrinsics=cam.intrinsics, color=color,
                           depth_mm=depth)
    rounds = [{"cam0": frame(cam0, 1), "cam1": frame(cam1, 2)}, {"cam0": frame(cam0, 3)}]
    args = build_parser().parse_args(["calibrate", "--cameras", "cam0,cam1", "--out", str(out)])
    why = "sent no frame of rounds 2..4 within --timeout 30 s (stopped, hung or restarting? `sculptbot status`)"
    assert _register(args, rounds, scene.CALIB_YAW_DEG, dict, {"cam1": why}) == 1
    printed = capsys.readouterr()
    assert f"failed: cam1: {why}" in printed.err, printed.err
    assert "registered 1 of 2 cameras" in printed.out and "cam1: FAILED, its previous pose" in printed.out
    poses = calibrate.load(str(out))
    assert np.array_equal(poses["cam1"], np.eye(4) * 3)
    assert calibrate.pose_error(poses["cam0"], cam0.pose_world_camera)[1] < 0.003


@pytest.fixture
def ctrl_c():
    """Python's own Ctrl-C handler (a test run in the background has SIGINT ignored)."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def test_a_ctrl_c_while_the_object_comes_off_the_stage_waits_until_it_is_off(router, tmp_path, capsys,
                                                                              monkeypatch, ctrl_c):
    """Interrupted mid-capture, calibrate takes the object off; a second Ctrl-C during that removal is held until
    the world has answered (it used to leave the object on the stage, the clay off it), then the command stops
    as interrupted and --out is as it was."""
    from sculptbot.apps.cli import main
    from sculptbot.apps.commands import calibrate as command
    from sculptbot.interfaces import CalibrationObjectPlace, CalibrationObjectRemove, WorldReply
    from sculptbot.interfaces.topics import WORLD_CALIBRATION_PLACE, WORLD_CALIBRATION_REMOVE
    from sculptbot.runtime.bus import Bus
    from services.fusion import calibrate
    out = tmp_path / "cal.yaml"
    calibrate.save(str(out), {"cam0": calibrate.Registration(np.eye(4), 1.0, 0.0, 100)}, note="before")
    before = out.read_text()
    calls = []

    def place(request):
        calls.append("place")
        return WorldReply(ok=True, detail="calibration object on the stage", grasps=0)

    def remove(request):
        calls.append("remove")
        os.kill(os.getpid(), signal.SIGINT)   # the person presses Ctrl-C again, while the world works on it
        time.sleep(0.5)
        calls.append("removed")
        return WorldReply(ok=True, detail="calibration object removed", grasps=0)

    def interrupted(*_args):
        raise KeyboardInterrupt   # the first Ctrl-C, while waiting for the cameras
    monkeypatch.setattr(command, "_wait_for_cameras", interrupted)
    with Bus(router) as world:
        world.liveliness_token("world")
        world.serve(WORLD_CALIBRATION_PLACE.topic, place, CalibrationObjectPlace)
        world.serve(WORLD_CALIBRATION_REMOVE.topic, remove, CalibrationObjectRemove)
        capsys.readouterr()
        assert main(["calibrate", "--out", str(out), "--no-progress", *router.to_args()]) == 128 + signal.SIGINT
    printed = capsys.readouterr()
    assert calls == ["place", "remove", "removed"], calls
    assert "world: calibration object removed" in printed.out, printed
    assert "sculptbot calibrate: interrupted" in printed.err and "warning" not in printed.err, printed.err
    assert out.read_text() == before


def test_a_ctrl_c_while_open3d_loads_stays_a_ctrl_c(monkeypatch):
    """pybind11 turns a KeyboardInterrupt in a module's initialisation into ImportError("initialization
    failed"): calibrate said `failed: initialization failed (ImportError)` to a person who pressed Ctrl-C."""
    from services.fusion import calibrate
    real_import = builtins.__import__

    def interrupted(name, *args, **kwargs):
        if name == "open3d":
            try:
                raise KeyboardInterrupt
            except KeyboardInterrupt as exc:
                raise ImportError("initialization failed") from exc
        return real_import(name, *args, **kwargs)
    monkeypatch.setattr(builtins, "__import__", interrupted)
    with pytest.raises(KeyboardInterrupt):
        calibrate.import_open3d()
    monkeypatch.setattr(builtins, "__import__", real_import)
    assert calibrate.import_open3d().__name__ == "open3d"


def test_an_interrupted_arm_grasp_says_the_grasp_goes_on_and_how_to_ask_for_it(router, capsys, monkeypatch):
    from sculptbot.apps.cli import main
    from sculptbot.runtime.bus import Bus

    def interrupted(*_args, **_kwargs):
        raise KeyboardInterrupt
    with Bus(router) as arm:
        arm.liveliness_token("arm")
        monkeypatch.setattr(Bus, "query", interrupted)
        assert main(["arm", "grasp", "0.6", "0", "0.23", "30", "0.03", "--id", "g1", *router.to_args()]) == 130
    err = capsys.readouterr().err
    assert "a grasp already sent goes on on the arm" in err and "0.6 0 0.23 30 0.03 --id g1` asks for its result" in err


def test_collect_refuses_an_out_that_is_not_its_dataset_in_one_line(tmp_path, capsys):
    """A folder, a file of another kind: one usage line naming it (exit 2), no "(ValueError; ...)" appended."""
    folder = tmp_path / "shards"
    folder.mkdir()
    (folder / "shard-000.npz").write_bytes(b"")
    other = tmp_path / "cal.yaml"
    other.write_text("cameras: {}\n")
    for argv, match in ((["collect", "random", "--out", str(folder)],
                         r"collect random: error: .*shards is a folder, not a dataset file; give a file's path as "
                         r"--out \(it holds shards: give the --shard-trajectories"),
                        (["collect", "random", "--in-process", "--out", str(other)],
                         r"collect random: error: .*cal.yaml exists and is not a dataset file"),
                        (["collect", "demo", "--shapes", "X", "--per-shape", "1", "--out", str(other)],
                         r"collect demo: error: .*cal.yaml exists and is not a dataset file")):
        line = refused(capsys, match, [*argv, "--no-progress", "--trajectories" if argv[1] == "random" else
                                       "--max-grasps", "1"])
        assert "ValueError" not in line, line


def test_arm_state_says_why_nothing_came(router, capsys):
    """No router, no arm on the namespace, an idle arm: each said (they all printed nothing, exit 0); the states
    of a moving arm are printed from the main thread (`arm state | head` ends quietly, no traceback per message)."""
    import threading

    from sculptbot.apps.cli import main
    from sculptbot.interfaces import ArmState
    from sculptbot.runtime.bus import Bus
    from tests.conftest import free_port
    assert main(["arm", "state", "--seconds", "0.5", "-e", f"tcp/127.0.0.1:{free_port()}"]) == 1
    assert "reached no router or peer" in capsys.readouterr().err
    assert main(["arm", "state", "--seconds", "0.5", *router.to_args()]) == 1
    assert "no service 'arm' is live there" in capsys.readouterr().err
    with Bus(router) as arm:
        arm.liveliness_token("arm")
        assert main(["arm", "state", "--seconds", "1", *router.to_args()]) == 0
        assert "the arm is live and publishes its state only while it moves" in capsys.readouterr().err
        stop = threading.Event()
        publisher = arm.publisher("arm/state", ArmState)

        def move():
            while not stop.wait(0.05):
                publisher.put(ArmState(position=np.array([0.6, 0.0, 0.3]), quaternion_xyzw=np.array([1.0, 0, 0, 0]),
                                       gripper_width=0.08, phase="above"))
        mover = threading.Thread(target=move, daemon=True)
        mover.start()
        try:
            assert main(["arm", "state", "--seconds", "2", *router.to_args()]) == 0
        finally:
            stop.set()
            mover.join(5)
    assert "above    tip [0.6, 0.0, 0.3]" in capsys.readouterr().out


def test_collect_refuses_unwritable_recordings_and_calibrate_a_nan_yaw_before_anything(unwritable, tmp_path,
                                                                                         capsys):
    """Found before any cell is asked: an unwritable --recordings (collect waited 60 s for a recorder that had
    refused it, then said "TimeoutError: services not up after 60 s: ['recorder']"), a NaN --yaw (refused by the
    world's schema after connecting, exit 1) and a --frame the cameras ignore (a 30 s wait for no round)."""
    refused(capsys, rf"collect random: error: --recordings {unwritable}: cannot write the recordings there",
            ["collect", "random", "--out", str(tmp_path / "r.npz"), "--recordings", str(unwritable),
             "--robot", "nobody-here"])
    assert not (tmp_path / "r.npz").exists()
    from sculptbot.apps.cli import main
    for argv, said in ((["calibrate", "--yaw", "nan"], "argument --yaw: must be a number from -360 to 360 deg, got nan"),
                       (["calibrate", "--frame", "-5"], "argument --frame: must be in 1..")):
        with pytest.raises(SystemExit) as caught:   # argparse's own refusal
            main(argv)
        assert caught.value.code == 2 and f"sculptbot calibrate: error: {said}" in capsys.readouterr().err
