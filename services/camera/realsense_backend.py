"""A RealSense camera (D415 and friends) through pyrealsense2, or a recording of one (.db3/.bag) played back
through the same pipeline, so tests and replays of real data exercise the driver path.

Depth is aligned to the colour stream with rs.align (skipped when the two streams already share one pinhole
model and identity extrinsics: then alignment is the identity, and rs.align would only add rounding holes)
and converted to uint16 millimetres from the device's depth scale.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from sculptbot.interfaces import CameraFrame, CameraIntrinsics
from services.camera.backend import CameraBackend, Query, Stream


def _rs():
    import pyrealsense2 as rs  # optional SDK: only a realsense camera needs it
    return rs


def intrinsics_of(rs_intrinsics) -> CameraIntrinsics:
    i = rs_intrinsics
    return CameraIntrinsics(width=i.width, height=i.height, fx=i.fx, fy=i.fy, cx=i.ppx, cy=i.ppy)


def depth_to_mm(raw: np.ndarray, depth_scale_m: float) -> np.ndarray:
    """Raw z16 units -> uint16 mm (0 stays 0: no depth)."""
    if abs(depth_scale_m - 0.001) < 1e-9:
        return raw.copy()
    return np.clip(np.rint(raw * (depth_scale_m * 1000.0)), 0, 65535).astype(np.uint16)


def color_to_rgb(data: np.ndarray, fmt) -> np.ndarray:
    rs = _rs()
    if fmt in (rs.format.rgb8, rs.format.rgba8):
        return np.ascontiguousarray(data[..., :3])
    if fmt in (rs.format.bgr8, rs.format.bgra8):
        return np.ascontiguousarray(data[..., 2::-1])
    raise ValueError(f"colour format {fmt} is not RGB/BGR (configure rgb8)")


class RealSenseCamera(CameraBackend):
    """A device (by serial; empty: the first one) or a recording played through the same pipeline."""

    @dataclass
    class Config:
        serial: str = ""  # which device (empty: the only one)
        file: str = ""  # play this recording (.db3/.bag) instead of a device
        realtime: bool = True  # a recording at recorded speed (False: every frame as fast as read() asks)
        max_skew_s: float | None = None  # depth-colour pairing tolerance; None: half a frame

    def __init__(self, stream: Stream, config: "RealSenseCamera.Config", query: Query | None = None):
        super().__init__(stream, config, query)
        self.name, self.serial, self.file = stream.name, config.serial, config.file
        self.width, self.height, self.fps = stream.width, stream.height, int(stream.fps)
        self.realtime, self.timeout_s = config.realtime, stream.timeout_s
        # Depth and colour come from different sensors: pair them only when captured within half a frame.
        self.max_skew_s = config.max_skew_s if config.max_skew_s is not None else 0.5 / max(stream.fps, 1)
        # Triggered on a live device: drop queued framesets and take the newest (a recording plays in order).
        self.freshest = stream.trigger and not config.file
        self.depth_scale_m = 0.001
        self._pipeline = self._align = None

    def open(self) -> None:
        rs = _rs()
        config = rs.config()
        if self.file:
            config.enable_device_from_file(self.file, repeat_playback=False)
        else:
            serials = [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]
            if not serials or (self.serial and self.serial not in serials):
                raise RuntimeError(f"RealSense {self.serial or '(any)'} not connected (connected: {serials})")
            if self.serial:
                config.enable_device(self.serial)
            config.enable_stream(rs.stream.depth, self.width, self.height, rs.format.z16, self.fps)
            config.enable_stream(rs.stream.color, self.width, self.height, rs.format.rgb8, self.fps)
        pipeline = rs.pipeline()
        profile = pipeline.start(config)
        self._pipeline = pipeline
        device = profile.get_device()
        if self.file:
            device.as_playback().set_real_time(self.realtime)
        if device.supports(rs.camera_info.serial_number):
            self.serial = device.get_info(rs.camera_info.serial_number)
        # The SDK keeps the scale in float32 (0.001 reads 0.0010000000475): back to the decimal it was set to.
        self.depth_scale_m = float(f"{device.first_depth_sensor().get_depth_scale():.6g}")
        depth_p = profile.get_stream(rs.stream.depth).as_video_stream_profile()
        color_p = profile.get_stream(rs.stream.color).as_video_stream_profile()
        self.intrinsics = intrinsics_of(color_p.get_intrinsics())
        self._align = None if _same_geometry(depth_p, color_p) else rs.align(rs.stream.color)
        self.last_error = ""

    def read(self, frame: int, now_ns: int) -> CameraFrame | None:
        if self._pipeline is None:
            self.last_error = "camera not open"
            return None
        try:
            pair = self._next_pair()
        except RuntimeError as exc:  # the SDK reports a lost device this way
            self.last_error = f"realsense: {exc}"
            return None
        if pair is None:
            return None
        depth, color = pair
        rgb = color_to_rgb(np.asanyarray(color.get_data()), color.profile.format())
        depth_mm = depth_to_mm(np.asanyarray(depth.get_data()), self.depth_scale_m)
        self.last_error = ""
        # Sensor timestamp in ms; D400 cameras map it to the host's epoch clock (global time, on by default).
        return CameraFrame(camera=self.name, frame=frame, capture_ns=int(color.get_timestamp() * 1e6),
                           intrinsics=self.intrinsics, color=rgb, depth_mm=depth_mm, depth_scale_m=0.001,
                           serial=self.serial)

    def _next_pair(self):
        """(depth, colour) frames of one coherent frameset, depth aligned to colour; None after timeout_s."""
        if self.freshest:
            while self._pipeline.poll_for_frames():
                pass
        deadline = time.monotonic() + self.timeout_s
        while (left_ms := int((deadline - time.monotonic()) * 1000)) > 0:
            ok, frames = self._pipeline.try_wait_for_frames(left_ms)
            if not ok:
                break
            if self._align is not None:
                frames = self._align.process(frames)
            depth, color = frames.get_depth_frame(), frames.get_color_frame()
            # Framesets whose two frames are not from one moment are skipped.
            if depth and color and abs(depth.get_timestamp() - color.get_timestamp()) <= self.max_skew_s * 1000:
                return depth, color
        self.last_error = f"no frameset with depth and colour together within {self.timeout_s} s"
        return None

    def close(self) -> None:
        if self._pipeline is not None:
            try:
                self._pipeline.stop()
            except RuntimeError:
                pass  # already stopped (device unplugged)
            self._pipeline = None


def _same_geometry(depth_profile, color_profile) -> bool:
    a, b = depth_profile.get_intrinsics(), color_profile.get_intrinsics()
    same_k = (a.width, a.height) == (b.width, b.height) and np.allclose(
        [a.fx, a.fy, a.ppx, a.ppy, *a.coeffs], [b.fx, b.fy, b.ppx, b.ppy, *b.coeffs], atol=1e-6)
    try:
        ext = depth_profile.get_extrinsics_to(color_profile)
    except RuntimeError:
        return False
    identity = np.allclose(np.reshape(ext.rotation, (3, 3)), np.eye(3), atol=1e-7) and np.allclose(
        ext.translation, 0, atol=1e-7)
    return same_k and identity
