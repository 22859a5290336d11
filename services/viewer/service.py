"""The viewer service (kind "viewer", `sculptbot view`): the cell, live, in Foxglove.

It runs foxglove-sdk's WebSocket server (Foxglove: "Open connection" -> Foxglove WebSocket ->
ws://HOST:PORT, default ws://127.0.0.1:8765) and bridges the bus into Foxglove's well-known schemas
(bridge.py has the topics): the cameras' colour and depth, the camera poses fusion uses and the arm's
fingertip pose as transforms, the fused clay cloud, the target, the model's predicted next cloud for the
chosen grasp, the chosen grasp as two fingertip boxes, and the CDs and the planner in use as plottable
JSON. services/viewer/layout.json is a Foxglove layout that shows all of it.

It asks fusion for the camera poses ("fusion/calibration") until it gets them, and, with `predict`, the
model for the chosen grasp's next cloud ("model/predict": one action, a fraction of a second). It publishes
nothing on the bus; it is not replayable (it serves a socket), and its own queries are traced like
anyone's, so a recording of a viewed run holds the predicted clouds too.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from sculptbot.interfaces import CameraPosesRequest, PredictRequest, QueryTrace
from sculptbot.interfaces.topics import (CLAY_CLOUD, FUSION_CALIBRATION, MODEL_PREDICT, PLANNER_PLAN, PLANNER_STATE,
                                         arm_state, camera_frames)
from sculptbot.runtime.bus import TRACE, QueryError
from sculptbot.runtime.ports import Topic
from sculptbot.runtime.service import Input, Service
from services.viewer.bridge import GRASP_TOPIC, Bridge
from services.viewer.mcap_sink import encoded

PLAN_TRACE = Topic(f"{TRACE}/{PLANNER_PLAN.topic}", QueryTrace)  # the plan requests and replies, as traced


class FoxgloveLive:
    """A foxglove-sdk WebSocket server and one channel per topic (created on first use)."""

    def __init__(self, host: str, port: int, name: str):
        import foxglove
        self._fg = foxglove
        self.context = foxglove.Context()
        self.server = foxglove.start_server(name=name, host=host, port=port, context=self.context)
        self.channels: dict[str, object] = {}
        self.sent = 0

    @property
    def port(self) -> int:
        return self.server.port

    def log(self, topic: str, msg, log_time: int) -> None:
        (name, schema_encoding, schema_data), encoding, data = encoded(topic, msg)
        ch = self.channels.get(topic)
        if ch is None:
            schema = self._fg.Schema(name=name, encoding=schema_encoding, data=schema_data)
            ch = self.channels[topic] = self._fg.Channel(topic, schema=schema, message_encoding=encoding,
                                                         context=self.context)
        ch.log(data, log_time=log_time)
        self.sent += 1

    def close(self) -> None:
        self.server.stop()


class ViewerService(Service):
    kind = "viewer"
    replayable = False  # it serves a socket; it emits nothing on the bus

    @dataclass
    class Config:
        host: str = "127.0.0.1"  # 0.0.0.0 to be reachable from other machines
        port: int = 8765  # Foxglove's default; 0: any free port (in the log and the heartbeat)
        cameras: list = field(default_factory=lambda: ["cam0", "cam1", "cam2", "cam3"])
        arm: str = "arm"  # the arm's topic prefix
        images: bool = True  # the cameras' colour and depth (about 1.5 MB a frame each)
        predict: bool = True  # ask the model for the chosen grasp's next cloud
        predict_timeout_s: float = 5.0

    def __init__(self, config=None, name=None):
        super().__init__(config, name)
        c = self.config
        self.inputs = {"clay_cloud": Input(CLAY_CLOUD, handler=self._shows(CLAY_CLOUD.topic)),
                       "arm_state": Input(arm_state(c.arm), handler=self._shows("arm/state")),
                       "planner_state": Input(PLANNER_STATE, handler=self._shows(PLANNER_STATE.topic)),
                       "plan_trace": Input(PLAN_TRACE, handler=self.on_plan_trace)}
        if c.images:
            for cam in c.cameras:
                frames = camera_frames(cam)
                self.inputs[f"frames/{cam}"] = Input(frames, handler=self._shows(frames.topic))
        self.tick_period_s = 1.0
        self.sink = None
        self.bridge = None
        self.have_poses = False
        self.problem = ""

    def start(self, ctx) -> None:
        self.bridge = Bridge()
        self.sink = FoxgloveLive(self.config.host, self.config.port, f"SculptBot {self.name}")
        self.log.info("Foxglove WebSocket server on ws://%s:%d (Foxglove: Open connection -> Foxglove WebSocket; "
                      "layout: services/viewer/layout.json)", self.config.host, self.sink.port)
        self.on_tick(ctx)

    def stop(self, ctx) -> None:
        if self.sink is not None:
            self.sink.close()

    def health(self):
        details = {"port": self.sink.port if self.sink else None, "sent": self.sink.sent if self.sink else 0,
                   "camera_poses": self.have_poses}
        return ("degraded", {**details, "problem": self.problem}) if self.problem else ("running", details)

    def _send(self, ctx, pairs) -> None:
        for topic, msg in pairs:
            self.sink.log(topic, msg, ctx.now_ns)

    def _shows(self, topic: str):
        """The handler of an input the bridge draws as it is."""
        return lambda ctx, msg: self._send(ctx, self.bridge.convert(topic, msg))

    def on_tick(self, ctx) -> None:
        """Camera poses: asked of fusion until it answers, then re-sent each second for clients that join."""
        if not self.have_poses:
            try:
                poses = ctx.query(FUSION_CALIBRATION, CameraPosesRequest(), timeout=2.0)
            except QueryError as exc:
                self.problem = f"no camera poses from fusion yet: {exc}"
            else:
                self.have_poses, self.problem = True, ""
                self.bridge.convert(FUSION_CALIBRATION.topic, poses)
        self._send(ctx, self.bridge.static_transforms(ctx.now_ns))

    def on_plan_trace(self, ctx, trace: QueryTrace) -> None:
        """Draw the plan request or reply; for a chosen grasp, also the model's predicted next cloud."""
        pairs = self.bridge.trace(trace)
        self._send(ctx, pairs)
        chose = any(topic == GRASP_TOPIC for topic, _ in pairs)
        if not (chose and self.config.predict and self.bridge.state is not None):
            return
        try:
            reply = ctx.query(MODEL_PREDICT, PredictRequest(state=self.bridge.state, actions=self.bridge.chosen[None]),
                              timeout=self.config.predict_timeout_s)
        except QueryError as exc:
            self.log.warning("no predicted cloud for the chosen grasp: %s", exc)
            return
        self._send(ctx, self.bridge.predicted(reply, ctx.now_ns))
