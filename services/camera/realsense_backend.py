"""A RealSense camera (D415 and friends) through pyrealsense2, or a recording of one (.db3/.bag) played back
through the same pipeline, so tests and replays of real data exercise the driver path.

Depth is aligned to the colour stream with rs.align (skipped when the two streams already share one pinhole
model and identity extrinsics: then alignment is the identity, and rs.align would only add rounding holes)
and converted to uint16 millimetres from the device's depth scale. Colour comes out RGB: a device is asked
for rgb8; a recording's colour may be rgb8, bgr8, rgba8, bgra8, yuyv (converted by the SDK's own decoder,
as a device converts it) or y8 (grey, repeated into three channels); any other format is refused at open().

A recording that has played to its end says so ("recording FILE ended") and sets `ended`, so the camera
service does not reopen it; with `loop: true` it is opened again and plays from the start instead (the
capture times then repeat: they are the recording's). The looping is ours, not the SDK's repeat_playback:
played without real time, the SDK's wrap-around skipped a frameset now and then on a busy machine
(0, 1, 2, 0, 2 where 0, 1, 2, 0, 1 was due). Playback through the SDK's pipeline is not lossless even so:
the pipeline keeps one frameset for the reader, and on a busy machine it replaced a playback's first by
its second now and then (1 run in 30 of tests/test_realsense.py: 0, 1, 2, 1, 2, 0). Frames come in
recorded order; a lost one is not replayed. (The SDK's own queue or a callback instead, with real time
off, delivered two framesets of a 100-frame recording and no more: pyrealsense2 2.59.1.)

Known SDK crash: now and then a playback pipeline ends the process with SIGSEGV, on one of the SDK's
threads in librealsense::pipeline::config::get_repeat_playback (gdb backtraces of a loop that plays a 3-frame
recording, stops and reopens it: 3 crashes in about 1,500 cycles while 3-4 other jobs loaded this 2-core
machine, none in about 3,600 on the quiet machine; 2026-12-25). Keeping the rs.config alive did not prevent
it, and the SDK's own repeat_playback (no stop per wrap) gave no frame after the first pass with real time
off. The suspect, read in the SDK's own source (upstream librealsense, src/pipeline/pipeline.cpp of its
development branch, 2026-12; not proven on the 2.59.1 build installed here): a playback
that reaches its end posts a task to the pipeline's dispatcher thread that tests
"_active_profile && _prev_conf->get_repeat_playback()", and pipeline::unsafe_start sets _active_profile
before _prev_conf; a 3-frame recording played without real time can end in between. Pausing the playback
until start() had returned made a reopened playback give no frame at all (1 run in 10 of the loop test), so
it is not done. Measured again later on 2026-12-25: the crash ended 1 of about 60 runs of tests/test_realsense.py
on a machine loaded by 2-3 other jobs.
"""
from __future__ import annotations

import functools
import logging
import os
import time
from dataclasses import dataclass

import numpy as np

from sculptbot.interfaces import CameraFrame, CameraIntrinsics
from sculptbot.runtime import config_types
from services.camera.backend import CameraBackend, Query, Stream


def _rs():
    import pyrealsense2 as rs  # optional SDK: only a realsense camera needs it
    return rs


# The colour formats a recording may hold (a device is always asked for rgb8).
COLOR_FORMATS = ("rgb8", "bgr8", "rgba8", "bgra8", "yuyv", "y8")


def intrinsics_of(rs_intrinsics) -> CameraIntrinsics:
    i = rs_intrinsics
    return CameraIntrinsics(width=i.width, height=i.height, fx=i.fx, fy=i.fy, cx=i.ppx, cy=i.ppy)


def depth_to_mm(raw: np.ndarray, depth_scale_m: float) -> np.ndarray:
    """Raw z16 units -> uint16 mm (0 stays 0: no depth)."""
    if abs(depth_scale_m - 0.001) < 1e-9:
        return raw.copy()
    return np.clip(np.rint(raw * (depth_scale_m * 1000.0)), 0, 65535).astype(np.uint16)


def color_to_rgb(data: np.ndarray, fmt) -> np.ndarray:
    """An rgb8/rgba8/bgr8/bgra8/y8 image as RGB uint8 (yuyv is decoded by the SDK before this)."""
    rs = _rs()
    if fmt in (rs.format.rgb8, rs.format.rgba8):
        return np.ascontiguousarray(data[..., :3])
    if fmt in (rs.format.bgr8, rs.format.bgra8):
        return np.ascontiguousarray(data[..., 2::-1])
    if fmt == rs.format.y8:
        return np.ascontiguousarray(np.repeat(data[..., None], 3, axis=-1))
    raise ValueError(f"colour format {fmt} is not one of {', '.join(COLOR_FORMATS)}")


def _format_name(fmt) -> str:
    return str(fmt).rsplit(".", 1)[-1]


class RealSenseCamera(CameraBackend):
    """A device (by serial; empty: the first one) or a recording played through the same pipeline."""

    @dataclass
    class Config:
        serial: str = ""  # which device (empty: the only one); with `file`, only checked against the recording's
        file: str = ""  # play this recording (.db3/.bag) instead of a device
        realtime: bool = True  # a recording at recorded speed (False: every frame as fast as read() asks)
        loop: bool = False  # a recording that ended plays again from the start (False: the camera reports it ended)
        max_skew_s: float | None = None  # depth-colour pairing tolerance; None: half a frame

        def __post_init__(self):   # here, not at open(): `up --dry-run` builds Configs, never backends
            config_types.above(self, 0, "max_skew_s")
            config_types.finite(self)
            config_types.at_most(self, 10.0, "max_skew_s")   # depth and colour of one moment, not of a scene

        def check_here(self) -> None:
            """A recording `file` that is not on this machine (CameraService.Config.check_here): open() would
            refuse it at every retry, for ever. Its content is open()'s to judge."""
            if self.file and not os.path.isfile(self.file):
                what = "not a file here" if os.path.exists(self.file) else "no such file"
                raise config_types.NotHere(f"file {self.file}: {what} (a RealSense recording, .db3 or .bag)")

        def check_stream(self, name: str, width: int, height: int, fps: float) -> None:
            """The camera service's settings this backend needs (CameraService.Config): a device streams at a
            whole number of frames a second (read as int(fps) at open, so 29.97 became 29 and was refused)."""
            if not self.file and fps != int(fps):
                raise ValueError(f"fps must be a whole number for a RealSense device (a mode of the camera, "
                                 f"e.g. 15, 30 or 60), got {fps}")

    def __init__(self, stream: Stream, config: "RealSenseCamera.Config", query: Query | None = None):
        super().__init__(stream, config, query)
        self.name, self.serial, self.file = stream.name, config.serial, config.file
        self.width, self.height, self.fps = stream.width, stream.height, int(stream.fps)
        self.realtime, self.loop, self.timeout_s = config.realtime, config.loop, stream.timeout_s
        # Depth and colour come from different sensors: pair them only when captured within half a frame.
        self.max_skew_s = config.max_skew_s if config.max_skew_s is not None else 0.5 / max(stream.fps, 1)
        # Triggered on a live device: drop queued framesets and take the newest (a recording plays in order).
        self.freshest = stream.trigger and not config.file
        self.depth_scale_m = 0.001
        self.ended = False  # a recording played to its end (and does not loop)
        self._silent_starts = 0   # playbacks in a row that stopped before their first frame (_next_pair)
        self.reopen_on_failure = not config.file  # a device that stopped delivering often comes back reopened
        self.log = logging.getLogger(f"sculptbot.{stream.name or 'camera'}")
        self._pipeline = self._align = self._playback = self._yuyv = None
        self._played = 0  # framesets delivered since open()
        self._opened_at = 0.0

    def _where(self) -> str:
        return f"recording {self.file}" if self.file else f"RealSense {self.serial or '(any)'}"

    def open(self) -> None:
        rs = _rs()
        self.ended, self._played, self._opened_at = False, 0, time.monotonic()
        config = rs.config()
        if self.file:
            if not os.path.isfile(self.file):
                raise RuntimeError(f"recording {self.file}: no such file" if not os.path.exists(self.file)
                                   else f"recording {self.file} is not a file")
            damage = _sqlite_damage(self.file)
            if damage:   # pyrealsense2 crashed the process (SIGSEGV) on some cut .db3 files: never given one
                raise RuntimeError(f"recording {self.file} is damaged or not a RealSense recording (truncated, or "
                                   f"another kind of file?): {damage}")
            config.enable_device_from_file(self.file, repeat_playback=False)   # looped by _next_pair
        else:
            devices = {d.get_info(rs.camera_info.serial_number): d for d in rs.context().query_devices()}
            serials = list(devices)
            if not serials or (self.serial and self.serial not in serials):
                raise RuntimeError(f"RealSense {self.serial or '(any)'} not connected (connected: {serials})")
            # Asked of the device itself, not of a table: the SDK refuses a mode it lacks only as "Couldn't
            # resolve requests", which names neither the mode asked for nor the ones there are. (With no
            # serial and several devices, which one the pipeline takes is the SDK's choice: it judges.)
            device = devices[self.serial] if self.serial else devices[serials[0]] if len(serials) == 1 else None
            problem = None if device is None else mode_problem(self._where(), self.width, self.height, self.fps,
                                                               device_modes(rs, device))
            if problem:
                raise RuntimeError(problem)
            if self.serial:
                config.enable_device(self.serial)
            config.enable_stream(rs.stream.depth, self.width, self.height, rs.format.z16, self.fps)
            config.enable_stream(rs.stream.color, self.width, self.height, rs.format.rgb8, self.fps)
        pipeline = rs.pipeline()
        try:
            if self.file:  # the playback speed set before it starts: set after, the first frames may be lost
                config.resolve(rs.pipeline_wrapper(pipeline)).get_device().as_playback().set_real_time(self.realtime)
            profile = pipeline.start(config)
        except RuntimeError as exc:
            raise RuntimeError(self._start_failed(exc)) from None
        self._pipeline = pipeline
        try:
            self._configure(rs, profile)
        except Exception:
            self.close()  # a started pipeline holds threads and the file: never left behind
            raise
        self.last_error = ""

    def _start_failed(self, exc: RuntimeError) -> str:
        text = str(exc)
        if not self.file:
            return (f"RealSense {self.serial or '(any)'} did not start depth z16 and colour rgb8 at "
                    f"{self.width}x{self.height}, {self.fps} fps: {text}")
        if "SQLite error" in text or "Error reading version" in text or "ros reader" in text:
            return (f"recording {self.file} is damaged or not a RealSense recording (truncated, or another "
                    f"kind of file?): {text.rsplit('Reason: ', 1)[-1]}")
        return f"recording {self.file} cannot be played: {text}"

    def _configure(self, rs, profile) -> None:
        device = profile.get_device()
        streams = {s.stream_type(): s for s in profile.get_streams()}
        if self.file:
            missing = [name for kind, name in ((rs.stream.depth, "depth"), (rs.stream.color, "colour"))
                       if kind not in streams]
            if missing:
                have = ", ".join(f"{_format_name(s.stream_type())} {_format_name(s.format())}"
                                 for s in streams.values()) or "none"
                raise RuntimeError(f"recording {self.file} has no {' and no '.join(missing)} stream (it has: "
                                   f"{have}); a camera needs depth and colour recorded together")
            self._playback = device.as_playback()
            self._playback.set_real_time(self.realtime)
        if device.supports(rs.camera_info.serial_number):
            recorded = device.get_info(rs.camera_info.serial_number)
            if self.file and self.serial and recorded and recorded != self.serial:
                self.log.warning("camera %s: serial %s configured, but %s was recorded by %s", self.name,
                                 self.serial, self.file, recorded)
            self.serial = recorded
        # The SDK keeps the scale in float32 (0.001 reads 0.0010000000475): back to the decimal it was set to.
        self.depth_scale_m = float(f"{device.first_depth_sensor().get_depth_scale():.6g}")
        depth_p = streams[rs.stream.depth].as_video_stream_profile()
        color_p = streams[rs.stream.color].as_video_stream_profile()
        fmt = color_p.format()
        if _format_name(fmt) not in COLOR_FORMATS:
            raise RuntimeError(f"{self._where()}: colour format {_format_name(fmt)} is not supported (supported: "
                               f"{', '.join(COLOR_FORMATS)})")
        self._yuyv = rs.yuy_decoder() if fmt == rs.format.yuyv else None
        self.intrinsics = intrinsics_of(color_p.get_intrinsics())
        if self.file:
            K = self.intrinsics
            if (K.width, K.height) != (self.width, self.height):
                self.log.warning("camera %s: %s holds %dx%d colour; the configured width x height %dx%d does not "
                                 "apply to a recording", self.name, self.file, K.width, K.height, self.width,
                                 self.height)
            if self.stream.trigger and self.realtime:
                self.log.warning("camera %s: a triggered recording with realtime: true plays at recorded speed "
                                 "whatever the triggers: the frames between two triggers are skipped (realtime: "
                                 "false gives the next recorded frame per trigger)", self.name)
        self._align = None if _same_geometry(depth_p, color_p) else rs.align(rs.stream.color)

    def read(self, frame: int, now_ns: int) -> CameraFrame | None:
        if self._pipeline is None:
            self.last_error = "camera not open"
            return None
        try:
            pair = self._next_pair()
            if pair is None:
                return None
            depth, color = pair
            if self._yuyv is not None:
                color = self._yuyv.process(color)
            rgb = color_to_rgb(np.asanyarray(color.get_data()), color.profile.format())
            depth_mm = depth_to_mm(np.asanyarray(depth.get_data()), self.depth_scale_m)
        except Exception as exc:  # RuntimeError: the SDK reports a lost device this way; never raised from read()
            self.last_error = f"realsense: {exc}" if isinstance(exc, RuntimeError) else \
                f"realsense: {type(exc).__name__}: {exc}"
            return None
        self.last_error = ""
        self._played += 1
        # Sensor timestamp in ms; D400 cameras map it to the host's epoch clock (global time, on by default).
        return CameraFrame(camera=self.name, frame=frame, capture_ns=int(color.get_timestamp() * 1e6),
                           intrinsics=self.intrinsics, color=rgb, depth_mm=depth_mm, depth_scale_m=0.001,
                           serial=self.serial)

    def _next_pair(self):
        """(depth, colour) frames of one coherent frameset, depth aligned to colour; None after timeout_s,
        or at once when a recording has ended."""
        rs = _rs()
        if self.ended:
            self.last_error = self._ended_text()
            return None
        if self.freshest:
            while self._pipeline.poll_for_frames():
                pass
        deadline = time.monotonic() + self.timeout_s
        # A recording is waited on in slices, to see its end as it comes rather than after timeout_s.
        slice_ms = 100 if self._playback is not None else None
        while (left_ms := int((deadline - time.monotonic()) * 1000)) > 0:
            ok, frames = self._pipeline.try_wait_for_frames(min(left_ms, slice_ms or left_ms))
            if not ok:
                # The status reads "stopped" for a moment before playback starts: the end only after a frame
                # came, or once playback had time to start.
                if (self._playback is not None
                        and (self._played or time.monotonic() - self._opened_at > 0.5)
                        and self._playback.current_status() == rs.playback_status.stopped):
                    # Now and then (1 run in 10 of tests/test_realsense.py) the SDK stops a playback without
                    # giving a single frame: opened again, it plays. A recording of no frames ends after these.
                    again = self.loop and self._played or not self._played and self._silent_starts < 3
                    self._silent_starts = 0 if self._played else self._silent_starts + 1
                    if again:   # from the start (a loop, or a playback that never began)
                        self.close()
                        self.open()
                        continue
                    self.ended = True
                    self.last_error = self._ended_text()
                    return None
                if slice_ms is None:
                    break
                continue
            if self._align is not None:
                frames = self._align.process(frames)
            depth, color = frames.get_depth_frame(), frames.get_color_frame()
            # Framesets whose two frames are not from one moment are skipped.
            if depth and color and abs(depth.get_timestamp() - color.get_timestamp()) <= self.max_skew_s * 1000:
                return depth, color
        self.last_error = f"{self._where()}: no frameset with depth and colour together within {self.timeout_s} s"
        return None

    def _ended_text(self) -> str:
        if self.loop:   # only a recording that never gave a frame ends while looping (_next_pair)
            return (f"recording {self.file} gave no frame in {self._silent_starts} playbacks from its start "
                    "(loop: true): it holds no frameset with depth and colour together?")
        return (f"recording {self.file} ended after {self._played} frame(s) (loop: false; set loop: true to "
                "play it again)")

    def close(self) -> None:
        if self._pipeline is not None:
            try:
                self._pipeline.stop()
            except RuntimeError:
                pass  # already stopped (device unplugged)
            self._pipeline = self._playback = None


def device_modes(rs, device) -> set[tuple[int, int, int]]:
    """(width, height, fps) modes in which `device` streams depth z16 and colour rgb8 together, as open()
    asks for them; empty if the device does not list its profiles (then pipeline.start judges)."""
    found: dict[str, set] = {"depth": set(), "colour": set()}
    try:
        for sensor in device.query_sensors():
            for p in sensor.get_stream_profiles():
                kind = {(rs.stream.depth, rs.format.z16): "depth",
                        (rs.stream.color, rs.format.rgb8): "colour"}.get((p.stream_type(), p.format()))
                if kind and p.is_video_stream_profile():
                    v = p.as_video_stream_profile()
                    found[kind].add((v.width(), v.height(), p.fps()))
    except RuntimeError:   # the SDK reports a device gone this way
        return set()
    return found["depth"] & found["colour"]


def mode_problem(where: str, width: int, height: int, fps: int, modes: set) -> str | None:
    """Why `where` cannot stream width x height at fps (the camera service's `width`, `height`, `fps`) when it
    has `modes`, naming the ones it has; None if it can, or if nothing is known of its modes."""
    if not modes or (width, height, fps) in modes:
        return None
    rates: dict[tuple[int, int], list[int]] = {}
    for w, h, f in sorted(modes, key=lambda m: (-m[0] * m[1], m[2])):
        rates.setdefault((w, h), []).append(f)
    have = "; ".join(f"{w}x{h} at {'/'.join(map(str, fs))} fps" for (w, h), fs in rates.items())
    what = (f"{width}x{height} at {fps} fps" if (width, height) in rates
            else f"width x height {width}x{height}")
    return (f"{where} has no mode {what} with depth and colour together (set the camera's width, height and "
            f"fps to one it has: {have})")


def _sqlite_damage(path: str) -> str | None:
    """What SQLite's quick_check finds wrong with a .db3 recording (a ROS 2 bag is an SQLite file), or None for
    a sound one or a file of another kind (.bag: the SDK judges it). Checked once per file version (path,
    size, mtime): a looping recording is opened again at every wrap, within the camera's timeout_s."""
    if not path.lower().endswith(".db3"):
        return None
    st = os.stat(path)
    return _quick_check(os.path.realpath(path), st.st_size, st.st_mtime_ns)


@functools.lru_cache(maxsize=64)
def _quick_check(path: str, _size: int, _mtime_ns: int) -> str | None:
    import contextlib
    import sqlite3
    from pathlib import Path
    # A URI of the path (as_uri escapes '#', '?' and '%', which would end the path and lose mode=ro: SQLite
    # then made an empty file beside it and judged that one sound).
    uri = Path(path).as_uri() + "?mode=ro"
    try:
        with contextlib.closing(sqlite3.connect(uri, uri=True)) as db:
            found = [row[0] for row in db.execute("PRAGMA quick_check")]
    except sqlite3.DatabaseError as exc:
        return str(exc)
    return None if found == ["ok"] else "; ".join(found)[:300]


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
