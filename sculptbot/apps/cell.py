"""A client for a running cell: what command-line tools (demo, calibrate, collect) do over the bus.

    with Cell(bus_cfg) as cell:
        cell.wait_for(["world", "arm", "cam0"])
        frames = cell.capture()                  # one synchronous capture round from every camera
        cloud, frames = cell.observe()           # a round and the 2048-point clay cloud fusion made of it
        result = cell.grasp([0.6, 0, 0.2, 30, 0.015])
        plan = cell.plan(cloud.points, target, step=0)   # the planner service's next grasp
"""
from __future__ import annotations

import logging
import queue
import signal
import subprocess
import sys
import threading
import time
from typing import Callable

import numpy as np

from sculptbot.runtime.bus import HEARTBEAT, Bus, BusConfig, QueryError
from sculptbot.runtime.session import describe
from sculptbot.runtime.launch import popen_dying_with_parent
from sculptbot.runtime.ports import Endpoint
from sculptbot.interfaces import (CameraFrame, GraspRequest, GraspResult, GroundTruth, GroundTruthRequest, Heartbeat,
                                  PlannerChoice, PlanReply, PlanRequest, PointCloud, Tick, WorldReply, WorldReset)
from sculptbot.interfaces.planner import choice_id_of
from sculptbot.interfaces.topics import (ARM_GRASP, CAMERA_TRIGGER, CLAY_CLOUD, PLANNER_PLAN, PLANNER_STATE,
                                         PLANNER_USE, WORLD_GROUND_TRUTH, WORLD_RESET, WORLD_STATE, camera_frames)

ABSENT_CAMERA_S = 2.0   # a camera with no live instance when its round began has this long to appear


LAUNCHED_ROUTER_S = 30.0   # a launched cell's router not reached after this: said
RIDE_OUT_S = 180.0  # how long observe, plan and named grasps wait for a restarting service
RETRY_FIRST_S, RETRY_MAX_S = 0.5, 8.0
RETRY_KINDS = {"timeout", "missing", "busy", "running", "unavailable"}  # QueryError kinds worth asking again

log = logging.getLogger("sculptbot.cell")


class ObservationError(RuntimeError):
    """Fusion answered a capture round with an error (a camera missing, say): a new round may succeed."""
    kind = "unavailable"


class Cell:
    def __init__(self, cfg: BusConfig, cameras: tuple[str, ...] = ("cam0", "cam1", "cam2", "cam3"),
                 ride_out_s: float = RIDE_OUT_S):
        self.bus = Bus(cfg)
        try:
            self._declare(cameras, ride_out_s)
        except BaseException:   # Ctrl-C or SIGTERM mid-way: an open zenoh session would hold the exit for ever
            self.bus.close()
            raise

    def _declare(self, cameras, ride_out_s: float) -> None:
        self.ride_out_s = ride_out_s
        # The `sculptbot up` this tool started for the cell, if it did (launched()): once it has exited, no
        # wait for a service, and no retry, can be answered by the cell it launched.
        self.supervisor: subprocess.Popen | None = None
        self.cameras = tuple(cameras)
        self._frames: dict[tuple[str, int], CameraFrame] = {}
        self._cv = threading.Condition()
        for cam in self.cameras:
            self.bus.subscribe(camera_frames(cam), self._on_frame)
        self._clouds: dict[int, PointCloud] = {}
        self.bus.subscribe(CLAY_CLOUD, self._on_cloud)
        # camera -> (instance, frames it has lost, why, the latest lost frame's number): a camera that lost this
        # round's frame (the world not rendering, being restarted) publishes none for it, and the round would
        # wait out its whole timeout (60 s in observe, twice in a row after a world restart) for a frame that
        # cannot come. Its number tells this round's loss from an earlier round's said late (heartbeats are 1 s
        # apart); a camera that does not say it is waited for as before.
        self._camera_losses: dict[str, tuple[str, int, str, int | None]] = {}
        self.bus.subscribe(f"{HEARTBEAT}/**", self._on_beat, Heartbeat)
        self._trigger = self.bus.publisher(CAMERA_TRIGGER)
        self._round = int(time.time())  # capture rounds are unique across runs of the tool
        self.points = 512   # the CD resolution plan() asks of the model (PlanRequest.points)
        # A service restarted while the custodian was down too comes back without its state. Watched here so
        # that it is said, and the planner's choice put back (state_lost; plan()).
        self._choices: dict[str, PlannerChoice] = {}   # planner instance -> the last choice it published
        self._choice_source: str | None = None         # the instance that published the latest choice
        self._lost_choice: PlannerChoice | None = None  # a new instance began with other than the last one had
        self._clay: tuple[str, int] | None = None      # (world instance, its grasp count) last published
        self.bus.subscribe(PLANNER_STATE, self._on_choice, history=True)
        self.bus.subscribe(WORLD_STATE, self._on_clay, history=True)
        self.state_lost: list[str] = []                # what was said, for the episode's log

    def _on_choice(self, choice: PlannerChoice) -> None:
        """A new instance's first choice (restored, or its configured default) unlike the previous
        instance's last one: its kept choice was lost. Later choices of an instance are `planner use`s."""
        with self._cv:
            source, previous = choice.header.source, self._choices.get(self._choice_source)
            if source not in self._choices and previous is not None and (
                    choice.planner, choice.options) != (previous.planner, previous.options):
                self._lost_choice = previous
            self._choices[source] = choice
            self._choice_source = source

    def _on_clay(self, state) -> None:
        with self._cv:
            before, self._clay = self._clay, (state.header.source, int(state.grasps))
        if before is not None and before[0] != state.header.source and state.grasps == 0 and before[1] > 0:
            self._lost(f"the simulated world restarted without its clay (the custodian did not give it back: "
                       f"restarted too?): {before[1]} grasps of squeezed clay are gone and the clay is the start "
                       "cylinder again")

    def _lost(self, text: str) -> None:
        log.warning("%s", text)
        self.state_lost.append(text)

    def _on_frame(self, frame: CameraFrame) -> None:
        with self._cv:
            self._frames[(frame.camera, frame.frame)] = frame
            self._cv.notify_all()

    def _on_beat(self, hb: Heartbeat) -> None:
        if hb.kind != "camera" or hb.service not in self.cameras:
            return
        details = hb.details or {}
        try:   # services/camera/service.py health(): reads that gave no frame, triggers dropped as too late
            lost = int(details.get("missed", 0)) + int(details.get("dropped_triggers", 0))
            frame = details.get("lost_frame")
            frame = None if frame is None else int(frame)
        except (TypeError, ValueError):
            return
        with self._cv:
            # No notify: a waiting round looks each second anyway, and each look asks for the cameras' tokens.
            self._camera_losses[hb.service] = (hb.instance, lost, str(details.get("error") or ""), frame)

    def _lost_frames(self, before: dict, cameras: list[str], rnd: int) -> dict[str, str]:
        """Of `cameras`, those whose instance has lost round `rnd`'s frame since `before` (under self._cv):
        camera -> why."""
        out = {}
        for cam in cameras:
            now, then = self._camera_losses.get(cam), before.get(cam)
            if (now is not None and then is not None and now[0] == then[0] and now[1] > then[1]
                    and now[3] == rnd):
                out[cam] = now[2] or "its heartbeat counts a frame lost"
        return out

    def _on_cloud(self, cloud: PointCloud) -> None:
        rounds = set((cloud.source_frames or {}).values())
        with self._cv:
            for r in rounds:
                self._clouds[r] = cloud
            self._cv.notify_all()

    def wait_for(self, services: list[str], timeout: float = 120.0, notice=None, notice_after: float = 5.0,
                 started: dict[str, subprocess.Popen] | None = None) -> None:
        """Block until every named service holds a liveliness token; raise with the missing ones.
        notice(missing) is called once if they are not all up after notice_after seconds (what a person
        waiting should know). started: {service: the process this tool started for it}; one that has exited
        ends the wait at once (its own error is already on stderr), rather than after the timeout."""
        start = time.monotonic()
        deadline = start + timeout
        missing = set(services)
        unreached_said = False
        while time.monotonic() < deadline:
            self.check_supervisor()
            missing = set(services) - {s for s, _ in self.bus.live_services()}
            if not missing:
                return
            gone = {name: proc.poll() for name, proc in (started or {}).items() if name in missing}
            gone = {name: rc for name, rc in gone.items() if rc is not None}
            if gone:
                raise RuntimeError(", ".join(f"the {name} this command started exited (status {rc}) before coming "
                                             f"up: its error is above" for name, rc in sorted(gone.items())))
            if notice is not None and time.monotonic() - start > notice_after:
                notice(sorted(missing))
                notice = None
            # A cell this tool launched starts its router now: this session, opened before it, reaches it at its
            # next retry, which zenoh spaces out; not reaching it is news only later.
            unreached_after = LAUNCHED_ROUTER_S if self.supervisor is not None else notice_after
            if not unreached_said and time.monotonic() - start > unreached_after and not self.bus.reached():
                unreached_said = True   # the services may be up elsewhere: this session reaches nothing at all
                log.warning("this session has reached no router or peer [%s]: is the cell's router up, and is "
                            "--connect right?", describe(self.bus.cfg))
            time.sleep(0.5)
        raise TimeoutError(f"services not up after {timeout:.0f} s: {sorted(missing)}")

    def capture(self, timeout: float = 30.0) -> dict[str, CameraFrame]:
        """Trigger one capture round; return {camera: frame} for that round (raises if a camera is silent)."""
        self._round += 1
        rnd = self._round
        instances = self._camera_instances()
        with self._cv:
            losses = dict(self._camera_losses)
        self._trigger.put(Tick(count=rnd, value=0.0))
        deadline = time.monotonic() + timeout
        with self._cv:
            while True:
                got = {c: self._frames[(c, rnd)] for c in self.cameras if (c, rnd) in self._frames}
                if len(got) == len(self.cameras):
                    return got
                left = deadline - time.monotonic()
                missing = sorted(set(self.cameras) - set(got))
                if left <= 0:
                    raise TimeoutError(f"capture round {rnd}: no frame from {missing}")
                self._cv.wait(min(left, 1.0))
                # A camera that went away, or came back as a new instance, will not answer this round: say so
                # now rather than at the timeout (the caller starts a new round).
                now = self._camera_instances()
                gone = [c for c in missing if now[c] != instances[c]]
                if gone:
                    raise TimeoutError(f"capture round {rnd}: {gone} restarted or went away during the round")
                lost = self._lost_frames(losses, missing, rnd)
                if lost:
                    whys = sorted(set(lost.values()))   # one reason, once (four cameras, one world restarting)
                    why = whys[0] if len(whys) == 1 else "; ".join(f"{c}: {w}" for c, w in sorted(lost.items()))
                    raise TimeoutError(f"capture round {rnd}: {sorted(lost)} lost their frame ({why})")
                absent = [c for c in missing if not instances[c] and not now[c]]
                if absent and timeout - left > ABSENT_CAMERA_S:
                    raise TimeoutError(f"capture round {rnd}: {absent} not running (no live camera service of "
                                       f"that name on robot {self.bus.cfg.robot!r}; `sculptbot status` lists what "
                                       f"runs): a round needs all of {list(self.cameras)}")

    def _camera_instances(self) -> dict[str, frozenset]:
        return {c: self._instances_of(c) for c in self.cameras}

    def _instances_of(self, service: str) -> frozenset:
        """The live instances of a service (liveliness tokens): a change means it restarted or went away."""
        return frozenset(i for s, i in self.bus.live_services(timeout=0.5) if s == service)

    def observe(self, timeout: float = 60.0) -> tuple[PointCloud, dict[str, CameraFrame]]:
        """One capture round and the clay cloud fusion made of it, retried (a new round) while a camera, fusion
        or the world is missing or restarting, for up to ride_out_s. Raises if fusion reports an error."""
        return self._ride_out("observe", lambda: self._observe_once(timeout))

    def _observe_once(self, timeout: float) -> tuple[PointCloud, dict[str, CameraFrame]]:
        fusion = self._instances_of("fusion")
        frames = self.capture(timeout)
        rnd = self._round
        deadline = time.monotonic() + timeout
        with self._cv:
            while rnd not in self._clouds:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"no clay cloud from fusion for capture round {rnd} (is fusion running?)")
                self._cv.wait(min(left, 1.0))
                if rnd not in self._clouds and self._instances_of("fusion") != fusion:
                    raise TimeoutError(f"fusion restarted or went away during capture round {rnd}")
            cloud = self._clouds.pop(rnd)
        if cloud.status != "ok":
            raise ObservationError(f"fusion failed on round {rnd}: {cloud.status}")
        return cloud, frames

    def grasp(self, action, timeout: float = 120.0, grasp_id: str = "") -> GraspResult:
        """With a grasp_id the request may be sent again safely (the arm runs a named grasp once), so it
        rides out an arm that is restarting or reconnecting to its robot."""
        request = GraspRequest(action=np.asarray(action, dtype=np.float64), grasp_id=grasp_id)
        ask = lambda: self.bus.query(ARM_GRASP, request, timeout=timeout)  # noqa: E731
        return self._ride_out(ARM_GRASP.topic, ask) if grasp_id else ask()

    def plan(self, state, target, step: int, seed: int = 0, timeout: float = 600.0, then=None) -> PlanReply:
        """One MPC step from the planner service (rides out a planner or model restart); then: the previous
        plan's PlanReply.then."""
        request = PlanRequest(state=np.asarray(state, np.float32), target=np.asarray(target, np.float32), step=step,
                              seed=seed, points=self.points, then=then)
        ask = lambda: self._ride_out(PLANNER_PLAN.topic, lambda: self.bus.query(PLANNER_PLAN, request, timeout=timeout))
        reply = ask()
        with self._cv:
            lost, self._lost_choice = self._lost_choice, None
        if lost is not None:
            self._lost(f"the planner restarted as {reply.planner!r}, not {lost.planner!r} (its kept choice was "
                       f"lost: the custodian restarted too?); switching it back and planning again")
            self.use_planner(lost.planner, lost.options)
            reply = ask()
        return reply

    def launch(self, start: Callable[[], subprocess.Popen]) -> subprocess.Popen:
        """Start the cell (start(): its `sculptbot up` process) and watch it from now on. Refused first if
        services already live on this robot namespace: the tool would drive those, whatever `up` then said
        (its router's port taken, say)."""
        others = sorted({s for s, _ in self.bus.live_services_heard()} - {"recorder"})
        if others:
            raise RuntimeError(f"robot namespace {self.bus.cfg.robot!r} already has live services ({', '.join(others)}): "
                               "a cell launched on it would share it with them, and this command would drive "
                               "whichever answered; stop them, or leave out --launch to use that cell")
        self.supervisor = start()
        return self.supervisor

    def check_supervisor(self) -> None:
        """Raise once the cell this tool launched has exited: nothing it ran can answer any more."""
        rc = self.supervisor.poll() if self.supervisor is not None else None
        if rc is not None:
            raise RuntimeError(f"the cell this command launched (`sculptbot up`) exited (status {rc}): its error is "
                               "above")

    def _ride_out(self, what: str, call):
        """call(), retried with backoff while a service it needs is missing, restarting or busy, for up to
        ride_out_s. Refusals of the request itself (bad_request, failed) are raised at once."""
        t0, delay = time.monotonic(), RETRY_FIRST_S
        while True:
            try:
                return call()
            except (QueryError, ObservationError, TimeoutError) as exc:
                kind = getattr(exc, "kind", "timeout")
                self.check_supervisor()
                if kind not in RETRY_KINDS or time.monotonic() - t0 + delay > self.ride_out_s:
                    raise
                log.warning("%s: %s (%s); retrying in %.1f s", what, exc, kind, delay)
                time.sleep(delay)
                delay = min(2 * delay, RETRY_MAX_S)

    def use_planner(self, planner: str, options: dict | None = None, timeout: float = 30.0) -> PlannerChoice:
        """Switch the planner service and wait until its retained state ("planner/state") shows the choice;
        raises with the planner's reason as soon as its heartbeat says it refused one of these messages (an
        unknown planner, a bad option)."""
        expect = _as_resolved(planner, options)
        sent: set[str] = set()
        refusals: queue.SimpleQueue = queue.SimpleQueue()

        def on_beat(hb: Heartbeat) -> None:
            details = hb.details or {}
            if hb.kind != "planner":
                return
            if details.get("refused_id"):
                refusals.put((details["refused_id"], details.get("rejected", "")))
            recent = details.get("refused")   # the last few refused (services/planner/service.py), by id
            if isinstance(recent, dict):
                for choice_id, why in recent.items():
                    refusals.put((choice_id, why))

        pub = self.bus.publisher(PLANNER_USE)
        beats = self.bus.subscribe(f"{HEARTBEAT}/**", on_beat, Heartbeat)
        try:
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                # again each second: a put can be lost
                sent.add(choice_id_of(pub.put(PlannerChoice(planner=planner, options=options))))
                end = min(deadline, time.monotonic() + 1.0)
                while time.monotonic() < end:
                    now = self._latest_choice()   # planner/state, as _on_choice keeps it
                    if now is not None and now.planner == planner and all(
                            now.options.get(k) == v for k, v in expect.items()):
                        return now
                    while not refusals.empty():
                        refused, why = refusals.get()
                        if refused in sent:
                            raise RuntimeError(f"the planner refused {planner!r}{f' {options}' if options else ''}: {why}")
                    time.sleep(0.05)
            now = self._latest_choice()
            raise RuntimeError(f"the planner did not switch to {planner!r} {options or ''} within {timeout:.0f} s "
                               f"(now: {now.planner if now else 'unknown'}; no planner heartbeat said why: is it "
                               f"live on robot {self.bus.cfg.robot!r}, or busy?)")
        finally:
            beats.undeclare()
            pub.close()

    def _latest_choice(self) -> PlannerChoice | None:
        with self._cv:
            return self._choices.get(self._choice_source)

    def heartbeats(self, wait_s: float = 1.5) -> list[Heartbeat]:
        """The heartbeats heard in wait_s (one per service instance, its latest)."""
        got: dict[str, Heartbeat] = {}
        sub = self.bus.subscribe(f"{HEARTBEAT}/**", lambda hb: got.__setitem__(hb.instance, hb), Heartbeat)
        time.sleep(wait_s)
        sub.undeclare()
        return list(got.values())

    def world(self, endpoint: Endpoint, request, timeout: float = 60.0) -> WorldReply:
        """A simulated-world command: `cell.world(WORLD_SNAPSHOT_SAVE, SnapshotSave(name="start"))`."""
        return self.bus.query(endpoint, request, timeout=timeout)

    def reset(self) -> None:
        """The simulated world's start cylinder (what an in-process cell's reset() does too)."""
        self.world(WORLD_RESET, WorldReset())

    def ground_truth(self, surface_points: int = 4096, seed: int = 0) -> GroundTruth:
        return self.bus.query(WORLD_GROUND_TRUTH, GroundTruthRequest(surface_points=surface_points, seed=seed),
                              timeout=30.0)

    def close(self) -> None:
        self.bus.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def spawn_sculptbot(*args: str) -> subprocess.Popen:
    """`sculptbot ARGS...` as a child in its own session: a Ctrl-C (or SIGTERM, sculptbot/apps/cli.py) reaches
    the tool, which then stops its children in order (recorder before the cell) with stop_process. Should the
    tool die without that (SIGKILL, a crash), the child gets SIGTERM (Linux's parent-death signal), which
    `up` and `record` take as a clean stop: a launched cell is never left running, burning CPU, with no one
    to stop it, whichever thread started it (launch.popen_dying_with_parent)."""
    return popen_dying_with_parent([sys.executable, "-m", "sculptbot", *args], start_new_session=True)


def stop_process(proc: subprocess.Popen, timeout: float = 30.0) -> None:
    """SIGINT (a clean stop: recorders finish their file, launchers stop their services), then SIGKILL."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


__all__ = ["Cell", "ObservationError", "QueryError", "spawn_sculptbot", "stop_process"]


def waiting_notice(command: str, robot: str, launched: bool):
    """A Cell.wait_for notice for a command's user: what it waits for, and, where the command did not start
    the cell itself, how to start one or point at one."""
    def notice(missing: list[str]) -> None:
        if launched:
            line = f"waiting for {', '.join(missing)} to come up (a cold start takes a minute or two)"
        else:
            line = (f"waiting for {', '.join(missing)} on robot {robot!r}, not up yet. Start a cell (`sculptbot up "
                    f"launch/sim.yaml`, or pass --launch launch/sim.yaml), or point --robot/--connect at one")
        print(f"{command}: {line}", flush=True)
    return notice


def _as_resolved(planner: str, options: dict | None) -> dict:
    """The given options as the planner service will hold them, each in its default's kind ("1e3" -> 1000),
    where this machine has that planner (a bad one raises here, naming it); else as given."""
    from services.planner.planners import installed_planners, load_planner
    if not options or planner not in installed_planners():
        return dict(options or {})
    resolved = load_planner(planner).resolve_options(options)
    return {k: resolved[k] for k in options}
