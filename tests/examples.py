"""One example instance of every message type, for the codec round-trip test.
Whoever adds a message type adds an example here (test_every_registered_type_has_an_example checks)."""
from __future__ import annotations

import numpy as np

from sculptbot import interfaces as s

_K = s.CameraIntrinsics(width=4, height=3, fx=600.0, fy=601.0, cx=2.0, cy=1.5)
_rng = np.random.default_rng(0)

EXAMPLES = [
    s.Heartbeat(service="fusion", instance="abc", kind="fusion", state="running", last_error="",
                uptime_s=1.5, handled=3, errors=0, period_s=1.0, details={"cams": 4}),
    s.ServiceInfo(service="fusion", kind="fusion", instance="abc", config={"k": [1, 2]},
                  inputs={"a": "x/y"}, outputs={}, queryables={}, pid=12, host="h"),
    s.QueryTrace(key="model/score", role="request", request_source="p", request_seq=3, payload=b"\x01\x02"),
    s.ErrorReply(error="bad", kind="bad_request"),
    s.Tick(count=1, value=2.5),
    s.Numbers(values=np.array([1.0, float("nan"), -3.0])),
    s.Total(total=3.0, count=2),
    s.PlannerChoice(planner="geometric", options={"samples": 35}),
    s.CameraFrame(camera="cam0", frame=5, capture_ns=10, intrinsics=_K,
                  color=_rng.integers(0, 255, (3, 4, 3), dtype=np.uint8),
                  depth_mm=_rng.integers(0, 2000, (3, 4), dtype=np.uint16), serial="123"),
    s.CompressedCameraFrame(camera="cam0", frame=5, capture_ns=10, intrinsics=_K, width=4, height=3,
                            color_codec="jpeg", depth_codec="zstd", color=b"\xff\xd8jpeg", depth=b"(\xb5/\xfdzstd"),
    s.RenderRequest(camera="cam0", intrinsics=_K, pose_world_camera=np.eye(4), seed=3, frame=1),
    s.GraspRequest(action=np.array([0.6, 0.0, 0.22, 10.0, 0.02])),
    s.GraspResult(requested=np.array([0.6, 0.0, 0.22, 10.0, 0.02]), executed=np.array([0.6, 0.0, 0.22, 10.0, 0.021]),
                  timings_s={"close": 1.0}, ok=True),
    s.ArmState(position=np.array([0.6, 0.0, 0.3]), quaternion_xyzw=np.array([1.0, 0, 0, 0]), gripper_width=0.08),
    s.PointCloud(points=_rng.random((2048, 3), dtype=np.float32), colors=None, source_frames={"cam0": 5},
                 flags=["missing:cam3"]),
    s.WorldReset(),
    s.CameraPosesRequest(),
    s.CameraPoses(poses=np.stack([np.eye(4)] * 2), cameras=["cam0", "cam1"], source="sim.yaml"),
    s.SnapshotSave(name="start"),
    s.SnapshotRestore(name="start"),
    s.CalibrationObjectPlace(yaw_deg=-12.5),
    s.CalibrationObjectRemove(),
    s.SqueezeRequest(action=np.array([0.6, 0.0, 0.22, 10.0, 0.02])),
    s.WorldReply(ok=True, detail="saved", grasps=0),
    s.GroundTruthRequest(surface_points=100, seed=1),
    s.GroundTruth(particles=_rng.random((10, 3), dtype=np.float32), surface=_rng.random((5, 3), dtype=np.float32)),
    s.PredictRequest(state=_rng.random((2048, 3), dtype=np.float32), actions=np.array([[0.6, 0.0, 0.23, 10.0, 0.02]])),
    s.PredictReply(clouds=_rng.random((2, 2048, 3), dtype=np.float32), centroids=_rng.random((2, 64, 3), dtype=np.float32),
                   model="dynamics_approx.pt"),
    s.ScoreRequest(state=_rng.random((2048, 3), dtype=np.float32), target=_rng.random((2048, 3), dtype=np.float32),
                   actions=np.array([[0.6, 0.0, 0.23, 10.0, 0.02], [0.59, 0.01, 0.24, -45.0, 0.03]]), points=512),
    s.ScoreRequest(state=_rng.random((2048, 3), dtype=np.float32), target=_rng.random((2048, 3), dtype=np.float32),
                   actions=np.array([[0.6, 0.0, 0.23, 10.0, 0.02]]), views=np.array([90.0, 180.0, 270.0]),
                   z_weight=0.3, noop_probes=16),
    s.ScoreReply(cd=np.array([0.01, 0.02]), best=0, best_cd=0.01, current_cd=0.03, points=512),
]
EXAMPLES += [
    s.PlanRequest(state=_rng.random((2048, 3), dtype=np.float32), target=_rng.random((2048, 3), dtype=np.float32),
                  step=2, seed=7, points=512),
    s.PlanReply(action=np.array([0.6, 0.0, 0.23, 10.0, 0.02]), predicted_cd=0.01, current_cd=0.02, stop=False,
                reason="", planner="geometric", options={"samples": 35}, candidates=35, step=2,
                variant="chamfer_l2", frame="scaled"),
]
EXAMPLES += [
    s.RetainedRequest(service="planner", topic="planner/state"),
    s.LastSeenRequest(),
    s.LastSeen(seen={"planner": {"instance": "abc", "kind": "planner", "state": "running", "last_error": "",
                                 "age_s": 12.5}}),
    s.ClayState(fidelity="fast", x=_rng.random((4, 3), dtype=np.float32), v=np.zeros((4, 3), np.float32),
                C=np.zeros((4, 3, 3), np.float32), b=np.tile(np.eye(3, dtype=np.float32), (4, 1, 1)), sim_grasps=1,
                grasps=1, calibration_yaw_deg=float("nan")),
    s.GraspLog(entries={"ep:0:0": {"status": "done", "phase": "retreat", "executed": [0.6, 0.0, 0.23, 1.0, 0.02]}}),
]
