"""Every topic and endpoint of the cell, typed, written once (sculptbot/runtime/ports.py). Services declare
their ports with these and callers use them, e.g. `bus.query(MODEL_SCORE, request)`, so a topic's name and
its types live in one place. Topics are relative to the robot namespace (sculptbot/<robot>/...)."""
from __future__ import annotations

from sculptbot.interfaces.frames import CompressedCameraFrame
from sculptbot.interfaces.model import PredictReply, PredictRequest, ScoreReply, ScoreRequest
from sculptbot.interfaces.planner import PlannerChoice, PlanReply, PlanRequest
from sculptbot.interfaces.world import (ArmState, CalibrationObjectPlace, CalibrationObjectRemove, CameraFrame,
                                        CameraPoses, CameraPosesRequest,
                                        ClayState, GraspLog, GraspRequest, GraspResult, GroundTruth,
                                        GroundTruthRequest, PointCloud, RenderRequest, SnapshotRestore, SnapshotSave,
                                        SqueezeRequest, WorldReply, WorldReset)
from sculptbot.runtime.ports import Endpoint, Topic
from sculptbot.runtime.schemas import Tick

# Cameras and fusion.
CAMERA_TRIGGER = Topic("camera/trigger", Tick)  # one capture round per Tick; its count numbers the round


def camera_frames(camera: str) -> Topic:
    return Topic(f"camera/{camera}/frames", CameraFrame)


def camera_compressed(camera: str) -> Topic:
    """What a camera configured with a codec publishes instead (sculptbot/interfaces/frames.py)."""
    return Topic(f"camera/{camera}/compressed", CompressedCameraFrame)


CLAY_CLOUD = Topic("fusion/clay_cloud", PointCloud)
FUSION_CALIBRATION = Endpoint("fusion/calibration", CameraPosesRequest, CameraPoses)  # the poses fusion uses
SCENE_CLOUD = Topic("fusion/scene_cloud", PointCloud)

# The model.
MODEL_PREDICT = Endpoint("model/predict", PredictRequest, PredictReply)
MODEL_SCORE = Endpoint("model/score", ScoreRequest, ScoreReply)

# The planner.
PLANNER_PLAN = Endpoint("planner/plan", PlanRequest, PlanReply)
PLANNER_USE = Topic("planner/use", PlannerChoice)
PLANNER_STATE = Topic("planner/state", PlannerChoice, retained=True)

# The simulated world.
WORLD_RENDER = Endpoint("world/render", RenderRequest, CameraFrame)
WORLD_GROUND_TRUTH = Endpoint("world/ground_truth", GroundTruthRequest, GroundTruth)
WORLD_RESET = Endpoint("world/reset", WorldReset, WorldReply)
WORLD_SNAPSHOT_SAVE = Endpoint("world/snapshot/save", SnapshotSave, WorldReply)
WORLD_SNAPSHOT_RESTORE = Endpoint("world/snapshot/restore", SnapshotRestore, WorldReply)
WORLD_CALIBRATION_PLACE = Endpoint("world/calibration_object/place", CalibrationObjectPlace, WorldReply)
WORLD_CALIBRATION_REMOVE = Endpoint("world/calibration_object/remove", CalibrationObjectRemove, WorldReply)
WORLD_SQUEEZE = Endpoint("world/squeeze", SqueezeRequest, WorldReply)  # without the arm
WORLD_SCORE = Endpoint("world/score", ScoreRequest, ScoreReply)
WORLD_SQUEEZES = Topic("world/squeezes", GraspResult)
WORLD_STATE = Topic("world/state", ClayState, retained=True)


# The arm: its topics sit under the arm service's `topic` prefix ("arm" by default).
def arm_grasp(prefix: str = "arm") -> Endpoint:
    return Endpoint(f"{prefix}/grasp", GraspRequest, GraspResult)


def arm_state(prefix: str = "arm") -> Topic:
    return Topic(f"{prefix}/state", ArmState)


def arm_ledger(prefix: str = "arm") -> Topic:
    return Topic(f"{prefix}/ledger/state", GraspLog, retained=True)


ARM_GRASP = arm_grasp()
