"""Cameras and fusion against the faults a real cell meets: a camera whose frames cannot be used (not
aligned, intrinsics not of the image, a depth scale of 0), a RealSense asked for a mode it lacks, a camera
that sees nothing during calibration, a frame on one camera's topic naming another, and a round that leaves
fewer clay points than the cloud needs. Each is named where it happens, nothing wrong goes downstream, and
the next good frame or round is served."""
from __future__ import annotations

import dataclasses
import logging
import math
import queue
import threading

import numpy as np
import pytest

from sculptbot.interfaces import CameraFrame, PointCloud, RenderRequest, Tick, cell
from sculptbot.runtime.service import Harness
from services.camera.backend import CameraBackend
from services.camera.service import CameraService, frame_problem
from services.fusion import calibrate
from services.world import render, scene

S = 1_000_000_000
_PARTICLES, _SPACING = scene.cylinder_particles(4000)
STATE = scene.SceneState(particles=_PARTICLES, particle_radius=_SPACING / 2)


class FaultyWorld:
    """The world's "world/render", answering with the frame `change` makes of the true one (None: the true one)."""

    def __init__(self):
        self.change = None

    def __call__(self, request: RenderRequest):
        frame = render.frame_for(STATE, request, capture_ns=1)
        return frame if self.change is None else self.change(frame)


def wider_intrinsics(f):
    return dataclasses.replace(f, intrinsics=dataclasses.replace(f.intrinsics, width=2 * f.intrinsics.width))


def no_depth_scale(f):
    return dataclasses.replace(f, depth_scale_m=0.0)


# ------------------------------------------------------------------------------------------ camera

@pytest.mark.parametrize("change, reason", [
    (wider_intrinsics, "intrinsics are 320x120 but the image is 160x120"),
    (no_depth_scale, "depth scale 0.0 m is not in (0, 1]"),
])
def test_a_frame_the_camera_cannot_vouch_for_is_not_published_and_the_heartbeat_says_why(change, reason, caplog):
    """The world (or a device) hands the camera a frame a consumer cannot use: the camera published it and
    said "running" while fusion left it out of every round; now it is a lost frame, named once."""
    world = FaultyWorld()
    service = CameraService.from_config_dict({"name": "cam1", "trigger": True, "width": 160, "height": 120})
    h = Harness(service, responders={"world/render": world})
    assert [t for t, _ in h.send("trigger", Tick(count=1, value=0.0), at_ns=S)] == ["frames"]
    world.change = change
    caplog.set_level(logging.WARNING)
    for n in (2, 3):
        assert h.send("trigger", Tick(count=n, value=0.0), at_ns=n * S) == []
    state, details = service.health()
    assert state == "degraded" and reason in details["error"], details
    said = [r.getMessage() for r in caplog.records if "cannot be used" in r.getMessage()]
    assert len(said) == 1 and reason in said[0] and "not published" in said[0]
    assert h.runner.errors == 0 and details["missed"] == 2
    world.change = None   # the next good frame is served again
    out = h.send("trigger", Tick(count=4, value=0.0), at_ns=4 * S)
    assert [(t, m.frame) for t, m in out] == [("frames", 4)] and service.health()[0] == "running"


class MalformedCamera(CameraBackend):
    """A backend from another package that gets its frame wrong in the way `fault` says."""
    fault = "nan_focal_length"

    def open(self):
        self.intrinsics = cell.d415_intrinsics(self.stream.width, self.stream.height)

    def read(self, frame, now_ns):
        K, (w, h) = self.intrinsics, (self.stream.width, self.stream.height)
        color, depth = np.zeros((h, w, 3), np.uint8), np.full((h, w), 450, np.uint16)
        if self.fault == "nan_focal_length":
            K = dataclasses.replace(K, fx=math.nan)
        elif self.fault == "float_depth":
            depth = depth.astype(np.float32) * 0.001
        elif self.fault == "half_size_depth":
            depth = depth[::2, ::2]
        return CameraFrame(camera=self.stream.name, frame=frame, capture_ns=now_ns, intrinsics=K, color=color,
                           depth_mm=depth)

    def close(self):
        pass


@pytest.mark.parametrize("fault, reason", [
    ("nan_focal_length", "intrinsics are not finite: {'fx': nan}"),
    ("float_depth", "depth must be an (H, W) uint16 image (mm), got float32 (48, 64)"),
    ("half_size_depth", "colour 64x48 and depth 32x24 are not aligned"),
])
def test_a_backend_frame_that_breaks_the_message_or_the_alignment_is_a_lost_frame(fault, reason, monkeypatch):
    """One the wire refuses (NaN, a float image) raised out of publish with a traceback at every frame,
    or (live) went out to be refused by each receiver; a misaligned one was published as it was."""
    monkeypatch.setattr(MalformedCamera, "fault", fault)
    service = CameraService.from_config_dict({"name": "cam0", "trigger": True, "width": 64, "height": 48})
    service.backend_class = MalformedCamera   # as if chosen by `backend:` (an entry point: tests/test_camera.py)
    h = Harness(service)
    assert h.send("trigger", Tick(count=1, value=0.0), at_ns=S) == []
    state, details = service.health()
    assert state == "degraded" and reason in details["error"] and h.runner.errors == 0, details
    assert frame_problem(CameraFrame(camera="cam0", frame=1, capture_ns=0, intrinsics=cell.d415_intrinsics(64, 48),
                                     color=np.zeros((48, 64, 3), np.uint8),
                                     depth_mm=np.zeros((48, 64), np.uint16))) is None


def test_live_a_camera_publishes_no_frame_it_cannot_vouch_for_and_recovers(router):
    """Over the bus, frames taken on the camera's worker thread: while the world answers with intrinsics of
    another image size nothing reaches camera/cam3/frames and the heartbeat says why; then frames flow."""
    from sculptbot.runtime.bus import Bus
    from sculptbot.runtime.live import run_live
    from sculptbot.runtime.schemas import Heartbeat

    world = FaultyWorld()
    world.change = wider_intrinsics
    frames: queue.Queue = queue.Queue()
    beats: queue.Queue = queue.Queue()
    with Bus(router) as world_bus, Bus(router) as bus:
        world_bus.serve("world/render", world, RenderRequest)
        bus.subscribe("camera/cam3/frames", frames.put, CameraFrame)
        bus.subscribe("_heartbeat/cam3/*", beats.put, Heartbeat)
        service = CameraService.from_config_dict({"name": "cam3", "trigger": True, "width": 160, "height": 120},
                                                 name="cam3")
        stop = threading.Event()
        thread = threading.Thread(target=run_live, args=(service, router, stop, False), daemon=True)
        thread.start()
        trigger = bus.publisher("camera/trigger", Tick)
        try:
            count, said = 0, None
            while said is None and count < 60:   # until a heartbeat names the fault (a beat a second)
                count += 1
                trigger.put(Tick(count=count, value=0.0))
                try:
                    hb = beats.get(timeout=0.5)
                except queue.Empty:
                    continue
                if "intrinsics are 320x120" in (hb.details or {}).get("error", ""):
                    said = hb
            assert said is not None and said.state == "degraded", "no heartbeat named the fault"
            assert frames.empty()   # no frame of the world's wrong geometry went out
            world.change = None
            got = None
            while got is None and count < 120:
                count += 1
                trigger.put(Tick(count=count, value=0.0))
                try:
                    got = frames.get(timeout=0.5)
                except queue.Empty:
                    continue
            assert got is not None and got.intrinsics.width == 160 and got.frame <= count
        finally:
            stop.set()
            thread.join(10)


# ------------------------------------------------------------------------------------------ RealSense

def test_a_realsense_mode_the_device_lacks_is_named_with_the_modes_it_has():
    """A device asked for a mode it does not stream failed as "did not start: Couldn't resolve requests",
    naming neither. The modes are read from the device's own profiles (here a software device's)."""
    rs = pytest.importorskip("pyrealsense2")
    from services.camera.realsense_backend import device_modes, mode_problem
    dev = rs.software_device()
    depth, colour = dev.add_sensor("Depth"), dev.add_sensor("Color")
    uid = 0
    for sensor, kind, fmt, bpp, modes in (
            (depth, rs.stream.depth, rs.format.z16, 2, [(640, 480, 15), (640, 480, 30), (1280, 720, 30)]),
            (colour, rs.stream.color, rs.format.rgb8, 3, [(640, 480, 30), (640, 480, 60), (1920, 1080, 30)]),
            (colour, rs.stream.color, rs.format.bgr8, 3, [(640, 480, 15)])):   # not what open() asks for
        for w, h, fps in modes:
            uid += 1
            vs = rs.video_stream()
            vs.type, vs.fmt, vs.uid, vs.index, vs.bpp, vs.fps, vs.width, vs.height = kind, fmt, uid, 0, bpp, fps, w, h
            K = rs.intrinsics()
            K.width, K.height, K.fx, K.fy, K.ppx, K.ppy = w, h, 600.0, 600.0, w / 2, h / 2
            vs.intrinsics = K
            sensor.add_video_stream(vs)
    modes = device_modes(rs, dev)
    assert modes == {(640, 480, 30)}   # depth z16 and colour rgb8 together
    assert mode_problem("RealSense 123", 640, 480, 30, modes) is None
    assert mode_problem("RealSense 123", 640, 480, 60, modes) == (
        "RealSense 123 has no mode 640x480 at 60 fps with depth and colour together (set the camera's width, "
        "height and fps to one it has: 640x480 at 30 fps)")
    assert "no mode width x height 1280x720" in mode_problem("RealSense 123", 1280, 720, 30, modes)
    assert mode_problem("RealSense 123", 1, 1, 1, set()) is None   # modes not listed: the SDK judges


# ------------------------------------------------------------------------------------------ calibration

def test_a_camera_that_sees_almost_nothing_fails_alone_in_calibration():
    """A covered lens (a few depth pixels) or a depth scale of 0 raised ValueError ("argmax of an empty
    sequence") out of calibrate(): `sculptbot calibrate` lost every camera's registration, the good ones too."""
    from tests.test_calibration import CAMS, MAX_ROT_DEG, MAX_TRANS_M, captures, object_model
    good = captures()
    covered = np.zeros((480, 640), np.uint16)
    covered[240, 320:323] = 300   # three pixels of depth, on one row
    caps = {"cam0": good["cam0"], "cam1": (covered, CAMS[1].intrinsics, 0.001),
            "cam2": (good["cam2"][0], CAMS[2].intrinsics, 0.0)}
    with pytest.raises(calibrate.CalibrationFailed) as err:
        calibrate.calibrate(caps, *object_model())
    assert sorted(err.value.failed) == ["cam1", "cam2"]
    assert err.value.failed["cam1"].startswith("no table plane in view") and "lens covered" in err.value.failed["cam1"]
    assert err.value.failed["cam2"] == "depth scale 0.0 is not a positive number"
    rot, trans = calibrate.pose_error(err.value.registered["cam0"].pose_robot_camera, CAMS[0].pose_world_camera)
    assert rot <= MAX_ROT_DEG and trans <= MAX_TRANS_M


# ------------------------------------------------------------------------------------------ fusion

@pytest.fixture(scope="module")
def start_images():
    from services.world.clay import ClaySim
    from tests.test_fusion import render_round
    sim = ClaySim("default", threads=1)
    return render_round(sim.particles(), sim.cfg.spacing)


def test_a_frame_naming_another_camera_is_refused_and_counted_and_the_round_goes_on(start_images):
    """cam1's topic carrying cam0's frame (a miswired topic, a camera named twice) was only warned about:
    now it is refused like every implausible frame, counted, and the round is fused without cam1."""
    from tests.test_fusion import frames_of, harness, send_round
    h = harness(round_timeout_s=1.0)
    frames = frames_of(start_images, 1)
    frames["cam1"] = dataclasses.replace(frames["cam1"], camera="cam0")
    assert send_round(h, frames, at_ns=S) == []
    assert h.service.stats["refused_frames"] == 1 and h.runner.errors == 1
    assert "frame 1 on cam1's topic claims camera 'cam0'" in h.runner.last_error
    cloud = h.send("trigger", Tick(count=2, value=0.0), at_ns=3 * S)[0][1]
    assert cloud.status == "ok" and cloud.flags == ["missing:cam1"] and "cam1" not in cloud.source_frames
    out = send_round(h, frames_of(start_images, 2), at_ns=4 * S)
    assert out[0][1].status == "ok" and out[0][1].flags == [] and out[0][1].points.shape == (2048, 3)


def test_a_frame_from_another_device_than_the_calibrated_one_is_refused(start_images, tmp_path):
    """Cameras swapped on their mounts (or a replaced one) send frames under the right names from devices
    calibrated elsewhere: fused at the calibrated poses, their views land in the wrong place. The calibration
    file records each camera's serial; fusion refuses a frame from another device, naming both, and fuses
    the round from the rest. A frame that names no serial, and a file that records none, are not checked."""
    from services.fusion import DEFAULT_CALIBRATION
    from services.fusion.pipeline import FusionError
    from tests.test_fusion import frames_of, harness, send_round
    path = tmp_path / "calibration.yaml"
    poses = calibrate.load(DEFAULT_CALIBRATION)
    calibrate.save(str(path), {c: calibrate.Registration(T, 1.0, 0.0, 100, serial="sim" if c != "cam1" else "SN-1")
                               for c, T in poses.items()})
    assert calibrate.load_serials(str(path)) == {"cam0": "sim", "cam1": "SN-1", "cam2": "sim", "cam3": "sim"}
    assert calibrate.load_serials(DEFAULT_CALIBRATION) == {}
    h = harness(round_timeout_s=1.0, calibration=str(path))
    assert h.service.config.serials["cam1"] == "SN-1"
    assert send_round(h, frames_of(start_images, 1), at_ns=S) == []
    assert h.service.stats["refused_frames"] == 1
    assert ("frame 1 from cam1 was taken by device 'sim', but cam1 was calibrated with 'SN-1'"
            in h.runner.last_error)
    cloud = h.send("trigger", Tick(count=2, value=0.0), at_ns=3 * S)[0][1]
    assert cloud.status == "ok" and cloud.flags == ["missing:cam1"]
    unnamed = frames_of(start_images, 2, cam1={"serial": ""})
    out = send_round(h, unnamed, at_ns=4 * S)
    assert out[0][1].status == "ok" and out[0][1].flags == [] and h.service.stats["refused_frames"] == 1
    text = path.read_text().replace("serial: SN-1", "serial: 1234")
    path.write_text(text)
    with pytest.raises(FusionError, match=r"camera 'cam1': serial must be text \(quote it\), got 1234"):
        harness(calibration=str(path))


def test_a_round_left_with_fewer_clay_points_than_the_cloud_needs_is_an_error_not_a_short_cloud(start_images):
    """Little of the clay seen (here its colour on one pixel in 6 x 6) leaves fewer than 2048 points after
    cleaning: an error cloud with no points, never a shorter one; the next round is fused in full."""
    from tests.test_fusion import frames_of, harness, send_round
    sparse = {}
    for cam, (color, depth) in start_images.items():
        grey = np.full_like(color, 128)
        grey[::6, ::6] = color[::6, ::6]
        sparse[cam] = (grey, depth)
    h = harness()
    cloud = send_round(h, frames_of(sparse, 1), at_ns=S)[0][1]
    assert cloud.status.startswith("error: only ") and cloud.status.endswith(" clay points, 2048 needed")
    assert cloud.points.shape == (0, 3) and h.service.health()[0] == "degraded"
    cloud = send_round(h, frames_of(start_images, 2), at_ns=2 * S)[0][1]
    assert cloud.status == "ok" and cloud.points.shape == (2048, 3) and np.isfinite(cloud.points).all()
    assert isinstance(cloud, PointCloud) and h.service.health()[0] == "running"
