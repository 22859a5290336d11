"""Camera calibration with the calibration object, on the simulated cameras: accuracy against their true
poses, repeatability, the file round trip, bad input, and `sculptbot calibrate` over the bus."""
from __future__ import annotations

import subprocess

import numpy as np
import pytest

from services.fusion import calibrate
from services.fusion.pipeline import FusionError, transform
from sculptbot.interfaces import cell
from services.world import render, scene
from tests.conftest import refused, sculptbot_cmd, start, stop

CAMS = scene.default_cameras()
MAX_ROT_DEG, MAX_TRANS_M = 0.5, 0.003


def object_model(yaw_deg=scene.CALIB_YAW_DEG):
    pose = scene.calibration_object_pose(yaw_deg)
    pts, normals = scene.calibration_object_points(6000, seed=0)
    return transform(pts, pose), normals @ pose[:3, :3].T


def captures(yaw_deg=scene.CALIB_YAW_DEG, seed=100):
    state = scene.SceneState(calibration_pose=scene.calibration_object_pose(yaw_deg))
    return {c.name: (render.render(state, c, seed=seed + i)[1], c.intrinsics, 0.001) for i, c in enumerate(CAMS)}


@pytest.fixture(scope="module")
def result():
    return calibrate.calibrate(captures(), *object_model(), seed=0)


def errors(regs):
    return {c.name: calibrate.pose_error(regs[c.name].pose_robot_camera, c.pose_world_camera) for c in CAMS}


def test_every_camera_within_half_a_degree_and_3_mm(result):
    for name, (rot, trans) in errors(result).items():
        print(f"{name}: {rot:.3f} deg, {trans * 1000:.2f} mm, fitness {result[name].fitness:.3f}")
        assert rot <= MAX_ROT_DEG and trans <= MAX_TRANS_M, name
        assert result[name].fitness > 0.9


def test_another_yaw_and_camera_to_camera_refinement_stay_within_limits():
    regs = calibrate.calibrate(captures(yaw_deg=-60.0, seed=200), *object_model(-60.0), seed=0, refine=True)
    for name, (rot, trans) in errors(regs).items():
        print(f"yaw -60, refined: {name}: {rot:.3f} deg, {trans * 1000:.2f} mm")
        assert rot <= MAX_ROT_DEG and trans <= MAX_TRANS_M, name


def test_a_refinement_that_pulls_a_camera_off_the_model_is_not_kept(monkeypatch):
    """--refine: each refined pose is scored as a registration is; one below min_fitness (here moved 5 cm)
    keeps its registered pose and fitness, a good one gets its own fitness in the file."""
    two = {k: v for k, v in captures().items() if k in ("cam0", "cam1")}
    plain = calibrate.calibrate(two, *object_model(), seed=0)

    def pulled(views, poses, *_args, **_kwargs):
        out = {k: np.asarray(v).copy() for k, v in poses.items()}
        out["cam1"][:3, 3] += [0.05, 0.0, 0.0]
        return out
    monkeypatch.setattr(calibrate, "refine_jointly", pulled)
    regs = calibrate.calibrate(two, *object_model(), seed=0, refine=True)
    assert np.allclose(regs["cam1"].pose_robot_camera, plain["cam1"].pose_robot_camera)
    assert regs["cam1"].fitness == plain["cam1"].fitness
    assert np.allclose(regs["cam0"].pose_robot_camera, plain["cam0"].pose_robot_camera)   # unchanged by "refinement"
    assert abs(regs["cam0"].fitness - plain["cam0"].fitness) < 1e-6


def test_same_input_same_pose_and_the_file_round_trips(result, tmp_path):
    again = calibrate.calibrate({"cam1": captures()["cam1"]}, *object_model(), seed=0)
    # open3d's ICP sums in parallel: equal to rounding, which the file drops
    np.testing.assert_allclose(again["cam1"].pose_robot_camera, result["cam1"].pose_robot_camera, atol=1e-9)
    path = tmp_path / "cal.yaml"
    calibrate.save(str(path), result, note="test")
    loaded = calibrate.load(str(path))
    assert sorted(loaded) == sorted(result)
    for name, T in loaded.items():
        np.testing.assert_allclose(T, result[name].pose_robot_camera, atol=1e-8)


def away_camera(name="camaway"):
    """A camera looking at the table beside the stage: it sees nothing of the stage or the object."""
    eye, ahead = np.array([0.825, 0.925, 0.558]), np.array([-0.5, -0.5, -0.7071])
    return cell.Camera(name, cell.d415_intrinsics(640, 480), cell.look_at(eye, eye + 0.45 * ahead))


def test_cameras_that_fail_are_named_and_the_others_registered_all_the_same():
    good = captures()
    away = away_camera()
    state = scene.SceneState(calibration_pose=scene.calibration_object_pose(scene.CALIB_YAW_DEG))
    caps = {"cam0": good["cam0"], "cam1": (np.zeros((480, 640), np.uint16), CAMS[1].intrinsics, 0.001),
            "camaway": (render.render(state, away, seed=3)[1], away.intrinsics, 0.001)}
    with pytest.raises(FusionError, match="cam1: depth image is all zero") as err:
        calibrate.calibrate(caps, *object_model())
    assert isinstance(err.value, calibrate.CalibrationFailed) and sorted(err.value.failed) == ["cam1", "camaway"]
    assert err.value.failed["camaway"].startswith("does not see the stage or the object on it: only 0 points")
    assert list(err.value.registered) == ["cam0"]  # the camera that registered is not thrown away
    rot, trans = calibrate.pose_error(err.value.registered["cam0"].pose_robot_camera, CAMS[0].pose_world_camera)
    assert rot <= MAX_ROT_DEG and trans <= MAX_TRANS_M
    empty = scene.SceneState()  # the stage without the object: only a few points above the table
    caps = {"cam0": (render.render(empty, CAMS[0], seed=1)[1], CAMS[0].intrinsics, 0.001)}
    with pytest.raises(FusionError, match="cam0: registration failed"):
        calibrate.calibrate(caps, *object_model())


def write_mesh(path, scale=1.0, mesh=None):
    import open3d as o3d
    mesh = mesh if mesh is not None else scene.calibration_object_mesh()
    mesh.scale(scale, center=(0.0, 0.0, 0.0))
    assert o3d.io.write_triangle_mesh(str(path), mesh)
    return str(path)


def test_a_model_mesh_that_cannot_be_the_object_is_refused_before_anything_is_captured(capsys, tmp_path):
    """--model is read and checked with the other arguments: exit 2, nothing connected, placed or captured."""
    text = tmp_path / "notes.obj"
    text.write_text("hello\n")
    (tmp_path / "mesh").write_bytes(open(write_mesh(tmp_path / "m.ply"), "rb").read())
    for path, match in ((write_mesh(tmp_path / "mm.ply", 1000.0), r"the mesh spans 60 x 40 x 40 \(read as metres\): "
                                                                  r"too large .*; millimetres\? scale it by 0.001"),
                        (str(text), r"notes.obj: no triangles in it"),
                        (str(tmp_path / "mesh"), r"mesh: not a mesh file \(its name should end in one of .ply"),
                        (str(tmp_path / "absent.ply"), r"absent.ply: no such mesh file")):
        refused(capsys, f"calibrate: error: --model .*{match}", ["calibrate", "--model", path, "--robot", "nobody-here"])
    with pytest.raises(FusionError, match="lowest point is at z = -20.0 mm"):
        calibrate.load_mesh(write_mesh(tmp_path / "centred.ply", mesh=scene.calibration_object_mesh().translate(
            (0.0, 0.0, -0.02))))
    v, t = calibrate.load_mesh(str(tmp_path / "m.ply"))
    assert len(t) and np.allclose(v.max(0), [0.03, 0.02, 0.04])


def test_the_command_writes_the_cameras_that_registered_and_keeps_the_others_poses(tmp_path, capsys):
    """`sculptbot calibrate` after its capture rounds (_register): one camera registers, one sees nothing:
    the file gets the new pose, the failed camera and one not in --cameras keep theirs, exit 1. A --model
    that is not the object on the stage: the failure says it may be the model."""
    from sculptbot.apps.cli import build_parser
    from sculptbot.apps.commands.calibrate import _check_args, _register
    from sculptbot.interfaces import CameraFrame

    out = tmp_path / "cal.yaml"
    old = {n: calibrate.Registration(np.eye(4) * k, 1.0, 0.0, 100) for k, n in ((2, "cam0"), (3, "cam1"),
                                                                                 (4, "camaway"))}
    calibrate.save(str(out), old, note="before")
    away = away_camera()
    state = scene.SceneState(calibration_pose=scene.calibration_object_pose(scene.CALIB_YAW_DEG))

    def frame(cam, seed):
        color, depth = render.render(state, cam, seed=seed)
        return CameraFrame(camera=cam.name, frame=7, capture_ns=1, intrinsics=cam.intrinsics, color=color,
                           depth_mm=depth, serial=f"SN-{cam.name}")
    rounds = [{"cam0": frame(CAMS[0], 1), "camaway": frame(away, 2)}]
    args = build_parser().parse_args(["calibrate", "--cameras", "cam0,camaway", "--out", str(out)])
    assert _register(args, rounds, scene.CALIB_YAW_DEG, lambda: {"cam0": CAMS[0].pose_world_camera}) == 1
    printed = capsys.readouterr()
    assert "failed: camaway: does not see the stage or the object on it" in printed.err
    assert "camaway: FAILED, its previous pose" in printed.out and "| cam0 |" in printed.out
    poses = calibrate.load(str(out))
    assert sorted(poses) == ["cam0", "cam1", "camaway"]
    assert calibrate.pose_error(poses["cam0"], CAMS[0].pose_world_camera)[1] <= MAX_TRANS_M  # recalibrated
    assert np.array_equal(poses["camaway"], np.eye(4) * 4) and np.array_equal(poses["cam1"], np.eye(4) * 3)
    assert calibrate.load_serials(str(out)) == {"cam0": "SN-cam0"}   # the device that registered: fusion checks it

    import open3d as o3d
    cube = write_mesh(tmp_path / "cube.ply", mesh=o3d.geometry.TriangleMesh.create_box(0.03, 0.03, 0.03))
    args = build_parser().parse_args(["calibrate", "--cameras", "cam0", "--out", str(out), "--model", cube])
    _check_args(args)
    before = out.read_text()
    assert _register(args, rounds[:1], scene.CALIB_YAW_DEG, dict) == 1
    err = capsys.readouterr().err
    assert "cam0: registration failed" in err and f"Or is --model {cube} not the object on the stage?" in err
    assert out.read_text() == before  # nothing registered: the file is left as it was


def test_broken_calibration_files_are_refused(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("cameras:\n  cam0:\n    pose_robot_camera: [[1, 0], [0, 1]]\n")
    with pytest.raises(FusionError, match="no valid 4x4 pose"):
        calibrate.load(str(path))
    path.write_text("note: empty\n")
    with pytest.raises(FusionError, match="no cameras"):
        calibrate.load(str(path))


def test_cameras_not_live_or_a_namespace_with_no_one_are_named(router, capsys, tmp_path):
    """No service on the namespace (cameras on another robot's): said, naming both namespaces, within
    --wait-services. A camera not live: named, with the namespace and the cameras that are live."""
    import dataclasses
    import threading
    import time

    from sculptbot.apps.cli import main
    from sculptbot.apps.commands.calibrate import _wait_for_cameras
    from sculptbot.runtime.bus import Bus
    from sculptbot.runtime.live import run_live
    from sculptbot.runtime.status import LiveTokens
    from services.camera.service import CameraService

    elsewhere = dataclasses.replace(router, robot=router.robot + "-cell")
    with Bus(elsewhere) as other:
        other.liveliness_token("cam0")
        t0 = time.monotonic()
        rc = main(["calibrate", "--wait-services", "2", "--out", str(tmp_path / "cal.yaml"), *router.to_args()])
        took = time.monotonic() - t0
    err = capsys.readouterr().err
    assert rc == 1 and took < 6, (rc, took)
    assert f"no service is running on robot namespace {router.robot!r}" in err, err
    assert f"services are live on robot namespace(s) {elsewhere.robot!r}: --robot {elsewhere.robot}?" in err, err

    service = CameraService(CameraService.Config(name="cam0", trigger=True), name="cam0")
    stop = threading.Event()
    thread = threading.Thread(target=run_live, args=(service, router, stop, False), daemon=True)
    thread.start()
    try:
        with Bus(router) as bus:
            tokens = LiveTokens(bus)
            _wait_for_cameras(bus, tokens, ["cam0"], 10.0)  # live: returns
            with pytest.raises(TimeoutError, match=rf"camera\(s\) cam9 not live on robot namespace "
                                                   rf"'{router.robot}' after 1 s \(live cameras: cam0;"):
                _wait_for_cameras(bus, tokens, ["cam0", "cam9"], 1.0)
    finally:
        stop.set()
        thread.join(10)


@pytest.mark.slow
def test_calibrate_command_over_the_bus(router, tmp_path):
    """World (clay and cameras only) + four triggered camera services + `sculptbot calibrate`."""
    out = tmp_path / "sim.yaml"
    procs = [start(router, "run", "world", "--set", "simulate_robot=false", "--set", "fidelity=fast",
                   "--set", "threads=1", stderr=subprocess.DEVNULL)]
    procs += [start(router, "run", "camera", "--name", c.name, "--set", f"name={c.name}", "--set", "trigger=true",
                    stderr=subprocess.DEVNULL) for c in CAMS]
    try:
        cmd = sculptbot_cmd("calibrate", "--out", str(out), "--timeout", "60", "--wait-services", "60",
                            *router.to_args())
        run = subprocess.run(cmd, capture_output=True, text=True, timeout=150)
        print(run.stdout, run.stderr[-2000:])
        assert run.returncode == 0
    finally:
        for p in procs:
            stop(p)
    loaded = calibrate.load(str(out))
    for c in CAMS:
        rot, trans = calibrate.pose_error(loaded[c.name], c.pose_world_camera)
        assert rot <= MAX_ROT_DEG and trans <= MAX_TRANS_M, c.name
    assert "| cam3 |" in run.stdout
    assert calibrate.load_serials(str(out)) == {c.name: f"sim-{c.name}" for c in CAMS}
