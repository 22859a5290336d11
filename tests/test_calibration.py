"""Camera calibration with the calibration object, on the simulated cameras: accuracy against their true
poses, repeatability, the file round trip, bad input, and `sculptbot calibrate` over the bus."""
from __future__ import annotations

import subprocess

import numpy as np
import pytest

from services.fusion import calibrate
from services.fusion.pipeline import FusionError, transform
from services.world import render, scene
from tests.conftest import sculptbot_cmd, start, stop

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


def test_bad_captures_are_refused_with_the_camera_named():
    caps = captures()
    caps["cam1"] = (np.zeros((480, 640), np.uint16), CAMS[1].intrinsics, 0.001)
    with pytest.raises(FusionError, match="cam1: depth image is all zero"):
        calibrate.calibrate(caps, *object_model())
    empty = scene.SceneState()  # the stage without the object: only a few points above the table
    caps = {"cam0": (render.render(empty, CAMS[0], seed=1)[1], CAMS[0].intrinsics, 0.001)}
    with pytest.raises(FusionError, match="cam0: registration failed"):
        calibrate.calibrate(caps, *object_model())


def test_broken_calibration_files_are_refused(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("cameras:\n  cam0:\n    pose_robot_camera: [[1, 0], [0, 1]]\n")
    with pytest.raises(FusionError, match="no valid 4x4 pose"):
        calibrate.load(str(path))
    path.write_text("note: empty\n")
    with pytest.raises(FusionError, match="no cameras"):
        calibrate.load(str(path))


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
