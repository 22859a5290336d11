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
  /view/camera/<cam>/calibration                  CameraCalibration (pinhole, no distortion: the frame's own)
  /view/tf                                        FrameTransforms (robot -> each camera, robot -> fingertips)
  /view/fusion/clay_cloud                          PointCloud (the observed clay)
  /view/planner/target                             PointCloud (the target of the latest plan request; emptied when
                                                   the simulated world is reset: that episode is over)
  /view/model/predicted_cloud                      PointCloud (the model's next cloud for the chosen grasp)
  /view/planner/grasp                              SceneUpdate (the two fingertip boxes of the chosen grasp, closed)
  /view/planner/step                               JSON {step, planner, predicted_cd, current_cd, stop, reason}
  /view/sculpt/cd                                  JSON {observed_cd}: the CD to the target of each cloud the
                                                   episode planned from, and of the one after each squeeze
  /view/planner/state                              JSON {planner, options}
  /view/arm/gripper                                JSON {width, phase}

Images are named after the camera of the bus topic they came on (camera/<cam>/frames or /compressed, which
is decoded), never after the frame's own `camera` field. Bad input is left out, not fatal: points with a NaN
or infinite coordinate, a camera pose that is no rigid transform, an arm state whose quaternion has no
direction; each kind is logged once and counted (Bridge.dropped). JSON gets null for NaN (mcap_sink.py).

A new episode never shows the last one's plan as current: the world's reset (`_trace/world/reset`, the simulated
cell's start cylinder) empties the target and the predicted cloud and takes the grasp away, and so does the
first plan request of an episode (step 0) or one toward another target (a real cell resets nothing).
"""
from __future__ import annotations

import logging
import math

import numpy as np
from scipy.spatial.transform import Rotation

from sculptbot.interfaces.frames import CompressedCameraFrame, FrameCodecError, decompress_frame
from sculptbot.interfaces import (ArmState, CameraFrame, CameraPoses, PlannerChoice, PlanReply, PlanRequest,
                                  PointCloud, PredictReply, QueryTrace, WorldReply)
from sculptbot.interfaces.cell import FINGER_HEIGHT, FINGER_THICK, FINGER_WIDTH
from sculptbot.interfaces.chamfer import CD_NAME, chamfer_scaled
from sculptbot.runtime.bus import TRACE
from sculptbot.runtime.messages import MessageError, decode

ROBOT_FRAME, FINGERTIPS_FRAME = "robot", "fingertips"
GRASP_TOPIC = "/view/planner/grasp"
TF_TOPIC = "/view/tf"
# What each viewer topic carries: a Foxglove message's name (in `foxglove.messages`), or "json" (a plot's
# dict). The live viewer advertises them all when it starts (a channel made on first use loses its first
# message to clients already connected: they subscribe only after the advertisement reaches them).
TOPICS = {TF_TOPIC: "FrameTransforms", "/view/fusion/clay_cloud": "PointCloud", "/view/planner/target": "PointCloud",
          "/view/model/predicted_cloud": "PointCloud", GRASP_TOPIC: "SceneUpdate", "/view/planner/step": "json",
          "/view/sculpt/cd": "json", "/view/planner/state": "json", "/view/arm/gripper": "json"}
# Topics whose latest message stands until the next (a state, not a stream): the live viewer re-sends it to
# a client that subscribes later. The cameras' transforms on TF_TOPIC are re-sent too (by the viewer).
# The clay cloud and the gripper too: a triggered camera captures only when an episode observes, and the arm
# reports only while it moves, so a client that joins between them would get neither for minutes.
LATCHED = {"/view/planner/state", "/view/planner/target", GRASP_TOPIC, "/view/model/predicted_cloud",
           "/view/fusion/clay_cloud", "/view/arm/gripper"}
log = logging.getLogger("sculptbot.viewer.bridge")


def camera_topics(camera: str) -> dict[str, str]:
    return {f"/view/camera/{camera}/color": "RawImage", f"/view/camera/{camera}/depth": "RawImage",
            f"/view/camera/{camera}/calibration": "CameraCalibration"}


def topics_for(cameras) -> dict[str, str]:
    """Every topic a bridge fed these cameras can give, with what it carries (TOPICS)."""
    out = dict(TOPICS)
    for cam in cameras:
        out.update(camera_topics(cam))
    return out


def message_class(kind: str):
    """The Foxglove message class of a TOPICS entry (None for "json")."""
    return None if kind == "json" else getattr(_fg(), kind)
# The queryables whose traces the bridge draws; every other trace (renders, scores: large) is not decoded.
TRACED = {"planner/plan", "model/predict", "fusion/calibration", "world/reset"}
TRACE_PREFIX = f"{TRACE}/"
GRASP_RGBA = (0.95, 0.35, 0.1, 0.8)


SDK_PACKAGE = "foxglove-sdk"  # the pip package of `import foxglove`


class SdkMissing(ImportError):
    """The Foxglove SDK does not import: no message can be converted, so this is no per-message failure."""


def import_sdk(submodule: str = ""):
    """The optional SDK (`foxglove`, or its `submodule`), imported by whoever makes Foxglove messages or
    serves them; SdkMissing without it."""
    import importlib
    try:
        sdk = importlib.import_module("foxglove")
        return importlib.import_module(f"foxglove.{submodule}") if submodule else sdk
    except ImportError as exc:
        raise SdkMissing(f"the Foxglove SDK does not import ({exc}): pip install {SDK_PACKAGE}") from None


def _fg():
    return import_sdk("messages")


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


def finite_points(points) -> tuple[np.ndarray, int]:
    """(the points with finite x, y, z, as float32 N x 3; how many were dropped)."""
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    keep = np.isfinite(pts).all(axis=1)
    return (pts, 0) if keep.all() else (pts[keep], int(len(pts) - keep.sum()))


def rigid(pose) -> np.ndarray | None:
    """A 4x4 rigid transform as float64, or None when it is none (not 4x4, not finite, its rotation part
    not orthonormal and right-handed: a singular or mirrored calibration has no rotation to draw)."""
    try:
        T = np.asarray(pose, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if T.shape != (4, 4) or not np.isfinite(T).all():
        return None
    R = T[:3, :3]
    if np.linalg.det(R) <= 0 or not np.allclose(R.T @ R, np.eye(3), atol=1e-3):
        return None
    return T


def unit_quaternion(q) -> np.ndarray | None:
    """q (x, y, z, w) normalised, or None when it has no direction (all zero, not finite)."""
    q = np.asarray(q, dtype=np.float64).reshape(-1)
    norm = float(np.linalg.norm(q)) if q.shape == (4,) and np.isfinite(q).all() else 0.0
    return q / norm if norm > 1e-9 else None


def point_cloud(points: np.ndarray, ns: int, frame: str = ROBOT_FRAME):
    """x, y, z float32, packed (the schema Foxglove's 3D panel and Rerun's MCAP loader read). Points with a
    NaN or infinite coordinate are left out (Bridge drops them before, and says so once)."""
    fg = _fg()
    pts, _ = finite_points(points)
    pts = np.ascontiguousarray(pts)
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


def calibration(k, ns: int, frame: str):
    """A camera's pinhole intrinsics (CameraIntrinsics) as Foxglove's CameraCalibration: with it the Image
    panel draws the 3D scene's clouds and boxes over the picture. Frames are rectified: no distortion."""
    fx, fy, cx, cy = float(k.fx), float(k.fy), float(k.cx), float(k.cy)
    return _fg().CameraCalibration(timestamp=timestamp(ns), frame_id=frame, width=int(k.width), height=int(k.height),
                                   distortion_model="plumb_bob", D=[0.0] * 5, K=[fx, 0, cx, 0, fy, cy, 0, 0, 1],
                                   R=[1.0, 0, 0, 0, 1, 0, 0, 0, 1], P=[fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0])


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


def grasp_cleared(ns: int):
    """A SceneUpdate taking the chosen grasp's boxes away (the planner stopped: no grasp is chosen)."""
    fg = _fg()
    return fg.SceneUpdate(deletions=[fg.SceneEntityDeletion(timestamp=timestamp(ns), id="grasp",
                                                            type=fg.SceneEntityDeletionType.MatchingId)])


class Bridge:
    """One SculptBot message -> [(topic, Foxglove message or JSON dict)]. `convert` dispatches on the message
    type (and, for query traces, on the queryable); unknown messages give nothing."""

    def __init__(self):
        self.target: np.ndarray | None = None  # of the latest plan request
        self.state: np.ndarray | None = None  # of the latest plan request (the live viewer predicts from it)
        self.chosen: np.ndarray | None = None  # the latest grasp a plan reply chose (drawn on GRASP_TOPIC)
        # The observed CD (/view/sculpt/cd) is that of the cloud each plan request plans from, against its
        # target: a fused cloud alone does not say which target it is for (the next episode's first cloud comes
        # before its first request). The one cloud after a squeeze (the arm's state says "close") is measured
        # at once (an episode that ends on its budget plans no more); its request, which plans from it, is
        # then not measured twice.
        self.after_grasp = False
        self.planned: np.ndarray | None = None   # the latest plan reply's finite action, stop or not
        self.measured: np.ndarray | None = None   # the latest cloud whose CD was sent
        self.latest_ns = 0   # the stamp of the latest message converted: the cameras' transforms are re-sent at it
        self.camera_poses: dict[str, np.ndarray] = {}
        self.warned: set[str] = set()  # what was already logged once (bad input is said once, then counted)
        self.dropped: dict[str, int] = {}  # what was left out of which message, counted
        self.last_problem = ""  # the text of the latest of them

    def _bad(self, what: str, text: str, n: int = 1) -> None:
        """Count bad input (a NaN point, a quaternion of no direction, ...), and log it the first time."""
        self.dropped[what] = self.dropped.get(what, 0) + n
        self.last_problem = text
        if what not in self.warned:
            self.warned.add(what)
            log.warning("%s (said once; counted in the heartbeat's details as dropped[%r])", text, what)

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

    @staticmethod
    def camera_of(topic: str) -> str | None:
        """The camera a bus topic camera/<cam>/frames|compressed is of (None for other topics): images are
        named after the topic they came on, never after the message's own `camera` field."""
        parts = topic.split("/")
        return parts[1] if len(parts) == 3 and parts[0] == "camera" and parts[2] in ("frames", "compressed") \
            and parts[1] else None

    def convert(self, topic: str, msg) -> list[tuple[str, object]]:
        ns = msg.header.stamp_ns
        self.latest_ns = ns
        if isinstance(msg, (CameraFrame, CompressedCameraFrame)):
            camera = self.camera_of(topic)
            if camera is None:
                return []  # a frame on no camera's topic: no image topic to give it
            if isinstance(msg, CompressedCameraFrame):
                try:
                    msg = decompress_frame(msg)
                except FrameCodecError as exc:
                    self._bad(f"frames:{camera}", f"a compressed frame of {camera} does not decode ({exc}): "
                              "not drawn")
                    return []   # nothing to draw; fusion logs and refuses the same frame
            return self.camera_frame(msg, camera)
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

    def camera_frame(self, f: CameraFrame, camera: str | None = None) -> list:
        camera = camera or f.camera
        return [(f"/view/camera/{camera}/color", raw_image(f.color, "rgb8", f.capture_ns, camera)),
                (f"/view/camera/{camera}/depth", raw_image(f.depth_mm, "16UC1", f.capture_ns, camera)),
                (f"/view/camera/{camera}/calibration", calibration(f.intrinsics, f.capture_ns, camera))]

    def _finite(self, points, what: str) -> np.ndarray:
        pts, dropped = finite_points(points)
        if dropped:
            self._bad(what, f"{what}: {dropped} of {dropped + len(pts)} points have a NaN or infinite coordinate; "
                      "drawn without them", dropped)
        return pts

    def clay_cloud(self, cloud: PointCloud, ns: int) -> list:
        points = self._finite(cloud.points, "fusion/clay_cloud")
        if len(points) == 0:  # an error round (or nothing finite): nothing to draw
            return []
        out = [("/view/fusion/clay_cloud", point_cloud(points, ns, cloud.frame_id or ROBOT_FRAME))]
        if self.after_grasp and self.target is not None and len(self.target):
            self.after_grasp = False
            out.append(self._observed_cd(points))
        return out

    def _observed_cd(self, points: np.ndarray) -> tuple[str, dict]:
        self.measured = points
        return ("/view/sculpt/cd", {"observed_cd": chamfer_scaled(points, self.target), "cd": CD_NAME})

    def arm_state(self, s: ArmState, ns: int) -> list:
        out = []
        if s.phase == "close" and self.target is not None:   # a squeeze: the next cloud is its result
            self.after_grasp = True
            if self.chosen is None and self.planned is not None:   # a stop's best grasp, made (--keep-going)
                self.chosen = self.planned
                out.append((GRASP_TOPIC, grasp_boxes(self.planned, ns)))
        q, position = unit_quaternion(s.quaternion_xyzw), np.asarray(s.position, np.float64)
        if q is None or not np.isfinite(position).all():
            self._bad("arm/state", f"an arm state with no fingertip pose (position {position.tolist()}, quaternion "
                      f"{np.asarray(s.quaternion_xyzw).tolist()}): its fingertip frame is not drawn")
        else:
            pose = np.eye(4)
            pose[:3, :3] = Rotation.from_quat(q).as_matrix()
            pose[:3, 3] = position
            out.append((TF_TOPIC, _fg().FrameTransforms(transforms=[transform(ROBOT_FRAME, FINGERTIPS_FRAME, pose,
                                                                               ns)])))
        return out + [("/view/arm/gripper", {"width": float(s.gripper_width), "phase": s.phase})]

    def poses(self, p: CameraPoses, ns: int) -> list:
        """Adopt fusion's camera poses (those that are rigid transforms, one per named camera)."""
        names = list(p.cameras or [])
        if len(names) != len(p.poses):
            self._bad("camera_poses", f"fusion's camera poses name {len(names)} cameras for {len(p.poses)} poses: "
                      "only the named ones are drawn")
        poses = {}
        for cam, T in zip(names, p.poses):
            good = rigid(T)
            if good is None or not isinstance(cam, str) or not cam:
                self._bad("camera_poses", f"fusion's pose of camera {cam!r} is no rigid transform (singular, "
                          f"mirrored or not finite): {np.asarray(T).tolist()}; that camera is not drawn")
                continue
            poses[cam] = good
        self.camera_poses = poses
        return self.static_transforms(ns)

    def static_transforms(self, ns: int) -> list:
        """The cameras' transforms (re-sent now and then live: a client that joins later needs them)."""
        if not self.camera_poses:
            return []
        return [(TF_TOPIC, _fg().FrameTransforms(transforms=[transform(ROBOT_FRAME, cam, T, ns)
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
        if tr.key == "world/reset":
            return self.reset(ns) if isinstance(inner, WorldReply) and inner.ok else []
        if isinstance(inner, PlanRequest):
            target = self._finite(inner.target, "planner/target").astype(np.float64)
            same_target = self.target is not None and np.array_equal(target, self.target)
            # An episode's first plan, or one toward another target: the grasp and prediction drawn are of
            # the episode before (a reset, when there was one, took them away already).
            out = self.unplanned(ns) if (inner.step == 0 or not same_target) and self.planned is not None else []
            self.target = target
            self.state = np.asarray(inner.state, np.float32)
            out.append(("/view/planner/target", point_cloud(self.target, ns)))
            state = self._finite(self.state, "planner/state")
            measured = same_target and self.measured is not None and np.array_equal(self.measured, state)
            if len(state) and len(self.target) and not measured:
                out.append(self._observed_cd(state))
            self.after_grasp = False
            return out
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
        self.planned = np.asarray(r.action, np.float64) if np.all(np.isfinite(r.action)) else None
        if self.planned is not None and not r.stop:
            self.chosen = self.planned
            out.append((GRASP_TOPIC, grasp_boxes(r.action, ns)))
        elif r.stop:   # no grasp is chosen: the last one's boxes and predicted cloud would look chosen still
            # (with --keep-going the episode makes this stop's best grasp anyway: drawn again at its squeeze)
            self.chosen = None
            out += [(GRASP_TOPIC, grasp_cleared(ns)), ("/view/model/predicted_cloud", point_cloud(np.zeros((0, 3)), ns))]
        return out

    def unplanned(self, ns: int) -> list:
        """No grasp chosen, none planned: the boxes taken away, the predicted cloud emptied."""
        self.chosen = self.planned = None
        return [(GRASP_TOPIC, grasp_cleared(ns)), ("/view/model/predicted_cloud", point_cloud(np.zeros((0, 3)), ns))]

    def reset(self, ns: int) -> list:
        """The world put its start cylinder back: the episode before is over, its target, grasp and prediction
        are no longer what the cell works toward (the next episode's come with its first plan request)."""
        self.target = self.state = self.measured = None
        self.after_grasp = False
        return self.unplanned(ns) + [("/view/planner/target", point_cloud(np.zeros((0, 3)), ns))]

    def predicted(self, reply: PredictReply, ns: int) -> list:
        return [("/view/model/predicted_cloud", point_cloud(self._finite(reply.clouds[0], "model/predicted_cloud"),
                                                           ns))]
