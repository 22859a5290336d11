"""The camera service: one process per camera, publishing CameraFrame on f"camera/{name}/frames".

With `compression` ("DEPTH+COLOUR" codecs, e.g. "zstd+jpeg"; sculptbot/interfaces/frames.py) it publishes
CompressedCameraFrame on f"camera/{name}/compressed" instead, for a link between machines; fusion reads either.

Two capture modes:
- trigger=True: one frame per Tick on "camera/trigger", numbered with the tick's count (the capture round),
  so the four cameras of the simulated cell capture synchronous rounds; with the sim backend the outputs
  follow from the triggers and the world's replies alone (replayable). A trigger whose count is not newer
  than the last one taken from the same publisher (a duplicate, or an older round) is ignored, counted in
  the heartbeat ("ignored_triggers") and logged once; a new publisher may count anew (a restarted cell);
- trigger=False: free-running at `fps`, frames numbered 0, 1, 2, ...

Live (run_live), frames are taken on a worker thread, one at a time, so a frame source that stalls (a world
that does not render, a device that delivers nothing) never holds up the service's loop: its heartbeat goes
on, saying "degraded" ("no frames for X s"). Triggers wait for the worker in order; one that waited longer
than `timeout_s`, or whose frame came more than `timeout_s` after it, is dropped (logged, counted in
"dropped_triggers"): its round is over, and a frame of a later moment must not pass for it. A free-running
tick that finds the worker busy is skipped. Without a loop (the test Harness, `replay --check`), frames are
taken in the handler, in order, so a replay of a camera that kept up with its triggers makes the same output.

A camera that stops delivering (no frames, world not answering, device unplugged or never opened) keeps
serving and says so in its heartbeat: health() -> ("degraded", {"camera": "no frames for X s", ...}). A
backend that reopening can help (`reopen_on_failure`: a RealSense device) is closed after `reopen_after`
failed reads in a row and opened again, every `reopen_s` until it opens; a recording that ended is not
reopened (its backend sets `ended`; `loop: true` plays it again instead). A frame a backend gives that no
consumer could use (frame_problem: not aligned, intrinsics not of the image, ...) is a lost frame too: said,
never published.
"""
from __future__ import annotations

import collections
import dataclasses
import logging
import math
import numbers
import threading
import time
import traceback
from dataclasses import dataclass

import numpy as np

from sculptbot.interfaces import Tick
from sculptbot.interfaces.frames import COLOR_CODECS, DEPTH_CODECS, compress_frame
from sculptbot.interfaces.topics import CAMERA_TRIGGER, camera_compressed, camera_frames
from sculptbot.runtime import config_types
from sculptbot.runtime.backends import BackendService
from sculptbot.runtime.ports import NAME
from sculptbot.runtime.service import Input, Output, Refused
from services.camera.backend import CameraBackend, Stream


class CameraService(BackendService):
    """One camera; its device is a backend (services/camera/backend.py), chosen by `backend`, with the
    backend's own settings beside the service's in one flat config (sculptbot/runtime/backends.py)."""
    kind = "camera"
    backend_group = "sculptbot.camera_backends"
    # Frames taken on a worker thread: None decides by the context (live: yes; Harness, replay: no).
    background: bool | None = None

    @dataclass
    class Config:
        name: str = ""  # the camera: topics camera/{name}/...; empty: the service's name, else cam0
        backend: str = "sim"  # an entry point of "sculptbot.camera_backends": sim | realsense
        width: int = 640
        height: int = 480
        fps: float = 30.0  # free-running rate (and the device's stream rate)
        trigger: bool = False  # capture on "camera/trigger" ticks instead of free-running
        timeout_s: float = 5.0  # longest wait for one frame (sim: for the world's render); and for a trigger
        stale_after_s: float = 2.0  # free-running: degraded after this long without a frame
        reopen_s: float = 2.0  # retry opening a camera that failed to open this often
        reopen_after: int = 3  # a device that gave no frame this many reads in a row is closed and reopened
        compression: str = ""  # "" raw frames; "DEPTH+COLOUR": depth zstd|png, colour zstd|jpeg (frames.py)
        jpeg_quality: int = 90
        backend_config: object = None  # the backend's own Config (SimCamera.Config, ...); None: its defaults

        def __post_init__(self):   # here, not in __init__: `up --dry-run` builds Configs, never services
            config_types.at_least(self, 1, "width", "height", "reopen_after")
            config_types.at_most(self, 4096, "width", "height")   # a CameraFrame's limit (sculptbot/interfaces/world.py)
            config_types.above(self, 0, "fps", "timeout_s", "stale_after_s")
            config_types.at_least(self, 0, "reopen_s")   # 0: try again at every capture
            # 300 frames a second is a RealSense D400's fastest mode (depth at 848x100; colour reaches 90).
            config_types.at_most(self, 300.0, "fps")
            # The sculpt loop waits 60 s for a capture round (sculptbot/apps/cell.py observe): a frame
            # waited on longer comes after it gave up.
            config_types.at_most(self, 60.0, "timeout_s")
            # An unplugged device is looked for, and a silent one reported, within ten minutes (the arm's
            # reconnect_period_s has the same bound).
            config_types.at_most(self, 600.0, "reopen_s", "stale_after_s")
            parse_compression(self.compression, self.jpeg_quality)
            if self.name and not NAME.fullmatch(self.name):
                raise ValueError(f"name {self.name!r}: letters, digits, _ . - only (it becomes part of the topic "
                                 f"camera/<name>/frames)")
            # The backend's settings that depend on the service's (the sim camera's default pose is the
            # cell's camera of this name): checked here, where both are known (sculptbot/runtime/backends.py).
            check_stream = getattr(self.backend_config, "check_stream", None)
            if check_stream is not None:
                check_stream(self.name, self.width, self.height, self.fps)

        def check_here(self) -> None:
            """What only this machine can tell (the realsense backend's recording `file` is here): asked by `up`
            for the cameras it starts here (sculptbot/runtime/launch.py) and by `sculptbot run`."""
            getattr(self.backend_config, "check_here", lambda: None)()

    @classmethod
    def check_config(cls, config: dict, name: str | None = None) -> "CameraService.Config":
        """BackendService.check_config, with the camera named as __init__ will name it: a config without
        `name` takes the service's (a launch entry's `name:`), and the sim camera's default pose is that
        camera's, so `up` checks an entry `{name: cam5, kind: camera}` before it starts, not the child."""
        checked = super().check_config(config)
        if checked.name or not name:
            return checked
        try:
            return dataclasses.replace(checked, name=name)   # __post_init__ again, with the name
        except ValueError as exc:
            raise ValueError(f"camera: config name not given, so it is the service's: {exc}") from None

    def __init__(self, config=None, name=None):
        config = config if config is not None else self.Config()
        if not config.name:
            config = dataclasses.replace(config, name=name or "cam0")
        super().__init__(config, name or config.name)
        c = self.config
        check_stream = getattr(c.backend_config, "check_stream", None)   # a backend_config of its defaults,
        if check_stream is not None:                                     # given only now (BackendService)
            check_stream(c.name, c.width, c.height, c.fps)
        self.codecs = parse_compression(c.compression, c.jpeg_quality)
        self.outputs = ({"frames": Output(camera_frames(c.name))} if self.codecs is None
                        else {"compressed": Output(camera_compressed(c.name))})
        if c.trigger:
            self.inputs = {"trigger": Input(CAMERA_TRIGGER, handler=self.on_trigger)}
        else:
            self.tick_period_s = 1.0 / c.fps
        self.backend: CameraBackend | None = None
        self.opened = self.was_open = False  # open now / ever opened
        self.open_error = ""
        self.next_frame = 0
        self.frames = self.misses = 0
        self.failed_reads = 0  # in a row
        self.dropped = self.ignored = 0  # triggers: too old to capture / not newer than the last one
        self.last_lost_frame: int | None = None  # the number of the latest frame lost (missed or dropped)
        self.last_round: int | None = None  # the latest trigger count taken, and who sent it
        self.last_round_source = ""
        self.last_round_ns = 0
        self._told_ignored = self._told_raised = self._told_dropped = self._told_anew = False
        self.start_ns = self.last_ok_ns = self.last_try_ns = self.last_open_try_ns = 0
        self.last_failed = False
        self.last_reason = ""
        # The worker (live): requests (frame, event time, arrival on the monotonic clock), in order.
        self._pending: collections.deque = collections.deque()
        self._cv = threading.Condition()
        self._worker: threading.Thread | None = None
        self._busy = self._stopping = False
        self._busy_since = 0.0

    def stream(self) -> Stream:
        c = self.config
        return Stream(name=c.name, width=c.width, height=c.height, fps=c.fps, trigger=c.trigger,
                      timeout_s=c.timeout_s)

    def _try_open(self, now_ns: int) -> bool:
        self.last_open_try_ns = now_ns
        try:
            self.backend.open()
        except Exception as exc:  # no device, bad file, SDK missing: reported, retried, never fatal
            error = f"{type(exc).__name__}: {exc}"
            # Said when it changes; the same again at each retry only at debug level (it is in the heartbeat).
            (self.log.debug if error == self.open_error else self.log.warning)(
                "camera %s did not open: %s (retried every %s s)", self.config.name, error, self.config.reopen_s)
            self.open_error = error
            return False
        if self.was_open:
            self.log.warning("camera %s opened again", self.config.name)
        self.opened, self.was_open, self.open_error, self.failed_reads = True, True, "", 0
        return True

    # ------------------------------------------------------------------------------------- handlers
    def start(self, ctx) -> None:
        self.start_ns = ctx.now_ns
        self.backend = self.backend_class(self.stream(), self.config.backend_config, ctx.query)
        self._try_open(ctx.now_ns)

    def _in_background(self, ctx) -> bool:
        if self.background is not None:
            return self.background
        # run_live gives the context its loop to post to; the Harness and replay --check give none.
        return getattr(ctx, "_post", None) is not None

    def on_trigger(self, ctx, msg: Tick) -> None:
        frame, source = int(msg.count), msg.header.source
        if frame < 0:   # fusion refuses such a round too (services/fusion/service.py): no frame is taken for it
            raise Refused(f"trigger count must be >= 0, got {frame}")
        # A count not newer than the last, from the same publisher within timeout_s of it, is a duplicate or
        # a stray: ignored. Later, it is that publisher counting anew (sculptbot/apps/local_cell.py restarts
        # its rounds at each reset, its clock a minute on, so that an episode's camera noise repeats).
        recent = ctx.now_ns - self.last_round_ns < self.config.timeout_s * 1e9
        if self.last_round is not None and frame <= self.last_round:
            if source == self.last_round_source and recent:
                self.ignored += 1
                if not self._told_ignored:
                    self._told_ignored = True
                    self.log.warning("camera %s: trigger %d ignored: round %d was already taken (a duplicate or "
                                     "older trigger; further ones are only counted: ignored_triggers)",
                                     self.config.name, frame, self.last_round)
                return
            # Said once at INFO: the in-process cells count anew at every reset (four lines a trajectory).
            self.log.log(logging.DEBUG if self._told_anew else logging.INFO,
                         "camera %s: trigger %d after round %d from a new publisher or later: its count starts anew"
                         "%s", self.config.name, frame, self.last_round,
                         "" if self._told_anew else " (said once; further ones at DEBUG)")
            self._told_anew = True
        self.last_round, self.last_round_source, self.last_round_ns = frame, source, ctx.now_ns
        if self._in_background(ctx):
            self._submit(ctx, frame, ctx.now_ns)
        else:
            self.capture(ctx, frame, ctx.now_ns)

    def on_tick(self, ctx) -> None:
        if self._in_background(ctx):
            with self._cv:
                if self._busy or self._pending:
                    return  # free-running: the device sets the pace; a frame still being taken skips this tick
            self._submit(ctx, None, ctx.now_ns)
        elif self.capture(ctx, self.next_frame, ctx.now_ns):
            self.next_frame += 1

    # ------------------------------------------------------------------------------------- the worker
    def _submit(self, ctx, frame: int | None, now_ns: int) -> None:
        """Queue one capture for the worker (frame None: free-running, the next number)."""
        with self._cv:
            if self._stopping:
                return
            self._pending.append((frame, now_ns, time.monotonic()))
            self.last_try_ns = max(self.last_try_ns, now_ns)  # asked for: "no frames for X s" counts from here
            if self._worker is None:
                self._worker = threading.Thread(target=self._work, args=(ctx,), daemon=True,
                                                name=f"camera-{self.config.name}")
                self._worker.start()
            self._cv.notify()

    def _work(self, ctx) -> None:
        while True:
            with self._cv:
                while not self._pending and not self._stopping:
                    self._cv.wait()
                if self._stopping:
                    return
                frame, now_ns, asked = self._pending.popleft()
                self._busy, self._busy_since = True, time.monotonic()
            try:
                waited = time.monotonic() - asked
                if frame is None:
                    if self.capture(ctx, self.next_frame, now_ns):
                        self.next_frame += 1
                elif waited > self.config.timeout_s:
                    self._drop(frame, now_ns, f"trigger {frame} waited {waited:.1f} s for the camera (more than "
                                              f"timeout_s {self.config.timeout_s} s): dropped, its round is over")
                else:
                    self.capture(ctx, frame, now_ns, asked)
            except Exception as exc:  # a bug here must not end the worker: counted, like a handler's failure
                self._missed(f"capture failed: {type(exc).__name__}: {exc}", frame)
                self.log.error("camera %s: capture failed:\n%s", self.config.name, traceback.format_exc())
            finally:
                with self._cv:
                    self._busy = False

    def _drop(self, frame: int, now_ns: int, why: str) -> None:
        """A trigger whose round is over before its frame could be published: said once per stall, counted."""
        self.dropped += 1
        self.last_lost_frame = frame
        if not self._told_dropped:
            self._told_dropped = True
            self.log.warning("camera %s: %s (until a frame comes again, further ones are only counted: "
                             "dropped_triggers)", self.config.name, why)
        self.last_try_ns = max(self.last_try_ns, now_ns)
        self.last_failed, self.last_reason = True, why

    # ------------------------------------------------------------------------------------- capturing
    def capture(self, ctx, frame: int, now_ns: int | None = None, asked: float | None = None) -> bool:
        """Take one frame numbered `frame` for the request of event time `now_ns` and publish it. `asked`: when
        the request arrived (monotonic): a frame that comes more than timeout_s after it is dropped."""
        now = ctx.now_ns if now_ns is None else now_ns
        self.last_try_ns = max(self.last_try_ns, now)
        if not self.opened:
            if now - self.last_open_try_ns < self.config.reopen_s * 1e9 or not self._try_open(now):
                self._missed("camera not open: " + self.open_error, frame)
                return False
        try:
            result = self.backend.read(frame, now)
        except Exception as exc:  # backends must not raise from read(); one that does is a lost frame, not a crash
            result = None
            self.backend.last_error = f"read() raised {type(exc).__name__}: {exc}"
            if not self._told_raised:
                self._told_raised = True
                self.log.error("camera %s: the %s backend's read() raised (it should return None):\n%s",
                               self.config.name, self.config.backend, traceback.format_exc())
        if result is None:
            self._missed(self.backend.last_error or "no frame", frame)
            self._read_failed(now)
            return False
        self.failed_reads = 0
        problem = frame_problem(result)
        if problem:   # the device delivers, so not a failed read (reopening would give the same): a lost frame
            self._missed(f"the {self.config.backend} backend gave a frame that cannot be used: {problem}; not "
                         f"published", frame)
            return False
        late = None if asked is None else time.monotonic() - asked
        if late is not None and late > self.config.timeout_s:
            self._drop(frame, now, f"the frame for trigger {frame} came {late:.1f} s after it (more than timeout_s "
                                   f"{self.config.timeout_s} s): dropped, its round is over")
            return False
        if self.codecs is None:
            ctx.publish("frames", result)
        else:
            ctx.publish("compressed", compress_frame(result, *self.codecs, quality=self.config.jpeg_quality))
        self.frames += 1
        self.last_ok_ns, self.last_failed, self._told_dropped = now, False, False
        return True

    def _read_failed(self, now_ns: int) -> None:
        """After reopen_after failed reads in a row, a backend that reopening may help is closed, to be
        opened again (after reopen_s); a recording that ended stays as it is."""
        self.failed_reads += 1
        backend = self.backend
        if (not getattr(backend, "reopen_on_failure", False) or getattr(backend, "ended", False)
                or self.failed_reads < self.config.reopen_after):
            return
        why = self.last_reason
        self.log.warning("camera %s: %d reads in a row gave no frame (%s): closing it, to open it again",
                         self.config.name, self.failed_reads, why)
        try:
            backend.close()
        except Exception as exc:
            self.log.warning("camera %s: close failed: %s: %s", self.config.name, type(exc).__name__, exc)
        self.opened, self.failed_reads = False, 0
        self.open_error = f"closed after {self.config.reopen_after} reads without a frame ({why}); reopening"
        self.last_open_try_ns = now_ns - int(self.config.reopen_s * 1e9)  # the next capture tries at once

    def _missed(self, why: str, frame: int | None = None) -> None:
        self.misses += 1
        self.last_lost_frame = frame
        if not self.last_failed:
            self.log.warning("camera %s: %s", self.config.name, why)
        self.last_failed, self.last_reason = True, why

    def stop(self, ctx) -> None:
        with self._cv:
            self._stopping = True
            self._pending.clear()
            self._cv.notify_all()
            worker = self._worker
        if worker is not None:
            worker.join(self.config.timeout_s + 2.0)  # a read in progress ends within timeout_s
            if worker.is_alive():
                self.log.warning("camera %s: a frame still being taken at stop", self.config.name)
        if self.backend is not None:
            self.backend.close()

    def health(self) -> tuple[str, dict]:
        details = {"frames": self.frames, "missed": self.misses, "backend": self.config.backend}
        if self.dropped:
            details["dropped_triggers"] = self.dropped
        if self.last_lost_frame is not None:   # which round it was: a cell waiting for it stops waiting
            details["lost_frame"] = self.last_lost_frame
        if self.ignored:
            details["ignored_triggers"] = self.ignored
        if not self.opened and not self.was_open:
            details["camera"] = f"not open: {self.open_error}"
            return "degraded", details
        since = (self.last_try_ns - (self.last_ok_ns or self.start_ns)) / 1e9
        stuck = time.monotonic() - self._busy_since if self._busy else 0.0
        # A trigger that found no frame is a lost round; free-running, a dropped frame is only noise.
        ended = getattr(self.backend, "ended", False)  # a recording played to its end: no frame will come
        if self.last_failed and (self.config.trigger or ended or since >= self.config.stale_after_s):
            details["camera"] = f"no frames for {since:.1f} s"
            details["error"] = self.last_reason if self.opened else f"not open: {self.open_error}"
            return "degraded", details
        if stuck > self.config.timeout_s:  # a read that outlasts its timeout: the frame source is stalled
            details["camera"] = f"no frames for {max(since, stuck):.1f} s"
            details["error"] = f"a frame asked for {stuck:.1f} s ago has not come (the frame source is stalled)"
            return "degraded", details
        return "running", details


# A CameraFrame's limits (sculptbot/interfaces/world.py): a frame beyond them is refused by every receiver.
MAX_SIDE, MAX_FOCAL = 4096, 1e6


def frame_problem(frame) -> str | None:
    """Why a backend's frame is not one a consumer can use, or None: colour (H, W, 3) uint8 and depth (H, W)
    uint16 of one size (aligned), intrinsics of that image with finite, positive focal lengths, a depth scale
    in (0, 1] m and a capture time >= 0. The receivers check these too (the wire its limits, fusion the rest:
    services/fusion/pipeline.py view_problem), but a camera that published such frames said "running" while
    every one of them was refused or left out downstream, each time."""
    color, depth, K = frame.color, frame.depth_mm, frame.intrinsics

    def described(a) -> str:
        return f"{a.dtype} {a.shape}" if isinstance(a, np.ndarray) else type(a).__name__
    if not isinstance(color, np.ndarray) or color.dtype != np.uint8 or color.ndim != 3 or color.shape[2] != 3:
        return f"colour must be an (H, W, 3) uint8 RGB image, got {described(color)}"
    if not isinstance(depth, np.ndarray) or depth.dtype != np.uint16 or depth.ndim != 2:
        return f"depth must be an (H, W) uint16 image (mm), got {described(depth)}"
    if color.shape[:2] != depth.shape:
        return (f"colour {color.shape[1]}x{color.shape[0]} and depth {depth.shape[1]}x{depth.shape[0]} are not "
                "aligned")
    h, w = depth.shape
    if not (1 <= w <= MAX_SIDE and 1 <= h <= MAX_SIDE):
        return f"the image is {w}x{h}: each side must be 1..{MAX_SIDE} pixels"
    if K is None:
        return "it has no intrinsics"
    values = {"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy}
    bad = {k: v for k, v in values.items() if not isinstance(v, numbers.Real) or not math.isfinite(v)}
    if bad:
        return f"intrinsics are not finite: {bad}"
    if not (0 < K.fx <= MAX_FOCAL and 0 < K.fy <= MAX_FOCAL):
        return f"focal lengths must be in (0, {MAX_FOCAL:g}] pixels: fx={K.fx} fy={K.fy}"
    if not (abs(K.cx) <= MAX_FOCAL and abs(K.cy) <= MAX_FOCAL):
        return f"the principal point must be within {MAX_FOCAL:g} pixels: cx={K.cx} cy={K.cy}"
    if (K.width, K.height) != (w, h):
        return f"intrinsics are {K.width}x{K.height} but the image is {w}x{h}"
    scale = frame.depth_scale_m
    if not isinstance(scale, numbers.Real) or not 0 < scale <= 1:
        return f"depth scale {scale} m is not in (0, 1]"
    if frame.capture_ns < 0:
        return f"capture time {frame.capture_ns} ns is negative"
    return None


def parse_compression(text: str, quality: int) -> tuple[str, str] | None:
    """"zstd+jpeg" -> ("zstd", "jpeg"); "" -> None (raw frames). A bad value is a config error, named; so is
    a jpeg_quality out of range, whatever the codecs (a setting that would fail once jpeg is chosen)."""
    if not 1 <= quality <= 95:
        raise ValueError(f"jpeg_quality must be in 1..95, got {quality}")
    if not text:
        return None
    depth, _, color = text.partition("+")
    if depth not in DEPTH_CODECS or color not in COLOR_CODECS:
        raise ValueError(f"compression {text!r}: expected DEPTH+COLOUR with DEPTH one of {DEPTH_CODECS} "
                         f"and COLOUR one of {COLOR_CODECS}, e.g. 'zstd+jpeg'")
    return depth, color
