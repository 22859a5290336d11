"""The camera service with the sim backend: frames rendered through "world/render", one per trigger round,
reproducible seeds, and a world that stops answering shows up in the heartbeat instead of a crash."""
from __future__ import annotations

import queue
import threading

import numpy as np
import pytest

from sculptbot.interfaces import CameraFrame, ErrorReply, RenderRequest, Tick
from sculptbot.runtime.service import Harness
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
    assert service.health() == ("degraded", {"frames": 1, "missed": 2, "backend": "sim",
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
    from sculptbot.runtime.service import run_live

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


def test_the_camera_is_named_after_the_service_unless_configured():
    assert CameraService(name="cam3").outputs["frames"].topic == "camera/cam3/frames"
    assert CameraService(name="cam3").config_dict()["name"] == "cam3"  # recorded for replay
    svc = CameraService(CameraService.Config(name="cam1"))
    assert svc.name == "cam1" and svc.outputs["frames"].topic == "camera/cam1/frames"
    assert CameraService().config.name == "cam0"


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
