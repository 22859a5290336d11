"""The realsense backend on recordings the tests make: synthetic frames fed to a pyrealsense2 software_device,
recorded with rs.recorder to a .db3, played back through config.enable_device_from_file into the real
backend (the same pipeline, align and conversion code a device goes through)."""
from __future__ import annotations

import time

import numpy as np
import pytest

from sculptbot.interfaces import CameraIntrinsics, Tick
from sculptbot.runtime.service import Harness
from services.camera.backend import Stream
from services.camera.realsense_backend import RealSenseCamera
from services.camera.service import CameraService

rs = pytest.importorskip("pyrealsense2")

W, H, FPS = 64, 48, 30
TIMEOUT_S = 2.0
COLOR_K = CameraIntrinsics(width=W, height=H, fx=50.0, fy=51.0, cx=32.5, cy=23.5)


def playback(path, name: str = "") -> RealSenseCamera:
    """The realsense backend playing a recording frame by frame (its own Config beside the stream's)."""
    # timeout_s: a first frameset came 0.5 s after open() on a busy machine (1 run in 30)
    return RealSenseCamera(Stream(name=name, width=W, height=H, fps=FPS, trigger=False, timeout_s=TIMEOUT_S),
                           RealSenseCamera.Config(file=str(path), realtime=False))


def rs_intrinsics(K: CameraIntrinsics):
    i = rs.intrinsics()
    i.width, i.height, i.fx, i.fy, i.ppx, i.ppy = K.width, K.height, K.fx, K.fy, K.cx, K.cy
    i.model, i.coeffs = rs.distortion.none, [0.0] * 5
    return i


def record(path, depths, colors, depth_units, depth_K=COLOR_K, color_K=COLOR_K, color_format=None, color_bpp=3):
    """Write a .db3 of depth (z16 raw units) and colour (rgb8, or color_format with color_bpp bytes a pixel)
    frames, one pair per timestamp; colors None: a recording of depth alone."""
    dev = rs.software_device()
    depth_sensor, color_sensor = dev.add_sensor("Depth"), dev.add_sensor("Color")
    profiles = []
    for sensor, kind, fmt, bpp, K, uid in ((depth_sensor, rs.stream.depth, rs.format.z16, 2, depth_K, 1),
                                          (color_sensor, rs.stream.color, color_format or rs.format.rgb8,
                                           color_bpp, color_K, 2)):
        vs = rs.video_stream()
        vs.type, vs.fmt, vs.uid, vs.index, vs.bpp, vs.fps = kind, fmt, uid, 0, bpp, FPS
        vs.width, vs.height, vs.intrinsics = K.width, K.height, rs_intrinsics(K)
        profiles.append(sensor.add_video_stream(vs))
    depth_sensor.add_read_only_option(rs.option.depth_units, depth_units)
    identity = rs.extrinsics()
    identity.rotation, identity.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [0, 0, 0]
    profiles[0].register_extrinsics_to(profiles[1], identity)
    sensors = (depth_sensor, color_sensor) if colors is not None else (depth_sensor,)
    recorder = rs.recorder(str(path), dev)
    sink = rs.frame_queue(64)
    for sensor, profile in zip(sensors, profiles):
        sensor.open(profile)
        sensor.start(sink)
    for n, (depth, color) in enumerate(zip(depths, colors if colors is not None else depths)):
        for sensor, profile, pixels, bpp in ((depth_sensor, profiles[0], depth, 2),
                                             (color_sensor, profiles[1], color, color_bpp))[:len(sensors)]:
            f = rs.software_video_frame()
            f.pixels, f.bpp, f.stride = np.ascontiguousarray(pixels), bpp, pixels.shape[1] * bpp
            f.timestamp, f.domain, f.frame_number = 1000.0 + n * 1000.0 / FPS, rs.timestamp_domain.hardware_clock, n + 1
            f.profile = profile.as_video_stream_profile()
            if bpp == 2:
                f.depth_units = depth_units
            sensor.on_video_frame(f)
        time.sleep(1.2 / FPS)  # recorded at about the stream rate, as a device would deliver it
    for sensor in sensors:
        sensor.stop()
        sensor.close()
    del recorder  # finishes the file


def synthetic(n_frames):
    """Frames whose pixels say which frame they are: colour (n, row, col) pattern, depth 0.4 m + 2 mm n +
    a ramp, in 100 um units (what a D400 reports with depth units set to 0.0001)."""
    v, u = np.mgrid[0:H, 0:W]
    colors = [np.stack([np.full((H, W), 10 * n), v * 5, u * 3], -1).astype(np.uint8) for n in range(n_frames)]
    depths = [(4000 + 20 * n + 10 * u + 4 * v).astype(np.uint16) for n in range(n_frames)]  # no .5 mm
    for d in depths:
        d[:4, :4] = 0  # no depth there: must stay 0
    return depths, colors


def read_all(backend, limit=40):
    frames = []
    for k in range(limit):
        f = backend.read(k, 0)
        if f is None:
            break
        frames.append(f)
    return frames


def test_playback_gives_the_recorded_pixels_intrinsics_and_depth_scale(tmp_path):
    depths, colors = synthetic(6)
    path = tmp_path / "cam.db3"
    record(path, depths, colors, depth_units=0.0001)
    cam = playback(path, name="cam0")
    cam.open()
    try:
        assert cam.depth_scale_m == pytest.approx(0.0001)
        assert cam.intrinsics.width == W and cam.intrinsics.height == H
        for field in ("fx", "fy", "cx", "cy"):
            assert getattr(cam.intrinsics, field) == pytest.approx(getattr(COLOR_K, field))
        t0 = time.monotonic()
        frames = read_all(cam)
        # The end of the recording, said as such, at once (not after timeout_s), and not to be reopened.
        assert cam.last_error == (f"recording {path} ended after {len(frames)} frame(s) (loop: false; set loop: "
                                  "true to play it again)")
        assert cam.ended and time.monotonic() - t0 < TIMEOUT_S
    finally:
        cam.close()
    order = []
    for k, f in enumerate(frames):
        n = int(f.color[0, 0, 0]) // 10  # which recorded frame this is
        assert np.array_equal(f.color, colors[n])
        # Same frame for both streams; shared intrinsics + identity extrinsics: depth passes unchanged.
        expect_mm = np.rint(depths[n] * 0.1).astype(np.uint16)
        assert np.array_equal(f.depth_mm, expect_mm)
        assert f.depth_mm.dtype == np.uint16 and f.depth_scale_m == 0.001 and np.all(f.depth_mm[:4, :4] == 0)
        assert (f.camera, f.frame) == ("cam0", k)
        assert f.capture_ns == pytest.approx((1000.0 + n * 1000.0 / FPS) * 1e6, abs=1e3)
        order.append(n)
    assert len(set(order)) >= 4 and order == sorted(order)  # most frames, in recorded order


def test_depth_with_its_own_intrinsics_is_aligned_to_the_colour_image(tmp_path):
    """Depth camera with a wider lens and shifted centre: a depth step at depth column 32 must land at
    colour column 32 + (32 - 28) * 50 / 40 = 37 after alignment."""
    depth_K = CameraIntrinsics(width=W, height=H, fx=40.0, fy=40.8, cx=28.0, cy=23.5)
    color_K = CameraIntrinsics(width=W, height=H, fx=50.0, fy=51.0, cx=32.0, cy=23.5)
    step = np.where(np.arange(W)[None, :] < 32, 400, 600).repeat(H, 0).astype(np.uint16)  # mm
    depths, colors = [step] * 4, synthetic(4)[1]
    path = tmp_path / "aligned.db3"
    record(path, depths, colors, depth_units=0.001, depth_K=depth_K, color_K=color_K)
    cam = playback(path)
    cam.open()
    try:
        frames = read_all(cam)
    finally:
        cam.close()
    assert frames
    for f in frames:
        d = f.depth_mm
        interior = d[4:-4, 4:-4]
        assert (interior > 0).mean() > 0.9
        assert set(np.unique(d)) <= {0, 400, 600}
        near, far = d[4:-4, 4:35], d[4:-4, 40:60]
        assert np.all(near[near > 0] == 400) and np.all(far[far > 0] == 600)
        assert (d[4:-4, 33:35] == 400).mean() > 0.8  # unaligned, these columns would read 600


def test_the_service_publishes_a_recording_frame_by_frame(tmp_path):
    depths, colors = synthetic(5)
    path = tmp_path / "svc.db3"
    record(path, depths, colors, depth_units=0.001)
    service = CameraService.from_config_dict({"name": "cam3", "backend": "realsense", "file": str(path),
                                              "realtime": False, "width": W, "height": H, "timeout_s": 0.5})
    h = Harness(service)
    try:
        published = [msg for _ in range(12) for _, msg in h.tick()]
    finally:
        service.stop(h.runner.ctx)
    assert len(published) >= 3
    assert [m.frame for m in published] == list(range(len(published)))
    for m in published:
        n = int(m.color[0, 0, 0]) // 10
        assert np.array_equal(m.depth_mm, depths[n]) and m.camera == "cam3"
    state, details = service.health()
    assert details["frames"] == len(published) and details["missed"] >= 1  # the end of the recording


def test_a_bgr_camera_still_gives_rgb(tmp_path):
    depths, colors = synthetic(4)
    path = tmp_path / "bgr.db3"
    record(path, depths, [c[..., ::-1] for c in colors], depth_units=0.001, color_format=rs.format.bgr8)
    cam = playback(path)
    cam.open()
    try:
        frames = read_all(cam)
    finally:
        cam.close()
    assert frames
    for f in frames:
        n = int(f.color[0, 0, 0]) // 10
        assert np.array_equal(f.color, colors[n]) and np.array_equal(f.depth_mm, depths[n])


def yuyv(y: int, u: int, v: int) -> np.ndarray:
    """A YUYV (YUY2) image of one colour: Y U Y V byte pairs, two pixels per four bytes."""
    px = np.zeros((H, W, 2), np.uint8)
    px[..., 0], px[:, 0::2, 1], px[:, 1::2, 1] = y, u, v
    return px


def test_yuyv_and_grey_recordings_give_rgb(tmp_path):
    """A D415's colour sensor streams YUYV (the SDK converts it when asked for rgb8): a recording of it is
    decoded as the SDK decodes it (BT.601, video range); a grey (y8) one repeats the grey into R, G and B."""
    depths = synthetic(3)[0]
    record(tmp_path / "yuyv.db3", depths, [yuyv(120, 100, 160)] * 3, 0.001, color_format=rs.format.yuyv,
           color_bpp=2)
    c, d, e = 120 - 16, 100 - 128, 160 - 128
    expect = [min(255, max(0, (298 * c + k + 128) >> 8)) for k in (409 * e, -100 * d - 208 * e, 516 * d)]
    greys = [np.full((H, W), 40 * (n + 1), np.uint8) for n in range(3)]
    record(tmp_path / "y8.db3", depths, greys, 0.001, color_format=rs.format.y8, color_bpp=1)
    for name in ("yuyv", "y8"):
        cam = playback(tmp_path / f"{name}.db3")
        cam.open()
        try:
            frames = read_all(cam)
        finally:
            cam.close()
        assert frames, cam.last_error
        for f in frames:
            assert f.color.shape == (H, W, 3) and f.color.dtype == np.uint8
            if name == "yuyv":
                assert np.abs(f.color.astype(int) - expect).max() <= 1, (f.color[0, 0], expect)  # SIMD rounding
            else:
                assert np.all(f.color == f.color[..., :1]) and int(f.color[0, 0, 0]) in (40, 80, 120)


def test_recordings_that_cannot_deliver_are_refused_at_open_naming_file_and_reason(tmp_path):
    depths, colors = synthetic(3)
    record(tmp_path / "y16.db3", depths, depths, 0.001, color_format=rs.format.y16, color_bpp=2)
    record(tmp_path / "depth_only.db3", depths, None, 0.001)
    record(tmp_path / "good.db3", depths, colors, 0.001)
    data = (tmp_path / "good.db3").read_bytes()
    (tmp_path / "cut.db3").write_bytes(data[:len(data) // 2])  # a copy that stopped half way
    for name, match in (("y16", r"colour format y16 is not supported \(supported: rgb8, bgr8, rgba8, bgra8, yuyv, y8\)"),
                        ("depth_only", r"has no colour stream \(it has: depth z16\)"),
                        ("cut", r"is damaged or not a RealSense recording"),
                        ("absent", r": no such file")):
        path = tmp_path / f"{name}.db3"
        cam = playback(path)
        with pytest.raises(RuntimeError, match=f"^recording {path}.*" + match):
            cam.open()
        assert cam._pipeline is None  # nothing left running (a reopen every 2 s would pile them up)
    # A name with '#', '?' or '%' (a take number): the SQLite check still reads this file, read-only.
    odd = tmp_path / "take #2?%.db3"
    odd.write_bytes(data[:len(data) // 2])
    before = sorted(tmp_path.iterdir())
    with pytest.raises(RuntimeError, match=r"is damaged or not a RealSense recording"):
        playback(odd).open()
    assert sorted(tmp_path.iterdir()) == before   # no empty database made beside it


def test_a_triggered_recording_says_when_it_ended_and_is_not_reopened_unless_it_loops(tmp_path):
    depths, colors = synthetic(3)
    path = tmp_path / "short.db3"
    record(path, depths, colors, depth_units=0.001)
    config = {"name": "cam1", "backend": "realsense", "file": str(path), "realtime": False, "trigger": True,
              "width": W, "height": H, "timeout_s": 3.0, "reopen_s": 0.0}
    service = CameraService.from_config_dict(config)
    h = Harness(service)
    t0 = time.monotonic()
    try:
        got = [m.frame for k in range(1, 8) for _, m in h.send("trigger", Tick(count=k, value=0.0), at_ns=k * 10**9)]
    finally:
        service.stop(h.runner.ctx)
    # Played without real time, the SDK's pipeline keeps one frameset: now and then (1 run in 30 on a busy
    # machine) it replaced a playback's first by its second, so a frame may be missing, never out of order.
    assert got == list(range(1, len(got) + 1)) and len(got) >= 2
    assert time.monotonic() - t0 < 3.0  # the end is seen as it comes, not after timeout_s per trigger
    state, details = service.health()
    assert state == "degraded" and details["error"].startswith(
        f"recording {path} ended after {len(got)} frame(s) (loop: false")
    assert service.opened and service.backend.ended  # a finished recording is not reopened (it would replay)

    service = CameraService.from_config_dict({**config, "loop": True})
    h = Harness(service)
    try:
        looped = [int(m.color[0, 0, 0]) // 10 for k in range(1, 8)
                  for _, m in h.send("trigger", Tick(count=k, value=0.0), at_ns=k * 10**9)]
    finally:
        service.stop(h.runner.ctx)
    rounds = [[looped[0]]]   # the recording from its start, again and again: each round in recorded order
    for n in looped[1:]:
        rounds[-1].append(n) if n > rounds[-1][-1] else rounds.append([n])
    assert len(rounds) >= 3 and set(looped) <= {0, 1, 2} and all(len(r) >= 2 for r in rounds[:-1]), looped
    assert service.health()[0] == "running"
