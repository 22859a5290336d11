"""A client for a running cell: what command-line tools (demo, calibrate, collect) do over the bus.

    with Cell(bus_cfg) as cell:
        cell.wait_for(["world", "arm", "cam0"])
        frames = cell.capture()                  # one synchronous capture round from every camera
        cloud, frames = cell.observe()           # a round and the 2048-point clay cloud fusion made of it
        result = cell.grasp([0.6, 0, 0.2, 30, 0.015])
        plan = cell.plan(cloud.points, target, step=0)   # the planner service's next grasp
"""
from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time

import numpy as np

from sculptbot.bus import Bus, BusConfig, QueryError
from sculptbot.schemas import (CameraFrame, GraspRequest, GraspResult, GroundTruth, GroundTruthRequest, PlanReply,
                               PlanRequest, PointCloud, Tick, WorldCommand, WorldReply)

TRIGGER_TOPIC = "camera/trigger"


class Cell:
    def __init__(self, cfg: BusConfig, cameras: tuple[str, ...] = ("cam0", "cam1", "cam2", "cam3")):
        self.bus = Bus(cfg)
        self.cameras = tuple(cameras)
        self._frames: dict[tuple[str, int], CameraFrame] = {}
        self._cv = threading.Condition()
        for cam in self.cameras:
            self.bus.subscribe(f"camera/{cam}/frames", self._on_frame, CameraFrame)
        self._clouds: dict[int, PointCloud] = {}
        self.bus.subscribe("fusion/clay_cloud", self._on_cloud, PointCloud)
        self._trigger = self.bus.publisher(TRIGGER_TOPIC, Tick)
        self._round = int(time.time())  # capture rounds are unique across runs of the tool

    def _on_frame(self, frame: CameraFrame) -> None:
        with self._cv:
            self._frames[(frame.camera, frame.frame)] = frame
            self._cv.notify_all()

    def _on_cloud(self, cloud: PointCloud) -> None:
        rounds = set((cloud.source_frames or {}).values())
        with self._cv:
            for r in rounds:
                self._clouds[r] = cloud
            self._cv.notify_all()

    def wait_for(self, services: list[str], timeout: float = 120.0) -> None:
        """Block until every named service holds a liveliness token; raise with the missing ones."""
        deadline = time.monotonic() + timeout
        missing = set(services)
        while time.monotonic() < deadline:
            missing = set(services) - {s for s, _ in self.bus.live_services()}
            if not missing:
                return
            time.sleep(0.5)
        raise TimeoutError(f"services not up after {timeout:.0f} s: {sorted(missing)}")

    def capture(self, timeout: float = 30.0) -> dict[str, CameraFrame]:
        """Trigger one capture round; return {camera: frame} for that round (raises if a camera is silent)."""
        self._round += 1
        rnd = self._round
        self._trigger.put(Tick(count=rnd, value=0.0))
        deadline = time.monotonic() + timeout
        with self._cv:
            while True:
                got = {c: self._frames[(c, rnd)] for c in self.cameras if (c, rnd) in self._frames}
                if len(got) == len(self.cameras):
                    return got
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"capture round {rnd}: no frame from {sorted(set(self.cameras) - set(got))}")
                self._cv.wait(left)

    def observe(self, timeout: float = 60.0) -> tuple[PointCloud, dict[str, CameraFrame]]:
        """One capture round and the clay cloud fusion made of it. Raises if fusion reports an error."""
        frames = self.capture(timeout)
        rnd = self._round
        deadline = time.monotonic() + timeout
        with self._cv:
            while rnd not in self._clouds:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"no clay cloud from fusion for capture round {rnd} (is fusion running?)")
                self._cv.wait(left)
            cloud = self._clouds.pop(rnd)
        if cloud.status != "ok":
            raise RuntimeError(f"fusion failed on round {rnd}: {cloud.status}")
        return cloud, frames

    def grasp(self, action, timeout: float = 120.0) -> GraspResult:
        return self.bus.query("arm/grasp", GraspRequest(action=np.asarray(action, dtype=np.float64)),
                              GraspResult, timeout=timeout)

    def plan(self, state, target, step: int, seed: int = 0, timeout: float = 600.0) -> PlanReply:
        """One MPC step from the planner service."""
        return self.bus.query("planner/plan", PlanRequest(state=np.asarray(state, np.float32),
                                                          target=np.asarray(target, np.float32), step=step, seed=seed),
                              PlanReply, timeout=timeout)

    def world(self, command: str, name: str = "", timeout: float = 60.0, **args) -> WorldReply:
        return self.bus.query("world/command", WorldCommand(command=command, name=name, args=args or None),
                              WorldReply, timeout=timeout)

    def reset(self) -> None:
        """The simulated world's start cylinder (what an in-process cell's reset() does too)."""
        self.world("reset")

    def ground_truth(self, surface_points: int = 4096, seed: int = 0) -> GroundTruth:
        return self.bus.query("world/ground_truth", GroundTruthRequest(surface_points=surface_points, seed=seed),
                              GroundTruth, timeout=30.0)

    def close(self) -> None:
        self.bus.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def spawn_sculptbot(*args: str) -> subprocess.Popen:
    """`sculptbot ARGS...` as a child in its own session: a Ctrl-C reaches the tool, which then stops its
    children in order (recorder before the cell) with stop_process."""
    return subprocess.Popen([sys.executable, "-m", "sculptbot", *args], start_new_session=True)


def stop_process(proc: subprocess.Popen, timeout: float = 30.0) -> None:
    """SIGINT (a clean stop: recorders finish their file, launchers stop their services), then SIGKILL."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


__all__ = ["Cell", "QueryError", "TRIGGER_TOPIC", "spawn_sculptbot", "stop_process"]
