"""Fusion service: one capture round of the configured cameras -> one 2048-point clay cloud.

Inputs: "camera/<name>/frames" (CameraFrame) per configured camera, or "camera/<name>/compressed"
(CompressedCameraFrame, decoded here; a frame that does not decode is refused, logged, and the round goes on
without it), and "camera/trigger" (Tick), which advances event time and says which rounds were asked for.
Outputs: "fusion/clay_cloud" (PointCloud, robot frame, metres, with source_frames = camera -> frame number,
and flags) and, with publish_scene, "fusion/scene_cloud" (the cropped fused scene with colours).
Queryable: "fusion/calibration" (CameraPosesRequest -> CameraPoses), the camera poses it fuses with, for
viewers.

Rounds. Frames are grouped by frame number (the camera service numbers a round by its trigger count).
A round is fused when every camera has delivered it, or when event time (the header stamp of any later
input, never the wall clock, so replay makes the same decisions) passes `round_timeout_s` after its first
frame: then it is fused from the cameras present and flagged "missing:<cam>". A newer complete round also
closes every older one. A frame for a round already closed is stale: it is dropped and counted, never mixed
into a later cloud. A frame whose capture time is more than `max_skew_s` off the round's median is
excluded too and flagged "stale:<cam>". An old frame number with a capture time newer than every closed
round's (by more than max_skew_s) means the trigger count restarted (a new cell session counts from 1):
numbering starts over.

Implausible frames. A frame on one camera's topic that names another camera, one numbered below 0, captured
before 0 ns, or numbered more than `max_rounds_ahead` past the count of a trigger heard within the last
`round_timeout_s`, is refused (logged, counted in "refused_frames") and never held for a round. And one
frame alone never moves the round bookkeeping: the last closed round moves only when two of a round's frames
agree on it or a trigger asked for it, the capture time a restart is told by only when two frames agree on
it. So no single frame, however wrong its number or clock, makes later rounds stale or hides a restart:
fusion recovers by itself. Capture times are not checked against event time: they need not share a clock
(sculptbot/apps/local_cell.py stamps fusion's input with its own; a RealSense recording played back carries
the times it was recorded at, services/camera/realsense_backend.py).

Views. A frame the pipeline cannot use (colour and depth not aligned, intrinsics not of the image, all-zero
depth) is left out and flagged "bad:<cam>: <reason>"; one that gives no clay point (it does not see the
stage) is flagged "empty:<cam>". Neither is in the cloud's source_frames. The round is fused from the rest
when at least `min_cameras` remain.

Errors. A round that cannot give a cloud (an empty crop, nothing of the clay colour, fewer than min_cameras
usable cameras: the reason names each one left out) publishes a PointCloud with status "error: <reason>", no
points, and source_frames naming every frame the round received, so whoever waits for that round hears about
it at once (sculptbot/apps/cell.py matches clouds to rounds by source_frames); health() turns "degraded"
with the reason (it reaches the heartbeat). The service keeps serving the next round.
"""
from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field

import numpy as np

from sculptbot.interfaces import CameraFrame, CameraPoses, CameraPosesRequest, PointCloud, Tick
from sculptbot.interfaces.frames import CompressedCameraFrame, FrameCodecError, decompress_frame
from sculptbot.runtime import config_types
from sculptbot.runtime.ports import NAME
from sculptbot.runtime.service import Input, Output, Queryable, Refused, Service
from services.fusion import DEFAULT_CALIBRATION, calibrate
from services.fusion.pipeline import FusionError, Params, Stage, View, fuse, view_problem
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
        # camera -> the serial its pose was calibrated with (loaded with the poses; kept for replay alike). A
        # frame from another device is refused: swapped or replaced cameras fused at these poses give a cloud
        # of misplaced views. A camera without one (older files, inline poses) is not checked.
        serials: dict | None = None
        round_timeout_s: float = 3.0  # simulated cameras render one after another: about 1 s a round
        max_skew_s: float = 0.1
        # A frame answers a trigger that fusion hears too. Generous: it only has to catch numbers no trigger
        # asked for (a lone frame's round never moves the bookkeeping anyway, see _closed_round).
        max_rounds_ahead: int = 1000
        min_cameras: int = 2
        max_pending: int = 8  # rounds waiting for frames; older ones are closed first
        publish_scene: bool = False
        lab_min: list = field(default_factory=lambda: [None, None, None])
        lab_max: list = field(default_factory=lambda: [None, -5.0, None])
        voxel: float = 0.0015
        n_points: int = 2048
        seed: int = 0
        trigger_topic: str = CAMERA_TRIGGER.topic

        def __post_init__(self):
            # Here, not in __init__: `up --dry-run` builds Configs, never services, and a calibration file
            # that is missing, does not parse or lacks a camera would fail every restart alike.
            _check_cameras(self.cameras)
            if self.poses is None and not os.path.exists(self.calibration):
                # Said, not refused, here: a launch file names the file `sculptbot calibrate` will write on
                # its cell (launch/hardware.yaml), and `up --dry-run` of it elsewhere must pass. The service
                # refuses to start without it (__init__: exit 2, which `up` does not restart).
                logging.getLogger("sculptbot.fusion").warning(
                    "fusion: calibration %s: no such file yet (`sculptbot calibrate` writes it); fusion will "
                    "not start without it", self.calibration)
            else:
                self.load_poses()
            config_types.finite(self)
            config_types.above(self, 0, "round_timeout_s", "voxel")
            config_types.at_least(self, 0, "max_skew_s", "max_rounds_ahead", "seed")
            config_types.at_least(self, 1, "min_cameras", "max_pending")
            # A round's frames are taken at one trigger (a camera within a frame or two of it): frames a
            # second apart show another moment of a moving arm, fused as one cloud.
            config_types.at_most(self, 1.0, "max_skew_s")
            # The model refuses a state under 64 points (services/model/service.py).
            config_types.at_least(self, 64, "n_points")
            config_types.at_most(self, 100_000, "n_points")
            config_types.at_most(self, 2**32 - 1, "seed")   # numpy's default_rng takes any, the CLI's seeds this
            # Coarser than 1 cm leaves a few dozen voxels on the 6 cm clay (2.5 mm already leaves under 2048:
            # services/fusion/pipeline.py Params).
            config_types.at_most(self, 0.01, "voxel")
            if self.min_cameras > len(self.cameras):   # said, not refused: `cameras: [cam0]` alone is a
                # config tests and viewers build (for the calibration queryable); every round would fail
                logging.getLogger("sculptbot.fusion").warning(
                    "fusion: min_cameras %d is more than the %d camera(s) configured %s: every round will be "
                    "an error", self.min_cameras, len(self.cameras), self.cameras)
            _check_lab(self.lab_min, self.lab_max)
            _check_topic("trigger_topic", self.trigger_topic)

        def load_poses(self) -> None:
            """poses from `calibration` unless given; FusionError naming the file (or "poses"), the camera
            and what is wrong unless every configured camera has a rigid 4x4 pose."""
            source = "poses"
            if self.poses is None:
                self.poses = {k: v.tolist() for k, v in calibrate.load(self.calibration).items()}
                if self.serials is None:
                    self.serials = calibrate.load_serials(self.calibration)
                source = f"calibration {self.calibration}"
            _check_poses(self.poses, self.cameras, source)
            _check_serials(self.serials)

    @classmethod
    def check_config(cls, config: dict, name: str | None = None) -> "FusionService.Config":
        """Service.check_config, each refusal a FusionError (a ValueError, as before the checks moved from
        __init__ into Config)."""
        try:
            return super().check_config(config, name)
        except FusionError:
            raise
        except ValueError as exc:
            raise FusionError(str(exc)) from None

    def __init__(self, config=None, name=None):
        super().__init__(config, name)
        c = self.config
        if c.poses is None:   # a calibration file that was not there when the Config was built
            c.load_poses()
        self.poses = {k: np.asarray(v, dtype=np.float64).reshape(4, 4) for k, v in c.poses.items()}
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
        self.inputs["trigger"] = Input(c.trigger_topic, Tick, handler=self.on_trigger)
        self.outputs = {"clay_cloud": Output(CLAY_CLOUD)}
        self.queryables = {"calibration": Queryable(FUSION_CALIBRATION, self.calibration)}
        if c.publish_scene:
            self.outputs["scene_cloud"] = Output(SCENE_CLOUD)
        self.pending: dict[int, dict] = {}  # round -> {"first_ns": int, "frames": {camera: CameraFrame}}
        self.last_closed = -1
        self.last_capture_ns = 0  # latest capture time among the agreeing frames of closed rounds
        self.latest_trigger = -1  # count of the latest trigger heard (-1: none yet) ...
        self.latest_trigger_ns = 0  # ... and when
        self.stats = {"rounds": 0, "errors": 0, "flagged": 0, "stale_frames": 0, "refused_frames": 0}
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

    def on_trigger(self, ctx, msg: Tick) -> None:
        self._expire(ctx)  # first: a trigger with no frames after it is how a round that lost every camera ends
        if msg.count < 0:
            raise Refused(f"trigger count must be >= 0, got {msg.count}")
        self.latest_trigger, self.latest_trigger_ns = int(msg.count), ctx.now_ns

    def on_frame(self, ctx, cam: str, msg: CameraFrame) -> None:
        self._expire(ctx)
        problem = self._implausible(ctx, cam, msg)
        if problem:
            self.stats["refused_frames"] += 1
            self.last_problem = problem
            raise Refused(problem)  # the runner logs and counts it
        r = int(msg.frame)
        if r <= self.last_closed and msg.capture_ns > self.last_capture_ns + self.config.max_skew_s * 1e9:
            # An old number but a new capture: the trigger source restarted its count, not a stale frame.
            # A trigger that counted back to this round announced it (a new session, an episode's reset).
            text = f"frame numbers restarted ({cam} sent {r} after round {self.last_closed})"
            if self._trigger_is_recent(ctx) and self.latest_trigger == r:
                ctx.log.info("%s, as the trigger's count did", text)
            else:
                self._warn(ctx, text)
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

    def _implausible(self, ctx, cam: str, msg: CameraFrame) -> str | None:
        """Why this frame cannot be what it says, or None: held, it would open a round no other camera
        takes part in."""
        r, capture_ns = int(msg.frame), int(msg.capture_ns)
        if msg.camera != cam:   # another camera's frame (a miswired topic), fused at this camera's pose
            return f"frame {r} on {cam}'s topic claims camera {msg.camera!r}"
        calibrated = (self.config.serials or {}).get(cam)
        if calibrated and msg.serial and msg.serial != calibrated:
            return (f"frame {r} from {cam} was taken by device {msg.serial!r}, but {cam} was calibrated with "
                    f"{calibrated!r} ({self.config.calibration}): cameras swapped or replaced are fused at the "
                    f"wrong pose; give each camera service its calibrated serial, or run `sculptbot calibrate` "
                    f"again")
        if r < 0:
            return f"frame number must be >= 0, got {r} (from {cam})"
        if capture_ns < 0:
            return f"capture time must be >= 0 ns, got {capture_ns} (frame {r} from {cam})"
        # Only a trigger heard lately is a reference: if triggers stop reaching fusion, frames still do.
        if self._trigger_is_recent(ctx) and r - self.latest_trigger > self.config.max_rounds_ahead:
            return (f"frame {r} from {cam} is {r - self.latest_trigger} rounds ahead of the latest trigger "
                    f"({self.latest_trigger}); max_rounds_ahead is {self.config.max_rounds_ahead}")
        return None

    def _expire(self, ctx) -> None:
        deadline_ns = int(self.config.round_timeout_s * 1e9)
        for r in sorted(self.pending):
            if ctx.now_ns - self.pending[r]["first_ns"] >= deadline_ns:
                self._close(ctx, r)

    def _trigger_is_recent(self, ctx) -> bool:
        return (self.latest_trigger >= 0 and
                ctx.now_ns - self.latest_trigger_ns <= self.config.round_timeout_s * 1e9)

    def _warn(self, ctx, text: str) -> None:
        self.last_problem = text
        ctx.log.warning(text)

    # --------------------------------------------------------------------------------- fusing
    def _close(self, ctx, r: int) -> None:
        frames = self.pending.pop(r)["frames"]
        received = {cam: int(f.frame) for cam, f in sorted(frames.items())}
        flags = [f"missing:{cam}" for cam in self.config.cameras if cam not in frames]
        agreeing = self._agreeing(frames, flags)
        self._closed_round(r, agreeing)
        views = {cam: View(cam, f.color, f.depth_mm, f.intrinsics, f.depth_scale_m, self.poses[cam])
                 for cam, f in sorted(agreeing.items())}
        for cam in sorted(views):
            problem = view_problem(views[cam])
            if problem:
                flags.append(f"bad:{cam}: {problem}")
                del views[cam]
        self.stats["rounds"] += 1
        try:
            self._need_cameras(views, flags)
            out = fuse(list(views.values()), self.params, with_scene=self.config.publish_scene)
            for cam in sorted(views):
                if out.counts.get(cam, 0) == 0:
                    flags.append(f"empty:{cam}")
                    del views[cam]
            self._need_cameras(views, flags)
        except FusionError as exc:
            self.stats["errors"] += 1
            self._warn(ctx, f"round {r}: no cloud: {exc}")
            ctx.publish("clay_cloud", PointCloud(points=np.empty((0, 3), np.float32), source_frames=received,
                                                 flags=flags, status=f"error: {exc}"))
            return
        source = {cam: received[cam] for cam in sorted(views)}
        if flags:
            self.stats["flagged"] += 1
            self._warn(ctx, f"round {r} fused from {sorted(views)} only: {', '.join(flags)}")
        else:
            self.last_problem = ""
        ctx.publish("clay_cloud", PointCloud(points=out.points, source_frames=source, flags=flags))
        if self.config.publish_scene:
            ctx.publish("scene_cloud", PointCloud(points=out.scene, colors=out.scene_colors,
                                                  source_frames=source, flags=flags))

    def _agreeing(self, frames: dict, flags: list) -> dict:
        """The frames captured within max_skew_s of the round's median; the others are flagged stale."""
        median = float(np.median([f.capture_ns for f in frames.values()]))
        agreeing = {}
        for cam in sorted(frames):
            if abs(frames[cam].capture_ns - median) > self.config.max_skew_s * 1e9:
                flags.append(f"stale:{cam}")
            else:
                agreeing[cam] = frames[cam]
        return agreeing

    def _closed_round(self, r: int, agreeing: dict) -> None:
        """Move the bookkeeping past round r as far as the round vouches for it: two frames that agree (on
        the number and the capture time) vouch for both, a trigger that asked for round r for its number
        only. One frame alone moves nothing: a bad number would make every later round stale, a bad clock
        would hide the next restart of the count."""
        agreed = len(agreeing) >= min(2, len(self.config.cameras))
        if agreed or r <= self.latest_trigger:
            self.last_closed = max(self.last_closed, r)
        if agreed:
            self.last_capture_ns = max(self.last_capture_ns, max(f.capture_ns for f in agreeing.values()))

    def _need_cameras(self, views: dict, flags: list) -> None:
        if len(views) < self.config.min_cameras:
            left_out = "; ".join(flags)
            raise FusionError(f"{len(views)} usable camera(s) {sorted(views)}, {self.config.min_cameras} needed"
                              + (f" ({left_out})" if left_out else ""))

    def health(self):
        details = {**self.stats, "last_round": self.last_closed, "pending": sorted(self.pending)}
        if self.last_problem:
            return "degraded", {**details, "problem": self.last_problem}
        return "running", details


# --------------------------------------------------------------------------------- config checks

def _check_cameras(cameras) -> None:
    """One or more distinct camera names, each one key chunk: they become topics camera/<name>/frames."""
    if not isinstance(cameras, (list, tuple)) or not cameras:
        raise ValueError(f"cameras must be a list of one or more camera names, got {cameras!r}")
    for cam in cameras:
        if not isinstance(cam, str) or not NAME.fullmatch(cam):
            raise ValueError(f"cameras: {cam!r} is not a camera name (letters, digits, _ . - only: it becomes "
                             f"part of the topic camera/<name>/frames)")
    repeated = sorted({cam for cam in cameras if list(cameras).count(cam) > 1})
    if repeated:
        raise ValueError(f"cameras: {repeated} named more than once")


def _check_poses(poses, cameras, source: str) -> None:
    """Every configured camera has a rigid 4x4 pose (calibrate.pose_problem) in `poses` (camera -> 4x4: a
    calibration file's, or inline: a recording's config, or given by hand)."""
    if not isinstance(poses, dict) or not poses:
        raise FusionError(f"poses must map each camera to its 4x4 pose_robot_camera, got {poses!r}")
    missing = [cam for cam in cameras if cam not in poses]
    if missing:
        raise FusionError(f"no calibrated pose for {missing} ({source} has {sorted(poses)})")
    for cam in cameras:
        problem = calibrate.pose_problem(poses[cam])
        if problem:
            raise FusionError(f"{source}: camera {cam!r}: pose_robot_camera: {problem}")


def _check_serials(serials) -> None:
    if serials is None:
        return
    if not isinstance(serials, dict) or not all(isinstance(k, str) and isinstance(v, str)
                                                for k, v in serials.items()):
        raise FusionError(f"serials must map camera names to their serials (text), got {serials!r}")


def _check_lab(lab_min, lab_max) -> None:
    """The clay's colour box: [L, a, b] bounds, each a finite number or None (no bound on that side)."""
    for key, bounds in (("lab_min", lab_min), ("lab_max", lab_max)):
        if not isinstance(bounds, (list, tuple)) or len(bounds) != 3 or not all(
                v is None or (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v))
                for v in bounds):
            raise ValueError(f"{key} must be [L, a, b], each a finite number or null (no bound), got {bounds!r}")
    for channel, lo, hi in zip("Lab", lab_min, lab_max):
        if lo is not None and hi is not None and not lo < hi:
            raise ValueError(f"lab_min {list(lab_min)} and lab_max {list(lab_max)}: the {channel} bounds select "
                             f"no colour ({lo} is not below {hi})")


def _check_topic(key: str, topic) -> None:
    """A topic under the robot's namespace: key chunks joined by '/', no wildcards, not a runtime key (_*)."""
    chunks = topic.split("/") if isinstance(topic, str) else []
    if not chunks or not all(NAME.fullmatch(c) for c in chunks) or topic.startswith("_"):
        raise ValueError(f"{key} must be a topic such as {CAMERA_TRIGGER.topic!r} (chunks of letters, digits, "
                         f"_ . - joined by '/', not starting with '_'), got {topic!r}")
