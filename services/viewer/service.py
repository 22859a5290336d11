"""The viewer service (kind "viewer", `sculptbot view`): the cell, live, in Foxglove.

It runs foxglove-sdk's WebSocket server (Foxglove: "Open connection" -> Foxglove WebSocket ->
ws://HOST:PORT, default ws://127.0.0.1:8765) and bridges the bus into Foxglove's well-known schemas
(bridge.py has the topics): the cameras' colour and depth (raw or compressed frames), the camera poses
fusion uses and the arm's fingertip pose as transforms, the fused clay cloud, the target, the model's
predicted next cloud for the chosen grasp, the chosen grasp as two fingertip boxes, and the CDs and the
planner in use as plottable JSON. services/viewer/layout.json is a Foxglove layout that shows all of it.

Every channel is advertised when the server starts, so a connected client gets each topic's first message;
the latest message of each state topic (bridge.LATCHED: the planner in use, the target, the grasp, the
predicted cloud) and the cameras' transforms are re-sent when a client subscribes to it later.

It asks fusion for the camera poses ("fusion/calibration": until it answers, then every `poses_refresh_s`,
and at once when a fusion instance starts, seen by its ServiceInfo) and, with `predict`, the model for the
chosen grasp's next cloud ("model/predict": one action). Both queries run on a worker thread, one of each at
a time, their answers handled on the event loop: the loop never waits for a service that is down, and while
one is down it is asked only every `poses_retry_s` / `predict_retry_s`. It publishes nothing on the bus; it
is not replayable (it serves a socket), and its own queries are traced like anyone's, so a recording of a
viewed run holds the predicted clouds too.
"""
from __future__ import annotations

import errno
import logging
import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

from sculptbot.interfaces import CameraPoses, CameraPosesRequest, PredictRequest, QueryTrace
from sculptbot.interfaces.topics import (CLAY_CLOUD, FUSION_CALIBRATION, MODEL_PREDICT, PLANNER_PLAN, PLANNER_STATE,
                                         WORLD_RESET, arm_state, camera_compressed, camera_frames)
from sculptbot.runtime.bus import INFO, TRACE
from sculptbot.runtime.config_types import above, at_least
from sculptbot.runtime.messages import MessageError, decode
from sculptbot.runtime.ports import NAME, Topic
from sculptbot.runtime.schemas import ServiceInfo
from sculptbot.runtime.service import Input, Service
from services.viewer.bridge import (FINGERTIPS_FRAME, GRASP_TOPIC, LATCHED, TF_TOPIC, Bridge, camera_topics,
                                    import_sdk, message_class, topics_for)
from services.viewer.mcap_sink import encoded, json_schema

PLAN_TRACE = Topic(f"{TRACE}/{PLANNER_PLAN.topic}", QueryTrace)  # the plan requests and replies, as traced
CALIBRATION_TRACE = Topic(f"{TRACE}/{FUSION_CALIBRATION.topic}", QueryTrace)  # fusion's poses, to whoever asks
RESET_TRACE = Topic(f"{TRACE}/{WORLD_RESET.topic}", QueryTrace)  # the simulated world's reset: an episode is over
SERVICE_INFOS = Topic(f"{INFO}/*", ServiceInfo)  # what each service instance publishes as it starts
CAMERA_POSES_KEY = "camera_poses"  # the latch key of the cameras' transforms on TF_TOPIC


class PortUnavailable(OSError):
    """The WebSocket server could not listen where it was told to."""


def host_problem(host: str) -> str | None:
    """Why no server can listen on `host` whatever the port (a name that does not resolve, an address of
    another machine), or None: a bind to an ephemeral port there tells."""
    try:
        infos = socket.getaddrinfo(host, 0, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        return f"the name does not resolve ({exc.strerror})"
    problems = []
    for family, kind, proto, _name, address in infos:   # the server binds the first that works, as this does
        with socket.socket(family, kind, proto) as probe:
            try:
                probe.bind(address)
                return None
            except OSError as exc:
                problems.append("it is not an address of this machine" if exc.errno == errno.EADDRNOTAVAIL
                                else exc.strerror)
    return problems[0] if problems else None


# Messages queued per client before the oldest are dropped: four capture rounds of four cameras (images of
# about a megabyte each). Under a client that stops reading, 600 images grew the viewer by 553 MB with the SDK's
# default backlog and by 64 MB with this one (`python -m benchmarks bench_viewer`, BENCHMARKS.md).
BACKLOG = 64
SDK_SUBPROTOCOL = "foxglove.sdk.v1"   # all foxglove-sdk's server accepts ("foxglove.websocket.v1": refused)


class _ClientTrouble(logging.Filter):
    """The SDK's server logs a refused handshake as an ERROR naming no reason, and a client that went away
    without closing as an ERROR too: the first gets its likely reason, the second is only news (INFO)."""

    def filter(self, record: logging.LogRecord) -> bool:
        text = record.getMessage()
        if text.endswith(": handshake failed"):   # the SDK's own line for a refused WebSocket upgrade
            record.msg, record.args = (f"{text} (a client offering only the older subprotocol foxglove.websocket.v1? "
                                       f"this server speaks {SDK_SUBPROTOCOL}: the Foxglove app and Lichtblick "
                                       "since 2025-12 offer it, @foxglove/ws-protocol clients must add it)"), ()
        elif "without closing handshake" in text or "Connection reset" in text:
            record.levelno, record.levelname = logging.INFO, "INFO"
        return True


OUTBOX_LOGGER = "foxglove.websocket.connected_client.send_lossy"  # the SDK's one word on dropped messages


class _OutboxFull(logging.Filter):
    """foxglove-sdk drops the oldest queued messages of a client that reads slower than the viewer sends, and
    says only "outbox for client ADDR full", at INFO, at most once in 30 s in the whole process, with no count
    (foxglove-sdk 0.30.3, pinned in pyproject.toml; tests/test_viewer_clients.py): no API, callback or counter
    tells more. Each such line is counted here (FoxgloveLive.health: each means one client lost at least one
    message since the line before); the first is raised to a WARNING saying what it means."""

    def __init__(self):
        super().__init__()
        self.reports, self.last_client = 0, ""

    def filter(self, record: logging.LogRecord) -> bool:
        text = record.getMessage()
        if text.startswith("outbox for client ") and text.endswith(" full"):
            self.reports += 1
            self.last_client = text[len("outbox for client "):-len(" full")]
            if self.reports == 1:
                record.levelno, record.levelname = logging.WARNING, "WARNING"
                record.msg, record.args = (f"a Foxglove client ({self.last_client}) reads slower than the viewer "
                                           f"sends: the oldest of the {BACKLOG} messages queued for it are dropped "
                                           "(foxglove-sdk says so at most every 30 s and counts nothing; the "
                                           "heartbeat's outbox_full counts its reports, said once)"), ()
        # The logger is at INFO so that every report is counted; a record's level is not checked again on its
        # way to the root's handlers, so what the root's level would not show stops here.
        return record.levelno >= logging.getLogger().getEffectiveLevel()


OUTBOX = _OutboxFull()


class FoxgloveLive:
    """A foxglove-sdk WebSocket server and one channel per topic: those of `topics` ({topic: what it carries},
    bridge.topics_for) advertised at once, any other made on first use. Keeps the latest message of each
    latched key and re-logs it when a client subscribes to its channel (the Python SDK cannot log to one
    client only, so the clients already subscribed get it again: harmless for a state)."""

    def __init__(self, host: str, port: int, name: str, topics: dict[str, str] | None = None):
        foxglove = self._fg = import_sdk()
        from foxglove.websocket import ServerListener
        self.context = foxglove.Context()
        self.channels: dict[str, object] = {}
        self.latched: dict[str, dict[str, tuple[bytes, int]]] = {}  # topic -> {key: (data, log_time)}
        self.subscriptions = 0  # client subscriptions seen (tests wait on it)
        self.on_subscribe = None   # fn(topic), called on the SDK's thread when a client subscribes
        self.sent = 0
        self._lock = threading.Lock()
        for topic, kind in (topics or {}).items():
            cls = message_class(kind)
            if cls is None:
                self._channel(topic, json_schema(topic), "json")
            else:
                schema = cls.get_schema()
                self._channel(topic, (schema.name, schema.encoding, schema.data), "protobuf")
        live = self

        class Listener(ServerListener):   # called on the SDK's threads
            def on_subscribe(self, client, channel) -> None:
                live._resend(channel.topic)

        sdk_log = logging.getLogger("foxglove.websocket.server")
        if not any(isinstance(f, _ClientTrouble) for f in sdk_log.filters):
            sdk_log.addFilter(_ClientTrouble())
        outbox_log = logging.getLogger(OUTBOX_LOGGER)
        outbox_log.setLevel(logging.INFO)   # counted whatever the log level (and shown from WARNING up: OUTBOX)
        if OUTBOX not in outbox_log.filters:
            outbox_log.addFilter(OUTBOX)
        self.outbox_reports_before = OUTBOX.reports   # one count per process: this server's are those after
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port, context=self.context,
                                                server_listener=Listener(), message_backlog_size=BACKLOG)
        except Exception as exc:   # the SDK's FoxgloveError: "Failed to bind port", and the like
            wrong_host = host_problem(host)
            if wrong_host:   # the SDK says "bind port" whatever failed; a port is not the fault here
                raise PortUnavailable(f"the Foxglove WebSocket server cannot listen on {host}: {wrong_host}. Give "
                                      "--host 127.0.0.1 (this machine only), 0.0.0.0 (every interface) or one of "
                                      "this machine's addresses (`run viewer`: --set host=...)") from None
            raise PortUnavailable(f"the Foxglove WebSocket server cannot listen on {host}:{port} ({exc}): is "
                                  "another viewer (or program) using that port? Give another with --port "
                                  "(`run viewer`: --set port=N), or 0 for any free port") from None

    @property
    def port(self) -> int:
        return self.server.port

    def health(self) -> dict:
        """What the heartbeat says of the clients: how often the SDK reported a client's queue full."""
        reports = OUTBOX.reports - self.outbox_reports_before
        return {"outbox_full": {"reports": reports, "last_client": OUTBOX.last_client}} if reports else {}

    def _channel(self, topic: str, schema: tuple[str, str, bytes], encoding: str):
        name, schema_encoding, schema_data = schema
        ch = self.channels[topic] = self._fg.Channel(
            topic, schema=self._fg.Schema(name=name, encoding=schema_encoding, data=schema_data),
            message_encoding=encoding, context=self.context)
        return ch

    def watched(self, topic: str) -> bool:
        """Whether a client subscribes to this topic now (an unknown topic: maybe, once it is advertised)."""
        ch = self.channels.get(topic)
        return ch is None or ch.has_sinks()

    def log(self, topic: str, msg, log_time: int, latch: str | None = None) -> None:
        """Send one bridge message; `latch`: also keep it, under that key, for clients that subscribe later.
        A message nobody subscribes to and nobody will be re-sent is not even encoded."""
        ch = self.channels.get(topic)
        if ch is not None and latch is None and not ch.has_sinks():
            return
        schema, encoding, data = encoded(topic, msg)
        if ch is None:
            ch = self._channel(topic, schema, encoding)
        ch.log(data, log_time=log_time)   # first: one it refuses (a negative stamp) must not replace the kept one
        if latch is not None:
            with self._lock:
                self.latched.setdefault(topic, {})[latch] = (data, log_time)
        self.sent += 1

    def _resend(self, topic: str) -> None:
        with self._lock:
            self.subscriptions += 1
            kept = list(self.latched.get(topic, {}).values())
            ch = self.channels.get(topic)
        for data, log_time in kept:
            ch.log(data, log_time=log_time)
        if self.on_subscribe is not None:
            self.on_subscribe(topic)

    def close(self) -> None:
        self.server.stop()


class ViewerService(Service):
    kind = "viewer"
    replayable = False  # it serves a socket; it emits nothing on the bus
    sink_factory = FoxgloveLive  # (host, port, name, topics) -> the sink; tests give a recording one
    executor = None  # runs the outgoing queries (a ThreadPoolExecutor from start; tests give their own)
    clock = staticmethod(time.monotonic)  # paces the queries (tests give their own)

    @dataclass
    class Config:
        host: str = "127.0.0.1"  # 0.0.0.0 to be reachable from other machines
        port: int = 8765  # Foxglove's default; 0: any free port (in the log and the heartbeat)
        cameras: list = field(default_factory=lambda: ["cam0", "cam1", "cam2", "cam3"])
        arm: str = "arm"  # the arm's topic prefix
        images: bool = True  # the cameras' colour and depth (about 1.5 MB a frame each)
        predict: bool = True  # ask the model for the chosen grasp's next cloud
        predict_timeout_s: float = 5.0
        predict_retry_s: float = 30.0  # after the model failed to answer, ask again no sooner than this
        poses_timeout_s: float = 2.0
        poses_retry_s: float = 3.0  # fusion has not answered: ask again this long after the last ask began
        poses_refresh_s: float = 10.0  # fusion answered: ask again this often (a recalibration shows)

        def __post_init__(self):
            if not (isinstance(self.port, int) and 0 <= self.port <= 65535):
                raise ValueError(f"port must be in 0..65535 (0: any free port), got {self.port!r}")
            bad = [c for c in self.cameras if not (isinstance(c, str) and NAME.fullmatch(c))]
            if bad:
                raise ValueError(f"cameras: {bad[0]!r} is no camera name (letters, digits, _ . - only: it becomes "
                                 "part of the topic camera/<name>/frames)")
            if not (isinstance(self.arm, str) and all(NAME.fullmatch(p) for p in self.arm.split("/"))):
                raise ValueError(f"arm must be a topic prefix (letters, digits, _ . - and /), got {self.arm!r}")
            above(self, 0, "predict_timeout_s", "poses_timeout_s", "poses_retry_s", "poses_refresh_s")
            at_least(self, 0, "predict_retry_s")

    def __init__(self, config=None, name=None):
        super().__init__(config, name)
        c = self.config
        self.inputs = {"clay_cloud": Input(CLAY_CLOUD, handler=self._shows(CLAY_CLOUD.topic)),
                       "arm_state": Input(arm_state(c.arm), handler=self._shows("arm/state")),
                       "planner_state": Input(PLANNER_STATE, handler=self._shows(PLANNER_STATE.topic)),
                       "plan_trace": Input(PLAN_TRACE, handler=self.on_plan_trace),
                       "calibration_trace": Input(CALIBRATION_TRACE, handler=self.on_calibration_trace),
                       "reset_trace": Input(RESET_TRACE, handler=self.on_plan_trace),
                       "service_info": Input(SERVICE_INFOS, handler=self.on_service_info)}
        if c.images:
            for cam in c.cameras:  # a camera publishes one of the two: raw frames, or with `compression:`
                for topic in (camera_frames(cam), camera_compressed(cam)):
                    self.inputs[f"{topic.topic.rsplit('/', 1)[1]}/{cam}"] = Input(topic, handler=self._image(cam),
                                                                                   latest_only=True)
        self.tick_period_s = 1.0
        self.sink = None
        # Each camera's latest frame, kept as it came (converted only for a client that subscribes to its
        # images later: a triggered camera captures only when an episode observes).
        self.last_frames: dict[str, object] = {}
        self.frames_due: set[str] = set()   # cameras a client subscribed to since their frame was last re-sent
        self.bridge = None
        self.busy: set[str] = set()  # the queries in flight ("poses", "predict")
        # Camera poses: when fusion last answered (clock), which instance, and when to ask next.
        self.poses_at: float | None = None
        self.poses_from = ""
        self.poses_stale = False  # a newer fusion instance started, or the last refresh failed
        self.poses_next = 0.0
        self.problem = ""
        # Predictions: the grasp they are for (numbered), the next to ask, and the model's last failure.
        self.grasp_id = 0
        self.predict_next: tuple | None = None
        self.predict_error = ""
        self.predict_retry_at = 0.0
        self.predicts_skipped = 0

    @property
    def have_poses(self) -> bool:
        """Fusion's current camera poses are drawn (not just some it gave before, nor none usable)."""
        return self.poses_at is not None and not self.poses_stale and bool(self.bridge and self.bridge.camera_poses)

    def start(self, ctx) -> None:
        self.bridge = Bridge()
        if self.executor is None:
            self.executor = ThreadPoolExecutor(max_workers=2, thread_name_prefix=f"{self.name}-query")
        cameras = self.config.cameras if self.config.images else []
        self.sink = self.sink_factory(self.config.host, self.config.port, f"SculptBot {self.name}",
                                      topics_for(cameras))
        self.sink.on_subscribe = lambda topic: self._subscribed(ctx, topic)
        self.log.info("Foxglove WebSocket server on ws://%s:%d (Foxglove: Open connection -> Foxglove WebSocket; "
                      "layout: services/viewer/layout.json)", self.config.host, self.sink.port)
        self.on_tick(ctx)

    def stop(self, ctx) -> None:
        if self.executor is not None and hasattr(self.executor, "shutdown"):
            self.executor.shutdown(wait=False, cancel_futures=True)
        if self.sink is not None:
            self.sink.close()

    def health(self):
        details = {"port": self.sink.port if self.sink else None, "sent": self.sink.sent if self.sink else 0,
                   "camera_poses": self.have_poses}
        if self.poses_at is not None:
            details["camera_poses_age_s"] = round(self.clock() - self.poses_at, 1)
            details["camera_poses_from"] = self.poses_from
        if self.poses_stale:
            details["camera_poses_stale"] = True
        if self.predict_error:
            details["predict"] = f"failing: {self.predict_error}"[:300]
            details["predicts_skipped"] = self.predicts_skipped
        if self.bridge is not None and self.bridge.dropped:
            details["dropped"] = dict(self.bridge.dropped)
        if self.sink is not None and hasattr(self.sink, "health"):
            details.update(self.sink.health())
        return ("degraded", {**details, "problem": self.problem}) if self.problem else ("running", details)

    # ------------------------------------------------------------------------------- drawing

    def _send(self, ctx, pairs, latch_all: bool = False) -> None:
        for topic, msg in pairs:
            # On TF_TOPIC: the cameras' transforms (latch_all) or, from the arm's state, the fingertips'
            latch = topic if topic in LATCHED else (CAMERA_POSES_KEY if latch_all else
                                                    FINGERTIPS_FRAME if topic == TF_TOPIC else None)
            self.sink.log(topic, msg, ctx.now_ns, latch=latch)

    def _shows(self, topic: str):
        """The handler of an input the bridge draws as it is."""
        return lambda ctx, msg: self._send(ctx, self.bridge.convert(topic, msg))

    def _image(self, camera: str):
        """The handler of a camera's frames (raw or compressed): converted (and decoded) only while a client
        looks at that camera's colour or depth."""
        def handle(ctx, msg) -> None:
            self.last_frames[camera] = msg
            self.frames_due.discard(camera)
            if any(self.sink.watched(t) for t in camera_topics(camera)):
                self._send(ctx, self.bridge.convert(f"camera/{camera}/frames", msg))
        return handle

    def _subscribed(self, ctx, topic: str) -> None:
        """On the SDK's thread: a client subscribed to `topic`. A camera's images: its latest frame is sent
        once more, on the event loop (once for all the subscriptions until then: colour, depth, calibration)."""
        camera = next((c for c in self.config.cameras if topic in camera_topics(c)), None)
        if camera not in self.last_frames or camera in self.frames_due:
            return
        self.frames_due.add(camera)

        def resend(ctx) -> None:
            if camera in self.frames_due:   # no newer frame came meanwhile (it was sent to every watcher)
                self.frames_due.discard(camera)
                self._send(ctx, self.bridge.convert(f"camera/{camera}/frames", self.last_frames[camera]))
        ctx.post(resend)

    def _send_poses(self, ctx) -> None:
        # At the latest message's stamp, not the wall clock: a replayed recording's transforms keep its time.
        self._send(ctx, self.bridge.static_transforms(self.bridge.latest_ns or ctx.now_ns), latch_all=True)

    # ------------------------------------------------------------------------------- asking, without waiting

    def _ask(self, ctx, what: str, endpoint, request, timeout: float, answered, failed) -> None:
        """Query on the worker thread; answered(ctx, reply) or failed(ctx, exc) later, on the event loop
        (ctx.post). One query of each kind (`what`) at a time."""
        self.busy.add(what)

        def done(future) -> None:
            def finish(ctx) -> None:
                self.busy.discard(what)
                try:
                    reply = future.result()
                except Exception as exc:   # QueryError (no reply, an error reply), a reply that does not decode
                    failed(ctx, exc)
                else:
                    answered(ctx, reply)
            ctx.post(finish)
        try:
            future = self.executor.submit(ctx.query, endpoint, request, timeout=timeout)
        except RuntimeError as exc:   # the executor was shut down: the service is stopping
            self.busy.discard(what)
            self.log.debug("not asking %s: %s", endpoint.topic, exc)
            return
        future.add_done_callback(done)

    # ------------------------------------------------------------------------------- camera poses

    def on_tick(self, ctx) -> None:
        """Camera poses: asked of fusion when due; the cameras' transforms re-sent each second."""
        self._ask_poses_if_due(ctx)
        self._send_poses(ctx)

    def _ask_poses_if_due(self, ctx) -> None:
        now = self.clock()
        if "poses" in self.busy or now < self.poses_next:
            return
        self.poses_next = now + self.config.poses_retry_s  # until it answers (or fails)
        asked = now

        def answered(ctx, poses) -> None:
            self.poses_next = asked + self.config.poses_refresh_s
            self._adopt_poses(ctx, poses, poses.header.source)

        def failed(ctx, exc) -> None:
            self.poses_next = asked + self.config.poses_retry_s
            if self.poses_at is not None:
                self.poses_stale = True
                self.problem = f"camera poses not refreshed (showing those of {self.poses_age(self.clock())}): {exc}"
            else:
                self.problem = f"no camera poses from fusion yet: {exc}"
        self._ask(ctx, "poses", FUSION_CALIBRATION, CameraPosesRequest(), self.config.poses_timeout_s, answered,
                  failed)

    def poses_age(self, now: float) -> str:
        return f"{now - self.poses_at:.0f} s ago" if self.poses_at is not None else "none"

    def _adopt_poses(self, ctx, poses: CameraPoses, source: str) -> None:
        self.bridge.poses(poses, ctx.now_ns)
        self._fresh_poses(ctx, source)

    def _fresh_poses(self, ctx, source: str) -> None:
        self.poses_at, self.poses_from, self.poses_stale = self.clock(), source, False
        self.problem = "" if self.bridge.camera_poses else \
            "fusion's camera poses hold no usable pose (none named, or none a rigid transform: see the log)"
        self._send_poses(ctx)

    def on_service_info(self, ctx, info: ServiceInfo) -> None:
        """A service instance started: if it serves the camera poses and is not the one they came from (fusion
        restarted, maybe recalibrated), the poses drawn are stale: ask again now."""
        if FUSION_CALIBRATION.topic not in (info.queryables or {}).values():
            return
        if info.instance and info.instance != self.poses_from:
            if self.poses_at is not None:
                self.poses_stale = True
            self.poses_next = 0.0
            self._ask_poses_if_due(ctx)

    def on_calibration_trace(self, ctx, trace: QueryTrace) -> None:
        """Fusion's answer to someone's pose request (a viewable recorder, another viewer, or a replayed
        recording's): the poses fusion uses now, as good as an answer of our own."""
        if trace.role != "reply":
            return
        try:
            inner = decode(trace.payload, expect=CameraPoses)
        except MessageError:
            return   # an error reply, or no poses
        self.bridge.poses(inner, ctx.now_ns)
        self.poses_next = self.clock() + self.config.poses_refresh_s
        self._fresh_poses(ctx, inner.header.source or trace.header.source)

    # ------------------------------------------------------------------------------- plans and predictions

    def on_plan_trace(self, ctx, trace: QueryTrace) -> None:
        """Draw the plan request or reply (or the world's reset, which takes the plan away); for a chosen grasp,
        also ask the model for its predicted next cloud."""
        pairs = self.bridge.trace(trace)
        self._send(ctx, pairs)
        if not any(topic == GRASP_TOPIC for topic, _ in pairs):
            return
        self.grasp_id += 1   # a prediction asked for the grasp before is not drawn
        if self.bridge.chosen is None:   # the planner stopped: its boxes were taken away, nothing to predict
            return
        if not (self.config.predict and self.bridge.state is not None):
            return
        if self.predict_error and self.clock() < self.predict_retry_at:
            self.predicts_skipped += 1  # the model failed a moment ago: not asked for every grasp
            return
        self.predict_next = (self.bridge.state, self.bridge.chosen, self.grasp_id)
        if "predict" not in self.busy:
            self._ask_predict(ctx)

    def _ask_predict(self, ctx) -> None:
        state, action, grasp = self.predict_next
        self.predict_next = None

        def answered(ctx, reply) -> None:
            if self.predict_error:
                self.log.info("the model answers again: predicted clouds are drawn")
                self.predict_error = ""
            if grasp == self.grasp_id:   # not for a grasp chosen since
                self._send(ctx, self.bridge.predicted(reply, ctx.now_ns))
            if self.predict_next is not None:
                self._ask_predict(ctx)

        def failed(ctx, exc) -> None:
            if not self.predict_error:
                self.log.warning("no predicted cloud for the chosen grasp: %s (asking again in %g s at the "
                                 "earliest)", exc, self.config.predict_retry_s)
            self.predict_error = str(exc) or type(exc).__name__
            self.predict_retry_at = self.clock() + self.config.predict_retry_s
            self.predict_next = None
        self._ask(ctx, "predict", MODEL_PREDICT, PredictRequest(state=state, actions=action[None]),
                  self.config.predict_timeout_s, answered, failed)
