"""The world service's queries, with no bus and no robot (the live cell is tested in test_sim_cell.py)."""
from __future__ import annotations

import numpy as np
import pytest

from sculptbot.interfaces import (CalibrationObjectPlace, CalibrationObjectRemove, CameraFrame, CameraIntrinsics,
                                  ErrorReply, GroundTruthRequest, RenderRequest, SnapshotRestore, SnapshotSave,
                                  ScoreRequest, SqueezeRequest, WorldReset)
from sculptbot.runtime.messages import Header, encode
from sculptbot.runtime.service import Harness
from services.world import scene
from services.world.service import WorldService, check_camera_pose


@pytest.fixture(scope="module")
def world():
    harness = Harness(WorldService.from_config_dict({"simulate_robot": False, "fidelity": "fast"}))
    yield harness
    harness.service.stop(harness.runner.ctx)  # ends the clay worker process


def _render(world, cam, seed=1):
    return world.query("render", RenderRequest(camera=cam.name, intrinsics=cam.intrinsics,
                                               pose_world_camera=cam.pose_world_camera, seed=seed, frame=0))


def test_squeeze_changes_renders_and_ground_truth_and_restore_undoes_it(world):
    cam = scene.default_cameras()[0]
    assert world.query("reset", WorldReset()).ok
    assert world.query("snapshot_save", SnapshotSave(name="start")).ok
    before, gt0 = _render(world, cam), world.query("ground_truth", GroundTruthRequest(surface_points=2048))
    assert isinstance(before, CameraFrame) and before.depth_mm.shape == (480, 640)
    reply = world.query("squeeze", SqueezeRequest(action=np.array([0.6, 0.0, 0.2, 0.0, 0.02])))
    assert reply.ok and reply.grasps == 1
    after, gt1 = _render(world, cam), world.query("ground_truth", GroundTruthRequest(surface_points=2048))
    assert np.mean(before.depth_mm != after.depth_mm) > 0.005  # the clay visibly changed
    # The squeeze narrowed the clay along x (the closing axis at rz = 0) to about d.
    assert np.ptp(gt0.particles[:, 0]) > 0.055
    band = np.abs(gt1.particles[:, 1]) < 0.003
    assert np.ptp(gt1.particles[band, 0]) < 0.02 + 0.004
    squeezed = [m for name, m in world.outputs if name == "squeezes"][-1]
    assert squeezed.executed[2] == pytest.approx(0.2285)  # z clamped at the stage
    assert world.outputs[-1][0] == "state" and world.outputs[-1][1].grasps == 1  # retained after every change
    assert world.query("snapshot_restore", SnapshotRestore(name="start")).grasps == 0
    np.testing.assert_array_equal(_render(world, cam).depth_mm, before.depth_mm)  # same state, same seed


def test_calibration_object_is_rendered_when_placed(world):
    cam = scene.default_cameras()[1]
    plain = _render(world, cam)
    assert world.query("calibration_place", CalibrationObjectPlace()).ok
    placed = _render(world, cam)
    assert world.query("calibration_remove", CalibrationObjectRemove()).ok
    assert np.mean(plain.depth_mm != placed.depth_mm) > 0.01
    np.testing.assert_array_equal(_render(world, cam).depth_mm, plain.depth_mm)


def test_no_squeeze_while_the_calibration_object_stands_on_the_stage(world):
    """The clay is off the stage then (it is not rendered): squeezing it would change a clay nobody sees."""
    assert world.query("calibration_place", CalibrationObjectPlace()).ok
    grasps = world.service._grasp_count
    try:
        reply = world.query("squeeze", SqueezeRequest(action=np.array([0.6, 0.0, 0.2, 0.0, 0.02])))
        assert isinstance(reply, ErrorReply) and reply.kind == "bad_request", reply
        assert "calibration object is on the stage" in reply.error and "remove" in reply.error
        assert world.service._grasp_count == grasps
    finally:
        assert world.query("calibration_remove", CalibrationObjectRemove()).ok
    assert world.query("squeeze", SqueezeRequest(action=np.array([0.6, 0.0, 0.24, 0.0, 0.05]))).ok


def test_an_arm_grasp_on_the_calibration_object_leaves_the_clay_and_releases_the_gripper(world):
    class Closed:  # what services/world/robot.py hands over once the fingers are closed
        executed, released = np.array([0.6, 0.0, 0.2, 0.0, 0.02]), False

        def release(self):
            self.released = True
    event, grasps = Closed(), world.service._grasp_count
    assert world.query("calibration_place", CalibrationObjectPlace()).ok
    try:
        world.service._on_squeeze(event)  # no event loop in a Harness: runs at once
    finally:
        assert world.query("calibration_remove", CalibrationObjectRemove()).ok
    assert event.released and world.service._grasp_count == grasps


@pytest.mark.parametrize("port, request_, match", [
    ("snapshot_restore", SnapshotRestore(name="never-saved"), "no snapshot"),
    ("squeeze", SqueezeRequest(action=np.array([0.6, 0.0, float("nan"), 0.0, 0.02])), "finite"),
    ("squeeze", SqueezeRequest(action=np.array([0.6, 0.0, 0.2, 0.0, 0.5])), "width"),
    ("reset", SnapshotSave(name="a"), "expected sculptbot.WorldReset"),  # another command's request type
    # Fingers far off the stage, high above the clay or below the table: refused as the arm refuses them.
    ("squeeze", SqueezeRequest(action=np.array([100.0, 0.0, 0.23, 0.0, 0.02])), "x=100 outside [0.55, 0.63] m"),
    ("squeeze", SqueezeRequest(action=np.array([0.6, 0.5, 0.23, 0.0, 0.02])), "y=0.5 outside [-0.035, 0.035] m"),
    ("squeeze", SqueezeRequest(action=np.array([0.6, 0.0, 5.0, 0.0, 0.02])), "z=5 outside [0.19, 0.25] m"),
    ("squeeze", SqueezeRequest(action=np.array([0.6, 0.0, -5.0, 0.0, 0.02])), "z=-5 outside [0.19, 0.25] m"),
    ("ground_truth", GroundTruthRequest(surface_points=100_000), "surface_points 100000 is more than the clay's"),
    # A target in millimetres, or junk: refused, not scored (it gave a CD of 6e62).
    ("score", ScoreRequest(state=np.zeros((64, 3), np.float32), target=np.full((64, 3), 1e30, np.float32),
                           actions=np.array([[0.6, 0.0, 0.23, 0.0, 0.02]])), "target lies outside the cell"),
])
def test_bad_commands_are_refused_and_the_world_keeps_serving(world, port, request_, match):
    grasps = world.service._grasp_count
    reply = world.query(port, request_)
    assert isinstance(reply, ErrorReply) and reply.kind == "bad_request" and match in reply.error, reply
    assert world.service._grasp_count == grasps  # nothing squeezed
    assert world.query("snapshot_save", SnapshotSave(name="still-alive")).ok


def test_a_squeeze_action_of_the_wrong_shape_is_refused_by_the_codec(world):
    payload = encode(SqueezeRequest(action=np.array([0.6, 0.0])).with_header(Header("test", 1, 1)))
    reply = world.query_raw("squeeze", payload)
    assert isinstance(reply, ErrorReply) and "SqueezeRequest.action" in reply.error and "shape" in reply.error, reply


def test_bad_render_requests_are_refused(world):
    nan_k = CameraIntrinsics(width=640, height=480, fx=float("nan"), fy=600.0, cx=320.0, cy=240.0)
    reply = world.query("render", RenderRequest(camera="c", intrinsics=nan_k, pose_world_camera=np.eye(4)))
    assert isinstance(reply, ErrorReply) and "CameraIntrinsics.fx" in reply.error  # refused at the wire: a limit
    bad_pose = np.eye(4)
    bad_pose[3, 0] = 1.0
    cam = scene.default_cameras()[0]
    reply = world.query("render", RenderRequest(camera="c", intrinsics=cam.intrinsics, pose_world_camera=bad_pose))
    assert isinstance(reply, ErrorReply) and "rigid" in reply.error
    reply = world.query("ground_truth", GroundTruthRequest(surface_points=0))
    assert isinstance(reply, ErrorReply)


def _with_rotation_block(pose, block):
    bad = pose.copy()
    bad[:3, :3] = block(pose[:3, :3])
    return bad


@pytest.mark.parametrize("rotation", [
    lambda r: np.zeros((3, 3)),  # degenerate
    lambda r: r * 1000.0,  # scaled
    lambda r: r @ np.diag([1.0, 1.0, -1.0]),  # mirrored: orthonormal, det -1
], ids=["zero", "scaled", "mirrored"])
def test_a_render_pose_whose_rotation_block_is_not_a_rotation_is_refused(world, rotation):
    cam = scene.default_cameras()[0]
    pose = _with_rotation_block(cam.pose_world_camera, rotation)
    reply = world.query("render", RenderRequest(camera="c", intrinsics=cam.intrinsics, pose_world_camera=pose))
    assert isinstance(reply, ErrorReply) and reply.kind == "bad_request", reply
    assert "rotation block is not orthonormal" in reply.error and "det = " in reply.error, reply


def test_a_render_pose_written_to_four_decimals_is_accepted():
    check_camera_pose(np.round(scene.default_cameras()[0].pose_world_camera, 4))  # a hand-edited config's pose
