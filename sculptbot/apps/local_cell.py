"""The simulated cell's services in one process, wired without a bus: for experiments and demonstrations.

    with LocalCell(weights={"random-data": "services/model/weights/dynamics_approx.pt"}) as cell:
        cell.reset()
        cloud, frames = cell.observe()          # four rendered cameras -> the fusion service's clay cloud
        cell.use_planner("geometric", model="random-data")
        plan = cell.plan(cloud.points, target, step=0, seed=0)
        result = cell.grasp(plan.action)

The same service classes as `sculptbot up launch/sim.yaml` (world, four sim cameras, fusion, model,
planner), each in a `Harness` (sculptbot/runtime/service.py) whose outgoing queries are answered by the others in
this process: the cameras' "world/render" by the world, the planner's "model/score" by the chosen model,
"world/score" (the oracle's scorer) by the world. Messages still go through the codec. What differs from
the running system: no arm. A grasp is the world's "squeeze" command with the requested action (the clay
still clamps z at stage top + 1 mm; the arm would execute x, y within 0.2 mm, rz within 0.11 deg, d within
0.02 mm and z 0.8-1.0 mm off, measured over data/random.npz), so an episode spends no time moving a
simulated arm in real time (measured: 10.2 s a random-shooting step over the bus, 7.2 s in process
beside three other jobs). Several model services may be loaded; `use_planner(..., model=KEY)` picks
which one scores. Not thread-safe: one episode at a time per cell.
"""
from __future__ import annotations

import numpy as np

from sculptbot.interfaces import (ErrorReply, GraspResult, GroundTruthRequest, PlannerChoice, PlanReply, PlanRequest,
                               SqueezeRequest, Tick, WorldReset)
from sculptbot.runtime.bus import RETAINED
from sculptbot.runtime.service import Harness
from sculptbot.interfaces.topics import MODEL_PREDICT, MODEL_SCORE, WORLD_RENDER, WORLD_SCORE

CAMERAS = ("cam0", "cam1", "cam2", "cam3")


def _harness(service, responders: dict | None = None) -> Harness:
    """A Harness whose start-up asks for a kept state (a retained output's) are answered "nothing kept": no
    custodian runs in this process, by design, and each cell starts fresh. Unanswered, the runtime logs
    that a state may have been lost ("no custodian answered for world/state"), once per cell, which is
    true of a restarted live service and only noise here."""
    fresh = {f"{RETAINED}/{out.topic}": (lambda req: ErrorReply(error="no custodian in a local cell", kind="none"))
             for out in service.outputs.values() if out.retained}
    return Harness(service, responders={**fresh, **(responders or {})})


class LocalCell:
    def __init__(self, weights: dict[str, str] | None = None, fidelity: str = "default", threads: int | None = None,
                 planner_seed: int = 0, max_grasps: int = 16, points: int = 512):
        from services.camera.service import CameraService
        from services.fusion.service import FusionService
        from services.model.service import ModelService
        from services.planner.service import PlannerService
        from services.world.service import WorldService
        self.world = _harness(WorldService(WorldService.Config(fidelity=fidelity, threads=threads,
                                                               simulate_robot=False)))
        render = {WORLD_RENDER.topic: lambda req: self.world.query("render", req)}
        self.cameras = [_harness(CameraService(CameraService.Config(name=c, trigger=True)), responders=render)
                        for c in CAMERAS]
        self.fusion = _harness(FusionService(FusionService.Config(cameras=list(CAMERAS))))
        # weights None: the shipped default model; {}: no model (only the oracle with keep 0 can plan then)
        self.models = {key: _harness(ModelService(ModelService.Config(weights=path)))
                       for key, path in (weights if weights is not None else {"default": ""}).items()}
        self.model_key = next(iter(self.models), None)
        responders = {WORLD_SCORE.topic: lambda req: self.world.query("score", req)}
        if self.models:
            responders[MODEL_SCORE.topic] = lambda req: self.models[self.model_key].query("score", req)
            responders[MODEL_PREDICT.topic] = lambda req: self.models[self.model_key].query("predict", req)
        self.planner = _harness(PlannerService(PlannerService.Config(seed=planner_seed, max_grasps=max_grasps)),
                                responders=responders)
        self._round = 0
        self.points = points   # the CD resolution the planner asks of the model (PlanRequest.points)

    # ------------------------------------------------------------------------------------------ the cell
    def reset(self) -> None:
        """The start cylinder, and capture rounds counted from 1 again, so an episode's camera noise (seeded
        by the round) is the same whatever this cell ran before. The cameras' clock jumps ahead a minute:
        fusion takes a lower round number with a newer capture time for a restarted count (a new session)."""
        self._ok(self.world.query("reset", WorldReset()), "world reset")
        self._round = 0
        for cam in self.cameras:
            cam.now_ns += 60 * 10**9

    def observe(self):
        """One capture round through the four camera services into fusion: (PointCloud, {camera: frame})."""
        self._round += 1
        frames, clouds = {}, []
        tick = Tick(count=self._round, value=0.0)
        self.fusion.send("trigger", tick)   # as the bus delivers camera/trigger to fusion too: a count back at 1 is
        for name, cam in zip(CAMERAS, self.cameras):   # a restart it expects, not a warning
            out = cam.send("trigger", tick)
            if not out:
                raise RuntimeError(f"camera {name} gave no frame: {cam.service.last_reason}")
            frames[name] = out[-1][1]
            clouds += [m for topic, m in self.fusion.send(f"frames/{name}", frames[name]) if topic == "clay_cloud"]
            cam.outputs.clear()  # a harness keeps what it published: 1.5 MB a frame over a long evaluation
        self.fusion.outputs.clear()
        if not clouds:
            raise RuntimeError(f"fusion made no cloud of capture round {self._round}")
        if clouds[-1].status != "ok":
            raise RuntimeError(f"fusion failed on round {self._round}: {clouds[-1].status}")
        return clouds[-1], frames

    def use_planner(self, planner: str, options: dict | None = None, model: str | None = None) -> None:
        if model is not None:
            if model not in self.models:
                raise KeyError(f"no model {model!r} loaded (loaded: {sorted(self.models)})")
            self.model_key = model
        self.planner.send("use", PlannerChoice(planner=planner, options=options))
        if self.planner.service.rejected:
            raise ValueError(self.planner.service.rejected)

    def plan(self, state, target, step: int, seed: int = 0, then=None) -> PlanReply:
        return self._ok(self.planner.query("plan", PlanRequest(state=np.asarray(state, np.float32),
                                                               target=np.asarray(target, np.float32),
                                                               step=step, seed=seed, points=self.points,
                                                               then=then)),
                        "planner/plan")

    def grasp(self, action, grasp_id: str = "") -> GraspResult:
        """grasp_id: accepted for the episode's sake; one process, nothing restarts, so nothing repeats."""
        before = len(self.world.outputs)
        self._ok(self.world.query("squeeze", SqueezeRequest(action=np.asarray(action, float))), "squeeze")
        results = [m for topic, m in self.world.outputs[before:] if topic == "squeezes"]
        self.world.outputs.clear()
        return results[-1]

    def ground_truth(self, surface_points: int = 2048, seed: int = 0):
        return self._ok(self.world.query("ground_truth", GroundTruthRequest(surface_points=surface_points,
                                                                            seed=seed)), "ground truth")

    @staticmethod
    def _ok(reply, what: str):
        if isinstance(reply, ErrorReply):
            raise RuntimeError(f"{what}: {reply.kind}: {reply.error}")
        return reply

    def close(self) -> None:
        for h in [self.world, self.fusion, self.planner, *self.cameras, *self.models.values()]:
            h.service.stop(h.runner.ctx)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
