"""Fusion service: one capture round of the configured cameras -> one 2048-point clay cloud.

Inputs: "camera/<name>/frames" (CameraFrame) per configured camera, or "camera/<name>/compressed"
(CompressedCameraFrame, decoded here; a frame that does not decode is refused, logged, and the round goes on
without it), and "camera/trigger" (Tick), which only advances event time. Outputs: "fusion/clay_cloud" (PointCloud, robot frame, metres, with
source_frames = camera -> frame number, and flags) and, with publish_scene, "fusion/scene_cloud" (the
cropped fused scene with colours). Queryable: "fusion/calibration" (CameraPosesRequest -> CameraPoses), the
camera poses it fuses with, for viewers.

Rounds. Frames are grouped by frame number (the camera service numbers a round by its trigger count).
A round is fused when every camera has delivered it, or when event time (the header stamp of any later
input, never the wall clock, so replay makes the same decisions) passes `round_timeout_s` after its first
frame: then it is fused from the cameras present and flagged "missing:<cam>". A newer complete round also
closes every older one. A frame for a round already closed is stale: it is dropped and counted, never mixed
into a later cloud. A frame whose capture time is more than `max_skew_s` off the round's median is
excluded too and flagged "stale:<cam>". An old frame number with a capture time newer than every closed
round's (by more than max_skew_s) means the trigger count restarted (a new cell session counts from 1):
numbering starts over.

Errors. A round that cannot give a cloud (bad intrinsics, all-zero depth, empty crop, nothing of the clay
colour, too few cameras) publishes a PointCloud with status "error: <reason>" and no points, so whoever
waits for that round hears about it at once; health() turns "degraded" with the reason (it reaches the
heartbeat). The service keeps serving the next round.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sculptbot.interfaces import CameraFrame, CameraPoses, CameraPosesRequest, PointCloud, Tick
from sculptbot.interfaces.frames import CompressedCameraFrame, FrameCodecError, decompress_frame
from sculptbot.runtime.service import Input, Output, Queryable, Refused, Service
from services.fusion import DEFAULT_CALIBRATION, calibrate
from services.fusion.pipeline import FusionError, Params, Stage, View, fuse
from sculptbot.interfaces.topics import (CAMERA_TRIGGER, CLAY_CLOUD, FUSION_CALIBRATION, SCENE_CLOUD, camera_compressed,
                                        camera_frames)


class FusionService(Service):
    kind = "fusion"

    @dataclass
    class Config:
        cameras: list = field(default_factory=lambda: ["cam0", "cam1", "cam2", "cam3"])
        calibration: str = DEFAULT_CALIBRATION
        # camera -> 4x4 pose_robot_camera. Loaded from `calibration` when not given, and then kept in the
        # config, so the ServiceInfo a recording holds carries the poses and replay needs no file.
        poses: dict | None = None
        round_timeout_s: float = 3.0  # simulated cameras render one after another: about 1 s a round
        max_skew_s: float = 0.1
        min_cameras: int = 2
        max_pending: int = 8  # rounds waiting for frames; older ones are closed first
        publish_scene: bool = False
        lab_min: list = field(default_factory=lambda: [None, None, None])
        lab_max: list = field(default_factory=lambda: [None, -5.0, None])
        voxel: float = 0.0015
        n_points: int = 2048
        seed: int = 0
        trigger_topic: str = CAMERA_TRIGGER.topic

    def __init__(self, config=None, name=None):
        super().__init__(config, name)
        c = self.config
        if c.poses is None:
            c.poses = {k: v.tolist() for k, v in calibrate.load(c.calibration).items()}
        self.poses = {k: np.asarray(v, dtype=np.float64).reshape(4, 4) for k, v in c.poses.items()}
        missing = [cam for cam in c.cameras if cam not in self.poses]
        if missing:
            raise FusionError(f"no calibrated pose for {missing} (calibration has {sorted(self.poses)})")
        self.params = Params(stage=Stage(), lab_min=tuple(c.lab_min), lab_max=tuple(c.lab_max),
                             voxel=c.voxel, n_points=c.n_points, seed=c.seed)
        self.inputs = {f"frames/{cam}": Input(camera_frames(cam),
                                              handler=lambda ctx, msg, cam=cam: self.on_frame(ctx, cam, msg))
                       for cam in c.cameras}
        # A camera with a codec sends its frames compressed (sculptbot/interfaces/frames.py): decoded here.
        self.inputs.update({f"compressed/{cam}": Input(camera_compressed(cam),
                                                       handler=lambda ctx, msg, cam=cam: self.on_compressed(ctx, cam, msg))
                            for cam in c.cameras})
        # A trigger with no frames after it is how a round that lost every camera still times out.
        self.inputs["trigger"] = Input(c.trigger_topic, Tick, handler=lambda ctx, msg: self._expire(ctx))
        self.outputs = {"clay_cloud": Output(CLAY_CLOUD)}
        self.queryables = {"calibration": Queryable(FUSION_CALIBRATION, self.calibration)}
        if c.publish_scene:
            self.outputs["scene_cloud"] = Output(SCENE_CLOUD)
        self.pending: dict[int, dict] = {}  # round -> {"first_ns": int, "frames": {camera: CameraFrame}}
        self.last_closed = -1
        self.last_capture_ns = 0  # latest capture time among the frames of closed rounds
        self.stats = {"rounds": 0, "errors": 0, "flagged": 0, "stale_frames": 0}
        self.last_problem = ""

    # --------------------------------------------------------------------------------- events
    def calibration(self, ctx, request: CameraPosesRequest) -> CameraPoses:
        """The camera poses this fusion uses (for viewers: services/viewer/)."""
        cams = list(self.config.cameras)
        return CameraPoses(cameras=cams, poses=np.stack([self.poses[c] for c in cams]),
                           source=self.config.calibration or "inline poses")

    def on_compressed(self, ctx, cam: str, msg: CompressedCameraFrame) -> None:
        try:
            frame = decompress_frame(msg)
        except FrameCodecError as exc:
            raise Refused(f"compressed frame {msg.frame} from {cam}: {exc}") from None
        self.on_frame(ctx, cam, frame.with_header(msg.header))

    def on_frame(self, ctx, cam: str, msg: CameraFrame) -> None:
        self._expire(ctx)
        if msg.camera != cam:
            self._warn(ctx, f"frame on {cam}'s topic claims camera {msg.camera!r}; ignored")
            return
        r = int(msg.frame)
        if r <= self.last_closed and msg.capture_ns > self.last_capture_ns + self.config.max_skew_s * 1e9:
            # An old number but a new capture: the trigger source restarted its count, not a stale frame.
            self._warn(ctx, f"frame numbers restarted ({cam} sent {r} after round {self.last_closed})")
            for older in sorted(self.pending):
                self._close(ctx, older)
            self.last_closed = -1
        if r <= self.last_closed:
            self.stats["stale_frames"] += 1
            self._warn(ctx, f"stale frame {r} from {cam}: round {self.last_closed} is already closed; dropped")
            return
        entry = self.pending.setdefault(r, {"first_ns": ctx.now_ns, "frames": {}})
        if cam in entry["frames"]:
            self._warn(ctx, f"second frame {r} from {cam}; the first is kept")
            return
        entry["frames"][cam] = msg
        if len(entry["frames"]) == len(self.config.cameras):
            for older in sorted(k for k in self.pending if k <= r):
                self._close(ctx, older)
        while len(self.pending) > self.config.max_pending:
            self._close(ctx, min(self.pending))

    def _expire(self, ctx) -> None:
        deadline_ns = int(self.config.round_timeout_s * 1e9)
        for r in sorted(self.pending):
            if ctx.now_ns - self.pending[r]["first_ns"] >= deadline_ns:
                self._close(ctx, r)

    def _warn(self, ctx, text: str) -> None:
        self.last_problem = text
        ctx.log.warning(text)

    # --------------------------------------------------------------------------------- fusing
    def _close(self, ctx, r: int) -> None:
        frames = self.pending.pop(r)["frames"]
        self.last_closed = max(self.last_closed, r)
        self.last_capture_ns = max(self.last_capture_ns, max(f.capture_ns for f in frames.values()))
        flags = [f"missing:{cam}" for cam in self.config.cameras if cam not in frames]
        median = float(np.median([f.capture_ns for f in frames.values()]))
        for cam in sorted(frames):
            if abs(frames[cam].capture_ns - median) > self.config.max_skew_s * 1e9:
                flags.append(f"stale:{cam}")
                del frames[cam]
        source = {cam: int(frames[cam].frame) for cam in sorted(frames)}
        self.stats["rounds"] += 1
        try:
            if len(frames) < self.config.min_cameras:
                raise FusionError(f"{len(frames)} usable camera(s) {sorted(frames)}, "
                                  f"{self.config.min_cameras} needed")
            views = [View(cam, f.color, f.depth_mm, f.intrinsics, f.depth_scale_m, self.poses[cam])
                     for cam, f in sorted(frames.items())]
            out = fuse(views, self.params, with_scene=self.config.publish_scene)
        except FusionError as exc:
            self.stats["errors"] += 1
            self._warn(ctx, f"round {r}: no cloud: {exc}")
            ctx.publish("clay_cloud", PointCloud(points=np.empty((0, 3), np.float32), source_frames=source,
                                                 flags=flags, status=f"error: {exc}"))
            return
        if flags:
            self.stats["flagged"] += 1
            self._warn(ctx, f"round {r} fused from {sorted(frames)} only: {', '.join(flags)}")
        else:
            self.last_problem = ""
        ctx.publish("clay_cloud", PointCloud(points=out.points, source_frames=source, flags=flags))
        if self.config.publish_scene:
            ctx.publish("scene_cloud", PointCloud(points=out.scene, colors=out.scene_colors,
                                                  source_frames=source, flags=flags))

    def health(self):
        details = {**self.stats, "last_round": self.last_closed, "pending": sorted(self.pending)}
        if self.last_problem:
            return "degraded", {**details, "problem": self.last_problem}
        return "running", details
