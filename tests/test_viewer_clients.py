"""The live viewer as a WebSocket client sees it: the service's logic in the runtime's Harness (no bus) with
foxglove-sdk's real server on a free port, read by a `websockets` client speaking foxglove.sdk.v1 and decoding
what arrives with the channels' own protobuf schemas. Episodes ending and starting, clients joining late, a
client that never reads, clients that send garbage."""
from __future__ import annotations

import base64
import json
import time

import numpy as np
import pytest

from sculptbot.interfaces import ArmState, PlanRequest, PointCloud, QueryTrace, WorldReply, WorldReset
from sculptbot.runtime.messages import encode
from sculptbot.runtime.service import Harness
from tests.test_viewer import CLOUD, TARGET, frame, plan_traces, stamped

pytest.importorskip("foxglove")
pytest.importorskip("google.protobuf")
ws_sync = pytest.importorskip("websockets.sync.client")

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory  # noqa: E402

from services.viewer.service import FoxgloveLive, ViewerService  # noqa: E402
from tests.test_viewer_faults import ManualExecutor, predicted_reply  # noqa: E402


POOL, CLASSES = descriptor_pool.DescriptorPool(), {}


def protobuf(name: str, schema: bytes, data: bytes):
    """A protobuf message decoded with the FileDescriptorSet of its channel's schema."""
    if name not in CLASSES:
        for f in descriptor_pb2.FileDescriptorSet.FromString(schema).file:
            try:
                POOL.Add(f)
            except TypeError:   # already added with another schema's set (foxglove's Time, Pose, ...)
                pass
        CLASSES[name] = message_factory.GetMessageClass(POOL.FindMessageTypeByName(name))
    return CLASSES[name].FromString(data)


def decoded(msg):
    """A foxglove.messages object as a client decodes it."""
    schema = type(msg).get_schema()
    return protobuf(schema.name, schema.data, msg.encode())


class Client:
    """A foxglove.sdk.v1 client subscribed to every channel the server advertises."""

    def __init__(self, port: int):
        self._connection = ws_sync.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],
                                           max_size=None, open_timeout=10, close_timeout=1)
        self.ws = self._connection.__enter__()
        self.channels: dict[int, dict] = {}
        self.got: list[tuple[str, object]] = []   # (topic, decoded message or JSON dict), in order
        self.texts: list[dict] = []

    def subscribe_all(self, want: int) -> None:
        deadline = time.monotonic() + 10
        while len(self.channels) < want and time.monotonic() < deadline:
            self._one(deadline)

    def _one(self, deadline: float) -> None:
        try:
            m = self.ws.recv(timeout=max(0.01, deadline - time.monotonic()))
        except TimeoutError:
            return
        if isinstance(m, str):
            j = json.loads(m)
            if j["op"] == "advertise":
                self.channels.update({c["id"]: c for c in j["channels"]})
                self.ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": c["id"], "channelId": c["id"]}
                                                                              for c in j["channels"]]}))
            else:
                self.texts.append(j)
        elif m[0] == 1:   # message data: subscription id (our channel id), log time, payload
            ch = self.channels[int.from_bytes(m[1:5], "little")]
            self.got.append((ch["topic"], self._decode(ch, m[13:])))

    def _decode(self, ch: dict, data: bytes):
        if ch["encoding"] == "json":
            return json.loads(data)
        return protobuf(ch["schemaName"], base64.b64decode(ch["schema"]), data)

    def until(self, done, seconds: float = 10.0) -> list[tuple[str, object]]:
        """Read until done(self.got) or the time is up; what came."""
        deadline = time.monotonic() + seconds
        while not done(self.got) and time.monotonic() < deadline:
            self._one(deadline)
        return self.got

    def latest(self, topic: str):
        return next((m for t, m in reversed(self.got) if t == topic), None)

    def close(self) -> None:
        self._connection.__exit__(None, None, None)


def points(cloud) -> int:
    return len(cloud.data) // cloud.point_stride


def live_viewer(**config):
    svc = ViewerService(ViewerService.Config(**{"port": 0, "cameras": ["cam0"], "poses_retry_s": 1000, **config}))
    svc.executor = ManualExecutor()
    h = Harness(svc, responders={"model/predict": lambda req: predicted_reply(0.001)})
    return svc, h


def wait_subscribed(svc, n: int) -> None:
    deadline = time.monotonic() + 10
    while svc.sink.subscriptions < n and time.monotonic() < deadline:
        time.sleep(0.01)


def reset_traces(ns: int):
    return [stamped(QueryTrace(key="world/reset", role=role, request_source="sculpt", request_seq=1,
                               payload=encode(stamped(inner, "world", 1, ns))), "world", i, ns + i)
            for i, (role, inner) in enumerate((("request", WorldReset()), ("reply", WorldReply(ok=True))), 1)]


def test_a_reset_world_takes_the_last_episodes_target_grasp_and_prediction_away():
    """After an episode, the next one's viewer showed the last one's target, grasp boxes and predicted cloud
    as if current until the next episode's first plan reply (10-20 s of planning in the simulated cell)."""
    svc, h = live_viewer()
    client = Client(svc.sink.port)
    try:
        client.subscribe_all(len(svc.sink.channels))
        wait_subscribed(svc, len(svc.sink.channels))
        for tr in plan_traces():
            h.send("plan_trace", tr)
        svc.executor.run()   # the model answers: the chosen grasp's predicted cloud
        client.until(lambda got: any(t == "/view/model/predicted_cloud" for t, _ in got))
        assert points(client.latest("/view/planner/target")) == len(TARGET)
        assert [e.id for e in client.latest("/view/planner/grasp").entities] == ["grasp"]
        assert points(client.latest("/view/model/predicted_cloud")) == len(CLOUD)

        for tr in reset_traces(5_000_000_000):   # the next `sculpt` resets the simulated clay
            h.send("reset_trace", tr)
        client.until(lambda got: client.latest("/view/planner/grasp").deletions)
        client.until(lambda got: points(client.latest("/view/planner/target")) == 0)
        assert [d.id for d in client.latest("/view/planner/grasp").deletions] == ["grasp"]
        assert points(client.latest("/view/planner/target")) == 0
        assert points(client.latest("/view/model/predicted_cloud")) == 0

        late = Client(svc.sink.port)   # joins after the reset: is re-sent the emptied states, not the stale ones
        try:
            late.subscribe_all(len(svc.sink.channels))
            late.until(lambda got: {"/view/planner/target", "/view/planner/grasp",
                                    "/view/model/predicted_cloud"} <= {t for t, _ in got})
            assert points(late.latest("/view/planner/target")) == 0
            assert late.latest("/view/planner/grasp").deletions and not late.latest("/view/planner/grasp").entities
            assert points(late.latest("/view/model/predicted_cloud")) == 0
        finally:
            late.close()
        assert h.runner.errors == 0
    finally:
        client.close()
        svc.stop(None)


def test_an_episodes_first_plan_takes_the_last_grasp_away_where_nothing_is_reset():
    """A real cell (or `sculpt --no-reset`) resets nothing: the next episode's first plan request (step 0, or a
    new target) takes the last episode's grasp and prediction away while the planner searches."""
    from services.viewer.bridge import Bridge
    bridge = Bridge()
    for tr in plan_traces():
        bridge.convert("_trace/planner/plan", tr)
    request = plan_traces(ns=9_000_000_000)[0]   # the next episode's step 0, toward the same target
    out = {topic: decoded(msg) for topic, msg in bridge.convert("_trace/planner/plan", request)}
    assert [d.id for d in out["/view/planner/grasp"].deletions] == ["grasp"]
    assert points(out["/view/model/predicted_cloud"]) == 0 and bridge.chosen is None
    assert points(out["/view/planner/target"]) == len(TARGET)
    bridge.convert("_trace/planner/plan", plan_traces(ns=9_000_000_000)[1])   # its reply: a grasp chosen
    step1 = stamped(PlanRequest(state=CLOUD, target=TARGET, step=1), "episode", 2, 10_000_000_000)
    trace = stamped(QueryTrace(key="planner/plan", role="request", request_source="episode", request_seq=2,
                               payload=encode(step1)), "planner", 3, 10_000_000_000)
    assert [t for t, _ in bridge.convert("_trace/planner/plan", trace)] == ["/view/planner/target"]   # stays


def test_a_client_joining_between_episodes_gets_the_clay_the_fingertips_the_gripper_and_the_images():
    """Triggered cameras capture only when an episode observes, and the arm reports only while it moves: a
    client that connected between them got the target and the grasp floating over no clay, no camera image."""
    svc, h = live_viewer()
    try:
        h.send("clay_cloud", stamped(PointCloud(points=CLOUD)))
        h.send("arm_state", stamped(ArmState(position=np.array([0.6, 0.0, 0.3]), quaternion_xyzw=np.array([1.0, 0, 0, 0]),
                                             gripper_width=0.05, phase="idle")))
        h.send("frames/cam0", frame())   # nobody watches: kept, not converted
        client = Client(svc.sink.port)
        try:
            client.subscribe_all(len(svc.sink.channels))
            wanted = {"/view/fusion/clay_cloud", "/view/arm/gripper", "/view/tf", "/view/camera/cam0/color",
                      "/view/camera/cam0/depth", "/view/camera/cam0/calibration"}
            got = client.until(lambda got: wanted <= {t for t, _ in got})  # none of it sent again since
            assert wanted <= {t for t, _ in got}, sorted({t for t, _ in got})
            assert points(client.latest("/view/fusion/clay_cloud")) == len(CLOUD)
            assert client.latest("/view/arm/gripper") == {"width": 0.05, "phase": "idle"}
            assert [tf.child_frame_id for tf in client.latest("/view/tf").transforms] == ["fingertips"]
            color = client.latest("/view/camera/cam0/color")
            assert (color.width, color.height, color.encoding, color.frame_id) == (64, 48, "rgb8", "cam0")
        finally:
            client.close()
        assert h.runner.errors == 0
    finally:
        svc.stop(None)


def test_a_client_that_never_reads_is_counted_in_the_heartbeat_and_said_once(caplog):
    """foxglove-sdk drops a slow client's oldest messages and logged only an INFO line, hidden in a normal run
    (`sculptbot` shows other libraries from WARNING up): the heartbeat said nothing."""
    from services.viewer.bridge import point_cloud, topics_for
    from services.viewer.service import OUTBOX
    first = OUTBOX.reports == 0   # the first report in a process is the one said
    sink = FoxgloveLive("127.0.0.1", 0, "test", topics_for([]))
    stuck = Client(sink.port)   # subscribes, then reads nothing more
    try:
        stuck.subscribe_all(len(sink.channels))
        deadline = time.monotonic() + 10
        while sink.subscriptions < len(sink.channels) and time.monotonic() < deadline:
            time.sleep(0.01)
        big = point_cloud(np.zeros((80_000, 3), np.float32), 1)   # about 1 MB each
        deadline, n = time.monotonic() + 60, 0   # the SDK says so at most every 30 s in a process
        with caplog.at_level("INFO"):
            while not sink.health() and time.monotonic() < deadline:
                for _ in range(20):
                    n += 1
                    sink.log("/view/fusion/clay_cloud", big, n)
                time.sleep(0.05)
            health = sink.health()
            assert health["outbox_full"]["reports"] >= 1, f"no report after {n} messages to a client that never reads"
            assert health["outbox_full"]["last_client"].startswith("127.0.0.1:")
        said = [r for r in caplog.records if "reads slower than the viewer sends" in r.getMessage()]
        assert len(said) == (1 if first else 0) and all(r.levelname == "WARNING" for r in said)
    finally:
        stuck.close()
        sink.close()


@pytest.mark.parametrize("garbage", ["not json", json.dumps({"op": "nope"}), b"\x07garbage",
                                     json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": 99999}]}),
                                     json.dumps({"op": "subscribe", "subscriptions": "x"})])
def test_a_client_sending_garbage_is_told_and_the_viewer_serves_on(garbage):
    sink = FoxgloveLive("127.0.0.1", 0, "test", {"/view/planner/state": "json"})
    try:
        sink.log("/view/planner/state", {"planner": "cem", "options": {}}, 1, latch="/view/planner/state")
        bad = Client(sink.port)
        try:
            bad.ws.send(garbage)
            bad.until(lambda got: bad.texts and any(t["op"] == "status" for t in bad.texts))
            assert any(t["op"] == "status" and t["level"] == 2 for t in bad.texts), bad.texts
        finally:
            bad.close()
        good = Client(sink.port)
        try:
            good.subscribe_all(1)
            good.until(lambda got: got)
            assert good.latest("/view/planner/state") == {"planner": "cem", "options": {}}
        finally:
            good.close()
    finally:
        sink.close()
