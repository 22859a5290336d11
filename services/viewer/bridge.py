"""SculptBot messages in, Foxglove's well-known schemas out: what a person looks at in Foxglove or Rerun.

A Bridge turns one bus message (a camera frame, the fused cloud, the arm's state, a planner trace, ...) into
(topic, message) pairs: `foxglove.messages` objects (protobuf on the wire and in MCAP) or plain dicts (JSON,
for plots). It holds what it needs to draw later messages (the target, the last chosen grasp), nothing else,
and knows no sink: the viewer service streams the pairs over Foxglove's WebSocket (service.py), the
recorder and `recordings export` write them into MCAP (mcap_sink.py).

Frames: "robot" (the robot base, metres), one frame per camera (its name; OpenCV optical axes: x right,
y down, z forward, from fusion's calibration), "fingertips" (the fingertip centre, from the arm's state).

Topics, all under "/view/": a leading "/" is never a bus key, and the prefix keeps them apart from the exact
msgpack channels of the same file in Rerun, whose entity for MCAP topic "fusion/clay_cloud" would be
"/fusion/clay_cloud" too:
  /view/camera/<cam>/color, /view/camera/<cam>/depth   RawImage (rgb8; 16UC1 depth in mm)
  /view/tf                                        FrameTransforms (robot -> each camera, robot -> fingertips)
  /view/fusion/clay_cloud                          PointCloud (the observed clay)
  /view/planner/target                             PointCloud (the target of the latest plan request)
  /view/model/predicted_cloud                      PointCloud (the model's next cloud for the chosen grasp)
  /view/planner/grasp                              SceneUpdate (the two fingertip boxes of the chosen grasp, closed)
  /view/planner/step                               JSON {step, planner, predicted_cd, current_cd, stop, reason}
  /view/sculpt/cd                                  JSON {observed_cd}: each fused cloud's CD to the target
  /view/planner/state                              JSON {planner, options}
  /view/arm/gripper                                JSON {width, phase}
"""
from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from sculptbot.interfaces.frames import CompressedCameraFrame, FrameCodecError, decompress_frame
from sculptbot.interfaces import (ArmState, CameraFrame, CameraPoses, PlannerChoice, PlanReply, PlanRequest,
                                  PointCloud, PredictReply, QueryTrace)
from sculptbot.interfaces.cell import FINGER_HEIGHT, FINGER_THICK, FINGER_WIDTH
from sculptbot.interfaces.chamfer import CD_NAME, chamfer_scaled
from sculptbot.runtime.bus import TRACE
from sculptbot.runtime.messages import MessageError, decode

ROBOT_FRAME, FINGERTIPS_FRAME = "robot", "fingertips"
GRASP_TOPIC = "/view/planner/grasp"
# The queryables whose traces the bridge draws; every other trace (renders, scores: large) is not decoded.
TRACED = {"planner/plan", "model/predict", "fusion/calibration"}
TRACE_PREFIX = f"{TRACE}/"
GRASP_RGBA = (0.95, 0.35, 0.1, 0.8)


SDK_PACKAGE = "foxglove-sdk"  # the pip package of `import foxglove`


class SdkMissing(ImportError):
    """The Foxglove SDK does not import: no message can be converted, so this is no per-message failure."""


def _fg():
    try:
        from foxglove import messages  # optional SDK: imported by whoever makes Foxglove messages
    except ImportError as exc:
        raise SdkMissing(f"the Foxglove SDK does not import ({exc}): pip install {SDK_PACKAGE}") from None
    return messages


def require_sdk() -> None:
    """SdkMissing unless Foxglove messages can be made: a tool checks before it reads a whole recording."""
    _fg()


def timestamp(ns: int):
    return _fg().Timestamp(sec=int(ns // 1_000_000_000), nsec=int(ns % 1_000_000_000))


def _quat(q_xyzw) -> "object":
    x, y, z, w = (float(v) for v in q_xyzw)
    return _fg().Quaternion(x=x, y=y, z=z, w=w)


def _vec(p) -> "object":
    return _fg().Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def transform(parent: str, child: str, pose_4x4: np.ndarray, ns: int):
    fg = _fg()
    return fg.FrameTransform(timestamp=timestamp(ns), parent_frame_id=parent, child_frame_id=child,
                             translation=_vec(pose_4x4[:3, 3]),
                             rotation=_quat(Rotation.from_matrix(pose_4x4[:3, :3]).as_quat()))


def point_cloud(points: np.ndarray, ns: int, frame: str = ROBOT_FRAME):
    """x, y, z float32, packed (the schema Foxglove's 3D panel and Rerun's MCAP loader read)."""
    fg = _fg()
    pts = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
    f32 = fg.PackedElementFieldNumericType.Float32
    return fg.PointCloud(timestamp=timestamp(ns), frame_id=frame,
                         pose=fg.Pose(position=fg.Vector3(), orientation=fg.Quaternion(w=1.0)), point_stride=12,
                         fields=[fg.PackedElementField(name=n, offset=4 * i, type=f32) for i, n in enumerate("xyz")],
                         data=pts.tobytes())


def raw_image(image: np.ndarray, encoding: str, ns: int, frame: str):
    h, w = image.shape[:2]
    data = np.ascontiguousarray(image)
    return _fg().RawImage(timestamp=timestamp(ns), frame_id=frame, width=w, height=h, encoding=encoding,
                          step=data.strides[0], data=data.tobytes())


def finger_boxes(action) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The two fingertip boxes of grasp [x, y, z, rz, d] at the bottom of the squeeze, closed to d:
    [(centre xyz, quaternion xyzw, size along the closing axis / across it / up)] (sculptbot/interfaces/cell.py)."""
    x, y, z, rz, d = (float(v) for v in action)
    axis = np.array([math.cos(math.radians(rz)), math.sin(math.radians(rz))])  # the closing axis
    quat = Rotation.from_euler("z", rz, degrees=True).as_quat()
    size = np.array([FINGER_THICK, FINGER_WIDTH, FINGER_HEIGHT])
    return [(np.array([*(np.array([x, y]) + side * (d / 2 + FINGER_THICK / 2) * axis), z + FINGER_HEIGHT / 2]),
             quat, size) for side in (-1.0, 1.0)]


def grasp_boxes(action: np.ndarray, ns: int):
    """The chosen grasp as a SceneUpdate of its two fingertip boxes."""
    fg = _fg()
    color = fg.Color(r=GRASP_RGBA[0], g=GRASP_RGBA[1], b=GRASP_RGBA[2], a=GRASP_RGBA[3])
    cubes = [fg.CubePrimitive(pose=fg.Pose(position=_vec(centre), orientation=_quat(quat)), size=_vec(size),
                              color=color)
             for centre, quat, size in finger_boxes(action)]
    entity = fg.SceneEntity(timestamp=timestamp(ns), frame_id=ROBOT_FRAME, id="grasp", cubes=cubes)
    return fg.SceneUpdate(entities=[entity])


class Bridge:
    """One SculptBot message -> [(topic, Foxglove message or JSON dict)]. `convert` dispatches on the message
    type (and, for query traces, on the queryable); unknown messages give nothing."""

    def __init__(self):
        self.target: np.ndarray | None = None  # of the latest plan request
        self.state: np.ndarray | None = None  # of the latest plan request (the live viewer predicts from it)
        self.chosen: np.ndarray | None = None  # the latest grasp a plan reply chose (drawn on GRASP_TOPIC)
        self.camera_poses: dict[str, np.ndarray] = {}

    @staticmethod
    def wants(topic: str) -> bool:
        """Whether a message on this bus topic can give anything: lets a recorder skip decoding the rest
        (clay states, renders, scores, heartbeats)."""
        if topic.startswith(TRACE_PREFIX):
            return topic[len(TRACE_PREFIX):] in TRACED
        if topic.startswith("_"):
            return False
        return ((topic.startswith("camera/") and topic.endswith(("/frames", "/compressed"))) or topic in ("fusion/clay_cloud",
                "planner/state") or (topic.endswith("/state") and not topic.startswith(("world/", "planner/"))))

    def convert(self, topic: str, msg) -> list[tuple[str, object]]:
        ns = msg.header.stamp_ns
        if isinstance(msg, CameraFrame):
            return self.camera_frame(msg)
        if isinstance(msg, CompressedCameraFrame):
            try:
                return self.camera_frame(decompress_frame(msg))
            except FrameCodecError:
                return []   # nothing to draw; fusion logs and refuses the same frame
        if isinstance(msg, PointCloud) and topic.endswith("clay_cloud"):
            return self.clay_cloud(msg, ns)
        if isinstance(msg, ArmState):
            return self.arm_state(msg, ns)
        if isinstance(msg, PlannerChoice):
            return [("/view/planner/state", {"planner": msg.planner, "options": msg.options or {}})]
        if isinstance(msg, CameraPoses):
            return self.poses(msg, ns)
        if isinstance(msg, QueryTrace):
            return self.trace(msg)
        return []

    def camera_frame(self, f: CameraFrame) -> list:
        return [(f"/view/camera/{f.camera}/color", raw_image(f.color, "rgb8", f.capture_ns, f.camera)),
                (f"/view/camera/{f.camera}/depth", raw_image(f.depth_mm, "16UC1", f.capture_ns, f.camera))]

    def clay_cloud(self, cloud: PointCloud, ns: int) -> list:
        if len(cloud.points) == 0:  # an error round: nothing to draw
            return []
        out = [("/view/fusion/clay_cloud", point_cloud(cloud.points, ns))]
        if self.target is not None:
            out.append(("/view/sculpt/cd", {"observed_cd": chamfer_scaled(cloud.points, self.target), "cd": CD_NAME}))
        return out

    def arm_state(self, s: ArmState, ns: int) -> list:
        pose = np.eye(4)
        pose[:3, :3] = Rotation.from_quat(s.quaternion_xyzw).as_matrix()
        pose[:3, 3] = s.position
        return [("/view/tf", _fg().FrameTransforms(transforms=[transform(ROBOT_FRAME, FINGERTIPS_FRAME, pose, ns)])),
                ("/view/arm/gripper", {"width": float(s.gripper_width), "phase": s.phase})]

    def poses(self, p: CameraPoses, ns: int) -> list:
        self.camera_poses = {c: np.asarray(T, float) for c, T in zip(p.cameras or [], p.poses)}
        return self.static_transforms(ns)

    def static_transforms(self, ns: int) -> list:
        """The cameras' transforms (re-sent now and then live: a client that joins later needs them)."""
        if not self.camera_poses:
            return []
        return [("/view/tf", _fg().FrameTransforms(transforms=[transform(ROBOT_FRAME, cam, T, ns)
                                                          for cam, T in sorted(self.camera_poses.items())]))]

    def trace(self, tr: QueryTrace) -> list:
        """A plan request (the target), a plan reply (the grasp and its CDs), a predict reply (the cloud)."""
        ns = tr.header.stamp_ns
        if tr.key not in TRACED or (tr.role != "reply" and tr.key != "planner/plan"):
            return []
        try:
            inner = decode(tr.payload)
        except MessageError:
            return []
        if isinstance(inner, PlanRequest):
            self.target = np.asarray(inner.target, np.float64)
            self.state = np.asarray(inner.state, np.float32)
            return [("/view/planner/target", point_cloud(inner.target, ns))]
        if isinstance(inner, PlanReply):
            return self.plan_reply(inner, ns)
        if isinstance(inner, PredictReply) and len(inner.clouds):
            return self.predicted(inner, ns)
        if isinstance(inner, CameraPoses):  # fusion's answer to a viewer or a viewable recorder
            return self.poses(inner, ns)
        return []

    def plan_reply(self, r: PlanReply, ns: int) -> list:
        nan = lambda v: None if v is None or not math.isfinite(v) else float(v)  # JSON has no NaN
        out = [("/view/planner/step", {"step": int(r.step), "planner": r.planner, "predicted_cd": nan(r.predicted_cd),
                                  "current_cd": nan(r.current_cd), "stop": bool(r.stop), "reason": r.reason})]
        if np.all(np.isfinite(r.action)) and not r.stop:
            self.chosen = np.asarray(r.action, np.float64)
            out.append((GRASP_TOPIC, grasp_boxes(r.action, ns)))
        return out

    def predicted(self, reply: PredictReply, ns: int) -> list:
        return [("/view/model/predicted_cloud", point_cloud(reply.clouds[0], ns))]
