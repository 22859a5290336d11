"""The camera service with the sim backend: frames rendered through "world/render", one per trigger round,
reproducible seeds, and a world that stops answering shows up in the heartbeat instead of a crash."""
from __future__ import annotations

import logging
import queue
import threading
import time

import numpy as np
import pytest

from sculptbot.interfaces import CameraFrame, ErrorReply, RenderRequest, Tick
from sculptbot.runtime.messages import Header, encode
from sculptbot.runtime.service import Harness
from services.camera.backend import CameraBackend
from services.camera.service import CameraService
from services.camera.sim_backend import frame_seed
from services.world import render, scene

_PARTICLES, _SPACING = scene.cylinder_particles(4000)
STATE = scene.SceneState(particles=_PARTICLES, particle_radius=_SPACING / 2)


class World:
    """Stands in for the world service's "world/render" queryable, rendering with the real renderer."""

    def __init__(self):
        self.requests: list[RenderRequest] = []
        self.down = False

    def __call__(self, request: RenderRequest):
        self.requests.append(request)
        if self.down:
            return ErrorReply(error="world is busy squeezing", kind="busy")
        return render.frame_for(STATE, request, capture_ns=123)


def camera(world=None, **config):
    service = CameraService.from_config_dict(config)
    return service, Harness(service, responders={"world/render": world} if world else {})


def test_a_trigger_captures_one_frame_numbered_by_the_round():
    world = World()
    service, h = camera(world, name="cam2", trigger=True)
    assert service.inputs["trigger"].topic == "camera/trigger"
    out = h.send("trigger", Tick(count=7, value=0.0), at_ns=5_000)
    assert [topic for topic, _ in out] == ["frames"]
    frame = out[0][1]
    assert isinstance(frame, CameraFrame)
    assert (frame.camera, frame.frame, frame.capture_ns) == ("cam2", 7, 5_000)
    assert service.outputs["frames"].topic == "camera/cam2/frames"
    cam = scene.default_camera("cam2")
    assert frame.intrinsics == cam.intrinsics
    req = world.requests[-1]
    assert np.allclose(req.pose_world_camera, cam.pose_world_camera)
    assert req.seed == frame_seed(0, "cam2", 7) and req.frame == 7
    color, depth = render.render(STATE, cam, seed=frame_seed(0, "cam2", 7))
    assert np.array_equal(frame.color, color) and np.array_equal(frame.depth_mm, depth)
    assert service.health() == ("running", {"frames": 1, "missed": 0, "backend": "sim"})


def test_seeds_differ_per_camera_and_round_and_repeat_across_runs():
    seeds = {(c, f): frame_seed(0, c, f) for c in ("cam0", "cam1") for f in range(3)}
    assert len(set(seeds.values())) == 6
    assert frame_seed(0, "cam1", 2) == seeds[("cam1", 2)]
    assert frame_seed(1, "cam1", 2) != seeds[("cam1", 2)]  # the config seed moves them all


def test_free_running_numbers_frames_and_uses_configured_geometry():
    world = World()
    pose = scene.look_at((0.6, -0.4, 0.5), scene.CLAY_CENTER)
    service, h = camera(world, name="side", fps=5.0, width=320, height=240, pose_world_camera=pose.tolist(),
                        intrinsics={"fx": 300.0, "fy": 300.0, "cx": 160.0, "cy": 120.0})
    assert service.tick_period_s == pytest.approx(0.2) and not service.inputs
    frames = [h.tick()[0][1] for _ in range(3)]
    assert [f.frame for f in frames] == [0, 1, 2]
    assert frames[0].color.shape == (240, 320, 3) and frames[0].depth_mm.shape == (240, 320)
    assert np.allclose(world.requests[0].pose_world_camera, pose)
    assert not np.array_equal(frames[0].depth_mm, frames[1].depth_mm)  # fresh noise every frame


def test_a_world_that_stops_answering_degrades_the_camera_and_recovery_clears_it():
    world = World()
    service, h = camera(world, name="cam0", trigger=True)
    assert h.send("trigger", Tick(count=1, value=0.0), at_ns=1_000_000_000)
    world.down = True
    assert h.send("trigger", Tick(count=2, value=0.0), at_ns=3_500_000_000) == []
    state, details = service.health()
    assert state == "degraded"
    assert details["camera"] == "no frames for 2.5 s" and "busy squeezing" in details["error"]
    assert h.runner.errors == 0  # a missing frame is not a handler crash
    world.down = False
    out = h.send("trigger", Tick(count=3, value=0.0), at_ns=4_000_000_000)
    assert out[0][1].frame == 3 and service.health()[0] == "running"


def test_free_running_tolerates_a_dropped_frame_but_not_a_stall():
    world = World()
    service, h = camera(world, fps=10.0, stale_after_s=2.0)
    h.tick(at_ns=1_000_000_000)
    world.down = True
    h.tick(at_ns=1_100_000_000)
    assert service.health()[0] == "running"
    h.tick(at_ns=3_200_000_000)
    assert service.health() == ("degraded", {"frames": 1, "missed": 2, "backend": "sim", "lost_frame": 1,
                                             "camera": "no frames for 2.2 s",
                                             "error": "world did not render: world is busy squeezing"})


def test_no_world_at_all_is_reported_not_raised():
    service, h = camera(None, trigger=True)
    assert h.send("trigger", Tick(count=1, value=0.0), at_ns=2_000_000_000) == []
    state, details = service.health()
    assert state == "degraded" and "world did not render" in details["error"]


def test_a_realsense_camera_that_is_not_connected_keeps_serving_degraded():
    service, h = camera(None, name="cam0", backend="realsense", serial="000000000000", trigger=True,
                        reopen_s=1.0)
    state, details = service.health()
    assert state == "degraded" and "not open" in details["camera"] and "000000000000" in details["camera"]
    assert h.send("trigger", Tick(count=1, value=0.0), at_ns=5_000_000_000) == []  # retried, still absent
    assert service.health()[0] == "degraded" and h.runner.errors == 0


class StalledWorld(World):
    """A world that stops (SIGSTOP): each render waits until it is let go, then renders the world as it is
    then; `answered` holds (frame, when) for each render given."""

    def __init__(self):
        super().__init__()
        self.go = threading.Event()
        self.answered: list[tuple[int, float]] = []

    def __call__(self, request: RenderRequest):
        self.go.wait(10.0)
        reply = super().__call__(request)
        self.answered.append((request.frame, time.monotonic()))
        return reply


def test_a_stalled_world_neither_holds_up_the_loop_nor_gets_old_rounds_captured_late():
    """Live (frames taken on the worker), 8 triggers 0.15 s apart into a stopped world, then it goes on: every
    trigger is handled at once (the loop, and so the heartbeat, go on), the heartbeat says "no frames", and
    no frame is published for a round asked more than timeout_s before its frame came."""
    world = StalledWorld()
    service = CameraService.from_config_dict({"name": "cam0", "trigger": True, "timeout_s": 0.5, "width": 160,
                                              "height": 120})
    service.background = True  # as under run_live
    h = Harness(service, responders={"world/render": world})
    sent = {}
    try:
        for k in range(1, 9):
            sent[k] = time.monotonic()
            h.send("trigger", Tick(count=k, value=0.0), at_ns=k * 150_000_000)
            assert time.monotonic() - sent[k] < 0.1, f"trigger {k} held up the loop"
            if k == 6:
                state, details = service.health()
                assert state == "degraded" and details["camera"].startswith("no frames for"), details
            time.sleep(0.15)
        world.go.set()
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not (service.frames and not service._busy and not service._pending):
            time.sleep(0.05)
    finally:
        service.stop(h.runner.ctx)
    published = [m.frame for _, m in h.outputs]
    assert published and published == sorted(published)
    assert min(published) >= 5  # rounds 1-4 were asked 0.6 s or more before the world went on: dropped
    answered = dict(world.answered)
    for k in published:  # every frame published came within timeout_s of its trigger
        assert answered[k] - sent[k] <= 0.5 + 0.1, (k, answered[k] - sent[k])
    state, details = service.health()
    assert state == "running" and details["dropped_triggers"] >= 4, details
    assert details["frames"] == len(published) and h.runner.errors == 0


def test_a_duplicate_or_older_trigger_is_ignored_and_a_new_publisher_may_count_anew(caplog):
    world = World()
    service, h = camera(world, name="cam0", trigger=True)
    with caplog.at_level(logging.WARNING):
        assert [m.frame for _, m in h.send("trigger", Tick(count=900, value=0.0))] == [900]
        assert h.send("trigger", Tick(count=900, value=0.0)) == []  # the same round again
        assert h.send("trigger", Tick(count=899, value=0.0)) == []  # an older one, after it
    assert service.health()[1]["ignored_triggers"] == 2 and len(world.requests) == 1
    assert len([r for r in caplog.records if "ignored" in r.getMessage()]) == 1  # said once, then counted
    restarted = Tick(count=1, value=0.0).with_header(Header("a-new-cell", 0, 10**9))
    assert [m.frame for _, m in h.send_raw("trigger", encode(restarted))] == [1]
    # the same publisher counting anew after a pause longer than timeout_s (local_cell's reset): taken
    again = Tick(count=1, value=0.0).with_header(Header("a-new-cell", 1, 61 * 10**9))
    assert [m.frame for _, m in h.send_raw("trigger", encode(again))] == [1]
    # a negative count is no round (fusion refuses it too): refused, counted, nothing rendered
    errors = h.runner.errors
    assert h.send("trigger", Tick(count=-5, value=0.0)) == [] and h.runner.errors == errors + 1
    assert "trigger count must be >= 0, got -5" in h.runner.last_error and len(world.requests) == 3


class FlakyDevice(CameraBackend):
    """A device that opens, then delivers nothing (unplugged); `raises`: its read() raises instead."""
    reopen_on_failure = True
    opens = 0
    raises = False

    def open(self):
        type(self).opens += 1
        from sculptbot.interfaces import cell
        self.intrinsics = cell.d415_intrinsics(self.stream.width, self.stream.height)

    def read(self, frame, now_ns):
        if self.raises:
            raise ValueError("colour format yuyv is not RGB/BGR")
        self.last_error = "no frameset with depth and colour together within 5.0 s"
        return None

    def close(self):
        pass


def flaky_camera(**config):
    service = CameraService.from_config_dict({"name": "cam0", "trigger": True, "reopen_s": 1.0, **config})
    service.backend_class = FlakyDevice  # in place of the sim backend it was configured with
    FlakyDevice.opens = 0
    return service, Harness(service)


def test_a_device_that_stops_delivering_is_closed_and_reopened():
    service, h = flaky_camera()  # reopen_after: 3
    assert FlakyDevice.opens == 1
    for k in range(1, 4):
        assert h.send("trigger", Tick(count=k, value=0.0), at_ns=k * 10**9) == []
    assert not service.opened  # three reads in a row without a frame: closed
    state, details = service.health()
    assert state == "degraded" and details["camera"] == "no frames for 3.0 s"
    assert "closed after 3 reads without a frame (no frameset" in details["error"]
    h.send("trigger", Tick(count=4, value=0.0), at_ns=4 * 10**9)
    assert FlakyDevice.opens == 2 and service.opened  # opened again at the next capture
    assert h.runner.errors == 0


def test_a_backend_whose_read_raises_is_a_lost_frame_not_a_traceback_per_tick(caplog):
    service, h = flaky_camera()
    service.backend.raises = True
    with caplog.at_level(logging.ERROR):
        for k in range(1, 4):
            assert h.send("trigger", Tick(count=k, value=0.0), at_ns=k * 10**9) == []
    state, details = service.health()
    assert state == "degraded" and "read() raised ValueError: colour format yuyv" in details["error"]
    assert h.runner.errors == 0 and len([r for r in caplog.records if "raised" in r.getMessage()]) == 1


def test_config_is_checked():
    with pytest.raises(ValueError, match=r"unknown camera backend 'kinect' \(installed in sculptbot.camera_backends: "
                                         r"\['realsense', 'sim'\]\)"):
        CameraService(CameraService.Config(backend="kinect"))
    # One flat config: the service's keys and the chosen backend's; a key neither has is named with both sets.
    with pytest.raises(ValueError, match=r"unknown config keys \['serial'\].*the 'sim' backend's: \['intrinsics'"):
        CameraService.from_config_dict({"backend": "sim", "serial": "123"})
    with pytest.raises(KeyError, match="cam9"):
        camera(World(), name="cam9")


def test_live_trigger_round_over_the_bus(router):
    """Camera process logic under run_live, a world stand-in serving "world/render", one trigger round."""
    from sculptbot.runtime.bus import Bus
    from sculptbot.runtime.live import run_live

    got: queue.Queue = queue.Queue()
    with Bus(router) as bus:
        bus.serve("world/render", lambda req: render.frame_for(STATE, req, capture_ns=1), RenderRequest)
        bus.subscribe("camera/cam1/frames", got.put, CameraFrame)
        service = CameraService(CameraService.Config(name="cam1", trigger=True), name="cam1")
        stop = threading.Event()
        thread = threading.Thread(target=run_live, args=(service, router, stop, False), daemon=True)
        thread.start()
        trigger = bus.publisher("camera/trigger", Tick)
        frame = None
        for _ in range(50):  # until the camera's subscription is up
            trigger.put(Tick(count=4, value=0.0))
            try:
                frame = got.get(timeout=0.2)
                break
            except queue.Empty:
                continue
        stop.set()
        thread.join(10)
    assert frame is not None and frame.camera == "cam1" and frame.frame == 4
    assert frame.depth_mm.shape == (480, 640) and (frame.depth_mm > 0).mean() > 0.8


def test_a_stalled_world_keeps_the_live_heartbeat_going_degraded(router):
    """Under run_live: while the world does not answer, the camera's heartbeat still comes every second and
    says "degraded: no frames for X s" (a camera held up in its handler went silent: STALE)."""
    from sculptbot.runtime.bus import Bus
    from sculptbot.runtime.schemas import Heartbeat
    from sculptbot.runtime.live import run_live

    go = threading.Event()
    go.set()
    frames: queue.Queue = queue.Queue()
    beats: list[tuple[float, Heartbeat]] = []

    def render_slowly(req):
        go.wait(6.0)
        return render.frame_for(STATE, req, capture_ns=1)
    with Bus(router) as world, Bus(router) as bus:
        world.serve("world/render", render_slowly, RenderRequest)
        bus.subscribe("camera/cam2/frames", frames.put, CameraFrame)
        bus.subscribe("_heartbeat/cam2/*", lambda hb: beats.append((time.monotonic(), hb)), Heartbeat)
        service = CameraService.from_config_dict({"name": "cam2", "trigger": True, "timeout_s": 2.5,
                                                  "width": 160, "height": 120}, name="cam2")
        stop = threading.Event()
        thread = threading.Thread(target=run_live, args=(service, router, stop, False), daemon=True)
        thread.start()
        trigger = bus.publisher("camera/trigger", Tick)
        count = 0
        try:
            for _ in range(50):  # until the camera's subscription is up
                count += 1
                trigger.put(Tick(count=count, value=0.0))
                try:
                    frames.get(timeout=0.2)
                    break
                except queue.Empty:
                    continue
            go.clear()  # the world stops
            t0 = time.monotonic()
            while time.monotonic() - t0 < 4.0:
                count += 1
                trigger.put(Tick(count=count, value=0.0))
                time.sleep(0.5)
            stalled = [(t, hb) for t, hb in beats if t > t0]
        finally:
            go.set()
            stop.set()
            thread.join(10)
    gaps = np.diff([t0] + [t for t, _ in stalled])
    assert len(stalled) >= 3 and gaps.max() < 1.6, gaps  # one a second, as ever
    last = stalled[-1][1]
    assert last.state == "degraded" and last.details["camera"].startswith("no frames for"), last.details


def test_the_camera_is_named_after_the_service_unless_configured():
    assert CameraService(name="cam3").outputs["frames"].topic == "camera/cam3/frames"
    assert CameraService(name="cam3").config_dict()["name"] == "cam3"  # recorded for replay
    svc = CameraService(CameraService.Config(name="cam1"))
    assert svc.name == "cam1" and svc.outputs["frames"].topic == "camera/cam1/frames"
    assert CameraService().config.name == "cam0"



def test_sim_camera_config_is_checked_before_it_starts():
    """What the sim camera used to take and fail on at start (KeyError, a reshape, a TypeError from
    CameraIntrinsics) is refused when the config is built, naming the key: `up --dry-run` sees it."""
    for values, match in (({"name": "cam9", "trigger": True}, "name 'cam9': the sim camera has no default pose"),
                          ({"pose_world_camera": [[1, 2], [3, 4]]}, "pose_world_camera must be .* 4 rows of 4"),
                          ({"pose_world_camera": np.diag([2.0, 2.0, 2.0, 1.0]).tolist()}, "not orthonormal"),
                          ({"pose_world_camera": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]},
                           r"last row must be \[0, 0, 0, 1\]"),
                          ({"pose_world_camera": [[1, 0, 0, "a"]] * 4}, "4 rows of 4 numbers"),
                          ({"intrinsics": {"fx": "a"}}, "intrinsics must be a mapping of exactly fx, fy, cx, cy"),
                          ({"intrinsics": {"fx": 1, "fy": 1, "cx": 0, "cy": "x"}}, "intrinsics cy must be a finite"),
                          ({"intrinsics": {"fx": 0, "fy": 1, "cx": 0, "cy": 0}}, r"intrinsics fx must be in \(0, 1e6\]"),
                          ({"seed": -1}, "seed must be in 0..4294967295"),
                          ({"width": 5000}, "width must be at most 4096"),
                          ({"name": "cam 0"}, "name 'cam 0': letters, digits")):
        with pytest.raises(ValueError, match=match):
            CameraService.check_config({"name": "cam0", **values})
    with pytest.raises(ValueError, match="name 'cam9'"):   # the service's name, when the config has none
        CameraService.from_config_dict({}, name="cam9")
    # Another camera with its own pose needs no default of its name.
    pose = scene.look_at((0.6, -0.4, 0.5), scene.CLAY_CENTER)
    CameraService.check_config({"name": "side", "pose_world_camera": pose.tolist()})


def test_realsense_config_is_checked_before_it_opens():
    with pytest.raises(ValueError, match="max_skew_s must be more than 0"):
        CameraService.check_config({"backend": "realsense", "max_skew_s": 0})
    with pytest.raises(ValueError, match="fps must be a whole number for a RealSense device"):
        CameraService.check_config({"backend": "realsense", "fps": 29.97})
    CameraService.check_config({"backend": "realsense", "fps": 29.97, "file": "played.db3"})   # a recording's own
    # The form only: the recording may be on the machine that runs the camera; `run` and `up` ask this one
    # (CameraService.Config.check_here; tests/test_config_checks.py).
    with pytest.raises(ValueError, match="^camera: config file played.db3: no such file"):
        CameraService.from_config_dict({"backend": "realsense", "fps": 29.97, "file": "played.db3"})


# A camera backend as another package would add one: one module (a class with its Config) and one entry point,
# no SculptBot module touched (DEVELOPERS.md "To add ... a camera or arm backend").
GREY_BACKEND = '''
from dataclasses import dataclass

import numpy as np

from sculptbot.interfaces import CameraFrame, cell
from services.camera.backend import CameraBackend


class GreyCamera(CameraBackend):
    @dataclass
    class Config:
        level: int = 128  # the grey of every pixel
        depth_mm: int = 450

    def open(self):
        self.intrinsics = cell.d415_intrinsics(self.stream.width, self.stream.height)

    def read(self, frame, now_ns):
        s = self.stream
        return CameraFrame(camera=s.name, frame=frame, capture_ns=now_ns, intrinsics=self.intrinsics,
                           color=np.full((s.height, s.width, 3), self.config.level, np.uint8),
                           depth_mm=np.full((s.height, s.width), self.config.depth_mm, np.uint16))

    def close(self):
        pass
'''


def test_a_backend_from_another_package_is_one_module_and_one_entry_point(tmp_path, monkeypatch):
    (tmp_path / "grey_camera.py").write_text(GREY_BACKEND)
    info = tmp_path / "grey_camera-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: grey-camera\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[sculptbot.camera_backends]\ngrey = grey_camera:GreyCamera\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    service = CameraService.from_config_dict({"name": "cam5", "backend": "grey", "level": 77, "width": 32,
                                              "height": 24, "trigger": True})
    assert service.config_dict()["level"] == 77  # flat again, as ServiceInfo records it for replay
    h = Harness(service)
    (topic, frame), = h.send("trigger", Tick(count=3, value=0.0), at_ns=9)
    assert topic == "frames" and (frame.camera, frame.frame, frame.color.shape) == ("cam5", 3, (24, 32, 3))
    assert (frame.color == 77).all() and (frame.depth_mm == 450).all()
    with pytest.raises(ValueError, match=r"unknown config keys \['serial'\].*the 'grey' backend's: \['depth_mm', 'level'\]"):
        CameraService.from_config_dict({"backend": "grey", "serial": "x"})
