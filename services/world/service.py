"""The simulated world: MPM clay on the stage, a MuJoCo FR3 speaking libfranka, and four RGB-D cameras.

The clay runs in a worker process (clay_process.py: Taichi holds the GIL while a kernel runs, which would
starve the simulated robot's 1 kHz state stream). The arm service drives the robot at `robot_host` with the real franky client, exactly as a real Franka.
When the simulated fingers have closed and come to rest, the robot's squeeze detector hands the world the
*executed* grasp read from MuJoCo (fingertip centre, yaw, opening); the world squeezes the clay with it
while the simulated gripper withholds its "done" reply. So the arm cannot open, retreat or answer its
caller before the clay has been squeezed, and any render or ground-truth query made after a grasp reply
shows the squeezed clay.

Queryables (sculptbot/interfaces/topics.py): "world/render" (RenderRequest -> CameraFrame),
"world/ground_truth" (GroundTruthRequest -> GroundTruth), the commands, each its own request type answered
with a WorldReply: "world/reset", "world/snapshot/save" and "world/snapshot/restore" (a named clay state),
"world/calibration_object/place" and ".../remove", "world/squeeze" (an action, without the arm); and
"world/score" (ScoreRequest -> ScoreReply: the oracle planner's scorer). Scoring simulates every candidate
action on a copy of the true clay state (the request's `state` cloud is not used: the world knows better)
and gives the CD (sculptbot/interfaces/chamfer.py, every point) from the 2048-point surface sample it would leave to
the target; current_cd is the present surface sample's. With a `prefix`, those grasps are simulated
first (once, on the copy) and every action after them; with `clouds`, the reply carries each outcome's
surface sample (the two-grasp oracle, oracle-ahead, goes on from them). The clay itself is left untouched. Each candidate
costs a grasp's simulation (2.3 s at the default fidelity), so at most `max_score_actions` per query; the
world tells `up`'s watchdog it is busy for SIMULATED_GRASP_BOUND_S a grasp meanwhile (and for one before
a squeeze or a reset).
Refused (bad_request) before the clay is touched: a squeeze whose x, y or z is outside the action ranges
(sculptbot/interfaces/action.py; z below the stage top within them is still raised to stage top + 1 mm), a
render pose that is not rigid (rotation block not orthonormal, or mirrored), more surface points than particles,
a squeeze while the calibration object stands on the stage (an arm grasp then leaves the clay as it was).
Output "world/squeezes": a GraspResult per applied squeeze (requested = executed = the values from MuJoCo).
Retained output "world/state": a ClayState after every change (squeeze, reset, restore, calibration object
placed or removed). The custodian (sculptbot/runtime/custodian.py) keeps the last one; a restarted world restores it
(Service.restore) and carries on with the same clay. (The simulated robot restarts with the world: the arm
reconnects, see services/arm/service.py.)
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np

from sculptbot.interfaces.chamfer import chamfer_scaled
from sculptbot.interfaces import (CalibrationObjectPlace, CalibrationObjectRemove, CameraFrame, ClayState,
                                  GraspResult, GroundTruth, GroundTruthRequest, RenderRequest, ScoreReply,
                                  ScoreRequest, SnapshotRestore, SnapshotSave, SqueezeRequest, WorldReply, WorldReset)
from sculptbot.interfaces.topics import (WORLD_CALIBRATION_PLACE, WORLD_CALIBRATION_REMOVE, WORLD_GROUND_TRUTH,
                                         WORLD_RENDER, WORLD_RESET, WORLD_SCORE, WORLD_SNAPSHOT_RESTORE,
                                         WORLD_SNAPSHOT_SAVE, WORLD_SQUEEZE, WORLD_SQUEEZES, WORLD_STATE)
from sculptbot.interfaces import cell
from sculptbot.interfaces.cloud import checked_cloud
from sculptbot.runtime import config_types
from sculptbot.runtime.service import Output, Queryable, Refused, Service

# How far a camera pose's rotation block may be from orthonormal: a pose written to a few decimals (a
# hand-edited camera config, services/camera/sim_backend.py) passes; at 1e-3 an axis is at most 0.05 %
# too long, about 0.2 mm at the default cameras' 0.45 m, under the rendered depth noise (README.md "Cameras").
ROTATION_TOLERANCE = 1e-3


def check_camera_pose(pose: np.ndarray) -> None:
    """Refused unless pose is a finite rigid transform: last row [0, 0, 0, 1] and a proper rotation block
    (a scaled, degenerate or mirrored one renders an empty frame, not an error)."""
    if not np.all(np.isfinite(pose)) or not np.allclose(pose[3], [0, 0, 0, 1]):
        raise Refused("pose_world_camera must be a finite rigid 4x4 transform (last row [0, 0, 0, 1])")
    rotation = pose[:3, :3]
    off_orthonormal = float(np.abs(rotation.T @ rotation - np.eye(3)).max())
    det = float(np.linalg.det(rotation))
    if off_orthonormal > ROTATION_TOLERANCE or det <= 0:
        raise Refused(f"pose_world_camera: rotation block is not orthonormal with det +1 (|R^T R - I| = "
                      f"{off_orthonormal:.3g}, det = {det:.3g}; needs |R^T R - I| <= {ROTATION_TOLERANCE:g}, det > 0)")


def check_squeeze_action(action: np.ndarray) -> None:
    """Refused unless the fingers would stand in the cell: x, y, z within the action ranges, the same ones the
    arm's default workspace limits and world/score hold to (sculptbot/interfaces/action.py). z between the
    range's low end and the stage top is allowed: the clay raises it to stage top + 1 mm, as the arm does
    (services/world/clay.py ClaySim.squeeze). rz is any yaw (wrapped); d is the hand's own limit."""
    from sculptbot.interfaces.action import ACTION_HIGH, ACTION_LOW, FIELDS, UNITS
    from sculptbot.interfaces.cell import OPEN_WIDTH
    if not np.all(np.isfinite(action)):
        raise Refused(f"squeeze needs a finite action [x, y, z, rz, d]; got {action.tolist()}")
    position_ranges = zip(FIELDS[:3], UNITS[:3], action[:3], ACTION_LOW[:3], ACTION_HIGH[:3])
    outside = [f"{name}={value:g} outside [{low:g}, {high:g}] {unit}"
               for name, unit, value, low, high in position_ranges if not low - 1e-9 <= value <= high + 1e-9]
    if outside:
        raise Refused("squeeze action outside the cell's action ranges (sculptbot/interfaces/action.py): "
                      + "; ".join(outside) + "; nothing squeezed")
    if not 0.0 <= action[4] <= OPEN_WIDTH:
        raise Refused(f"squeeze width d must be in [0, {OPEN_WIDTH:g}] m, got {action[4]}")

# A simulated grasp's time, generously: 2.3 s measured at the default fidelity, four times that on a loaded
# host (what a world/score query says it will be busy for, per grasp it simulates).
SIMULATED_GRASP_BOUND_S = 10.0


class WorldService(Service):
    kind = "world"
    replayable = False  # it simulates a robot in real time

    @dataclass
    class Config:
        fidelity: str = "default"  # "fast" for data collection (ClaySim fidelities)
        threads: int | None = None  # Taichi CPU threads (None: all cores)
        simulate_robot: bool = True  # False: clay and cameras only (squeeze via world/squeeze)
        robot_host: str = "127.0.0.2"  # libfranka's ports are fixed, so each world needs its own address
        realtime: float = 1.0  # robot simulation pace (1.0 = wall clock)
        max_score_actions: int = 64  # candidates per world/score query (each is a simulated grasp)
        max_snapshots: int = 16  # named clay states kept by "save" (1.7 MB each at the default fidelity)

        def __post_init__(self):
            from services.world.clay import FIDELITIES
            if self.fidelity not in FIDELITIES:
                raise ValueError(f"fidelity must be one of {sorted(FIDELITIES)}, got {self.fidelity!r}")
            ports = " and ".join(map(str, cell.LIBFRANKA_PORTS))
            problem = config_types.host_problem(self.robot_host, f"libfranka's ports are fixed: {ports}")
            if problem:   # the simulated robot serves here, and the arm's franky host names the same address
                raise ValueError(f"robot_host {self.robot_host!r}: {problem}")
            config_types.at_least(self, 1, "threads", "max_score_actions")
            config_types.at_least(self, 0, "max_snapshots")
            config_types.above(self, 0, "realtime")
            # Taichi's CPU threads: more than any machine's cores, as the model's (services/model/configs.py).
            config_types.at_most(self, 256, "threads")
            # realtime scales the pace (2.0: half speed): ten times slower stretches a grasp's motions tenfold,
            # towards the 120 s a grasp query waits in all (README.md, "The arm").
            config_types.at_most(self, 10.0, "realtime")
            # No ScoreRequest holds more (sculptbot/interfaces/model.py); 1000 snapshots are 1.7 GB of clay.
            config_types.at_most(self, 10_000, "max_score_actions")
            config_types.at_most(self, 1000, "max_snapshots")

    def __init__(self, config=None, name=None):
        super().__init__(config, name)
        self.queryables = {
            "render": Queryable(WORLD_RENDER, self.render),
            "ground_truth": Queryable(WORLD_GROUND_TRUTH, self.ground_truth),
            "score": Queryable(WORLD_SCORE, self.score),
            "reset": Queryable(WORLD_RESET, self.reset),
            "snapshot_save": Queryable(WORLD_SNAPSHOT_SAVE, self.snapshot_save),
            "snapshot_restore": Queryable(WORLD_SNAPSHOT_RESTORE, self.snapshot_restore),
            "calibration_place": Queryable(WORLD_CALIBRATION_PLACE, self.calibration_place),
            "calibration_remove": Queryable(WORLD_CALIBRATION_REMOVE, self.calibration_remove),
            "squeeze": Queryable(WORLD_SQUEEZE, self.squeeze),
        }
        self.outputs = {"squeezes": Output(WORLD_SQUEEZES), "state": Output(WORLD_STATE)}
        self.heartbeat_period_s = 1.0
        # The clay is touched by the event loop (queries) and by the robot's squeeze dispatcher thread.
        self._clay_lock = threading.Lock()
        self.clay = self.robot = None
        self._particles = None  # cached for renders; refreshed whenever the clay changes
        self._calibration_pose = None
        self._calibration_yaw = float("nan")  # NaN: no calibration object on the stage
        self._snapshots: dict[str, tuple[dict, int]] = {}  # name -> (clay state, grasp count)
        self._grasp_count = 0  # since the last reset
        self._ctx = None

    # ------------------------------------------------------------------------------------ lifecycle
    def start(self, ctx) -> None:
        from services.world.clay_process import ClayProcess
        self._ctx = ctx
        self.clay = ClayProcess(self.config.fidelity, threads=self.config.threads)
        self._refresh()
        if self.config.simulate_robot:
            from services.world.robot import SimRobot
            self.robot = SimRobot(host=self.config.robot_host, realtime=self.config.realtime,
                                  on_squeeze=self._on_squeeze, hold_gripper=True)
            address = self.robot.start()
            self.log.info("simulated FR3 at %s (point the arm service's host here)", address)

    def _checkpoint(self) -> None:
        """Publish the live state (retained: the custodian keeps it for a restarted world)."""
        with self._clay_lock:
            state = self.clay.get_state()
            yaw = self._calibration_yaw
        self._ctx.publish("state", ClayState(fidelity=self.config.fidelity, x=state["x"], v=state["v"],
                                             C=state["C"], b=state["b"], sim_grasps=int(state["grasps"]),
                                             grasps=self._grasp_count, calibration_yaw_deg=yaw))

    def restore(self, ctx, output, state: ClayState | None) -> None:
        """Carry on with the clay (and calibration object) of the world before the restart; None: a fresh
        start, the start cylinder is the state."""
        from services.world import scene
        if state is None:
            self._checkpoint()
            return
        if state.fidelity != self.config.fidelity:
            self.log.error("not restoring the clay: it was simulated at fidelity %r, this world runs %r",
                           state.fidelity, self.config.fidelity)
            self._checkpoint()
            return
        bad = [name for name in ("x", "v", "C", "b") if not np.isfinite(getattr(state, name)).all()]
        if bad:   # the runner reports it and starts fresh (sculptbot/runtime/service.py Runner.start)
            raise ValueError(f"the kept clay state has NaN or inf in {', '.join(bad)}")
        with self._clay_lock:
            self.clay.set_state({"x": state.x, "v": state.v, "C": state.C, "b": state.b,
                                 "grasps": np.array(state.sim_grasps, np.int64)})
            self._grasp_count = state.grasps
            self._refresh()
            yaw = state.calibration_yaw_deg
            self._calibration_yaw = yaw
            self._calibration_pose = None if np.isnan(yaw) else scene.calibration_object_pose(yaw)
        self.log.warning("restored the clay after %d grasps%s", state.grasps,
                         "" if np.isnan(yaw) else f", calibration object on the stage (yaw {yaw} deg)")
        self._checkpoint()

    def stop(self, ctx) -> None:
        if self.robot is not None:
            self.robot.stop()
        if self.clay is not None:
            self.clay.close()

    def health(self):
        details = {"grasps": self._grasps(), "particles": int(self.clay.n) if self.clay else 0}
        if self.robot is not None:
            details["robot"] = self.robot.address
            if not self.robot.running or self.robot.error:
                return "degraded", {**details, "robot_error": self.robot.error or "robot simulation stopped"}
        return "running", details

    # ------------------------------------------------------------------------------------ clay
    def _grasps(self) -> int:
        return self._grasp_count

    def _refresh(self) -> None:
        self._particles = self.clay.particles()

    def _squeeze(self, action: np.ndarray, now_ns: int) -> dict:
        t0 = time.perf_counter()
        with self._clay_lock:
            summary = self.clay.grasp(action)
            self._grasp_count += 1
            self._refresh()
        if not summary["finite"]:
            raise RuntimeError(f"the clay simulation went unstable on {action.tolist()}")
        e = summary["executed"]
        executed = np.array([e["x"], e["y"], e["z"], e["rz"], e["d"]])
        self._ctx.publish("squeezes", GraspResult(requested=np.asarray(action, float), executed=executed,
                                                  timings_s={"mpm": time.perf_counter() - t0}, ok=True))
        self._checkpoint()
        return summary

    def _on_squeeze(self, event) -> None:
        """Robot dispatcher thread: the fingers are closed and at rest. The squeeze runs on the event loop
        (Taichi runs kernels on the thread that initialised it), then the gripper may reply."""
        def squeeze(ctx):
            try:
                if self._calibration_pose is not None:
                    # The clay is off the stage (see render): the fingers closed on the calibration object.
                    self.log.error("grasp %s with the calibration object on the stage: the clay was not "
                                   "squeezed (remove the object first: world/calibration_object/remove)",
                                   np.round(event.executed, 4).tolist())
                    return
                ctx.busy(SIMULATED_GRASP_BOUND_S)
                self._squeeze(event.executed, ctx.now_ns)
            except Exception as exc:  # reported in the heartbeat; the gripper is released either way
                self.log.exception("squeeze failed")
                self.robot.error = f"squeeze failed: {exc}"
            finally:
                event.release()
        self._ctx.post(squeeze)

    # ------------------------------------------------------------------------------------ queries
    def ground_truth(self, ctx, request: GroundTruthRequest) -> GroundTruth:
        # The sample is drawn without replacement (services/world/clay.py surface_points).
        if request.surface_points > self.clay.n:
            raise Refused(f"surface_points {request.surface_points} is more than the clay's {self.clay.n} particles")
        with self._clay_lock:
            surface = self.clay.surface_points(request.surface_points, seed=request.seed)
            particles = self._particles
        return GroundTruth(particles=particles, surface=surface.astype(np.float32), grasps=self._grasps())

    def score(self, ctx, req: ScoreRequest) -> ScoreReply:
        from sculptbot.interfaces.action import ACTION_HIGH, ACTION_LOW, out_of_range
        actions = np.asarray(req.actions, np.float64)
        target = np.asarray(req.target, np.float64)
        if actions.ndim != 2 or actions.shape[1] != 5 or not 1 <= len(actions) <= self.config.max_score_actions:
            raise Refused(f"actions must be (B, 5) with 1 <= B <= {self.config.max_score_actions}, "
                          f"got {actions.shape}")
        if not np.isfinite(actions).all() or not np.isfinite(target).all():
            raise Refused("actions and target must be finite")
        prefix = np.empty((0, 5)) if req.prefix is None else np.asarray(req.prefix, np.float64)
        if prefix.ndim != 2 or prefix.shape[1] != 5 or not np.isfinite(prefix).all() or (
                req.prefix is not None and not len(prefix)):
            raise Refused(f"prefix must be finite (K, 5) grasps, K >= 1 (None: no prefix), got shape {prefix.shape}")
        for what, a in (("actions", actions), ("prefix", prefix)):
            outside = np.flatnonzero(((a < ACTION_LOW - 1e-9) | (a > ACTION_HIGH + 1e-9)).any(axis=1))
            if len(outside):
                first = int(outside[0])
                raise Refused(f"{what} outside the ranges [{ACTION_LOW.tolist()}, {ACTION_HIGH.tolist()}]: "
                              f"{len(outside)}, first at index {first}: {'; '.join(out_of_range(a[first]))}")
        target = checked_cloud(target, "target", min_points=1)   # (N, 3), in the cell, more than a point
        ctx.busy(SIMULATED_GRASP_BOUND_S * (len(prefix) + len(actions)))   # minutes for 64: not a hang
        with self._clay_lock:
            outcomes = self.clay.try_actions(actions, 2048, 0, prefix=prefix)
            current = self.clay.surface_points(2048, seed=0)
        # An outcome the simulation could not compute (NaN points) is the worst candidate, not a failed query.
        # The simulator has no error to average, so ScoreRequest.views changes nothing here; z_weight does.
        zw = float(req.z_weight)
        cd = np.array([chamfer_scaled(c, target, zw) if np.isfinite(c).all() else np.inf for c in outcomes])
        best = int(np.argmin(cd))
        return ScoreReply(cd=cd, best=best, best_cd=float(cd[best]), current_cd=chamfer_scaled(current, target, zw),
                          points=2048, clouds=outcomes if req.clouds else None, variant="chamfer_l2 (pytorch3d: squared, mean each way, summed); "
                          "simulated outcome's surface sample" + ("" if zw == 1.0 else f"; height x {zw:g}"))

    def render(self, ctx, request: RenderRequest) -> CameraFrame:
        from services.world import render, scene
        K = request.intrinsics
        if not (0 < K.width <= 4096 and 0 < K.height <= 4096):
            raise Refused(f"image size {K.width}x{K.height} out of range")
        if not np.all(np.isfinite([K.fx, K.fy, K.cx, K.cy])) or K.fx <= 0 or K.fy <= 0:
            raise Refused(f"intrinsics must be finite with positive focal lengths, got {K}")
        check_camera_pose(request.pose_world_camera)
        with self._clay_lock:
            # The clay is taken off the stage while the calibration object stands on it.
            clay = None if self._calibration_pose is not None else self._particles
            state = scene.SceneState(particles=clay, particle_radius=self.clay.spacing / 2,
                                     calibration_pose=self._calibration_pose)
        return render.frame_for(state, request, capture_ns=ctx.now_ns)

    # ------------------------------------------------------------------------------------ commands
    def reset(self, ctx, request: WorldReset) -> WorldReply:
        ctx.busy(SIMULATED_GRASP_BOUND_S)
        with self._clay_lock:
            self.clay.reset()
            self._grasp_count = 0
            self._refresh()
        self._checkpoint()
        return WorldReply(ok=True, detail="clay reset to the start cylinder", grasps=0)

    def snapshot_save(self, ctx, request: SnapshotSave) -> WorldReply:
        name = request.name
        if name not in self._snapshots and len(self._snapshots) >= self.config.max_snapshots:
            raise Refused(f"{len(self._snapshots)} snapshots kept, the limit (max_snapshots): restore or "
                          f"overwrite one of {sorted(self._snapshots)}; nothing saved")
        with self._clay_lock:
            self._snapshots[name] = (self.clay.get_state(), self._grasp_count)
        return WorldReply(ok=True, detail=f"saved {name!r}", grasps=self._grasps())

    def snapshot_restore(self, ctx, request: SnapshotRestore) -> WorldReply:
        snap = self._snapshots.get(request.name)
        if snap is None:
            raise Refused(f"no snapshot named {request.name!r} (saved: {sorted(self._snapshots)})")
        with self._clay_lock:
            self.clay.set_state(snap[0])
            self._grasp_count = snap[1]
            self._refresh()
        self._checkpoint()
        return WorldReply(ok=True, detail=f"restored {request.name!r}", grasps=self._grasps())

    def calibration_place(self, ctx, request: CalibrationObjectPlace) -> WorldReply:
        from services.world import scene
        yaw = float(request.yaw_deg)
        self._calibration_pose = scene.calibration_object_pose(yaw)
        self._calibration_yaw = yaw
        self._checkpoint()
        return WorldReply(ok=True, detail=f"calibration object on the stage, yaw {yaw} deg", grasps=self._grasps())

    def calibration_remove(self, ctx, request: CalibrationObjectRemove) -> WorldReply:
        self._calibration_pose = None
        self._calibration_yaw = float("nan")
        self._checkpoint()
        return WorldReply(ok=True, detail="calibration object removed", grasps=self._grasps())

    def squeeze(self, ctx, request: SqueezeRequest) -> WorldReply:
        action = np.asarray(request.action, dtype=float)
        check_squeeze_action(action)
        if self._calibration_pose is not None:
            raise Refused("the calibration object is on the stage and the clay off it: remove the object "
                          "first (world/calibration_object/remove; `sculptbot calibrate` removes it when done)")
        ctx.busy(SIMULATED_GRASP_BOUND_S)
        summary = self._squeeze(action, ctx.now_ns)
        return WorldReply(ok=True, detail=f"squeezed in {summary['substeps']} substeps", grasps=self._grasps())
