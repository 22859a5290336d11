"""The live viewer when the cell misbehaves: services down or restarted, compressed cameras, late clients, bad
input, bad flags. The service's logic runs in the runtime's Harness, with no bus: its outgoing queries go to a
hand-run executor (so a test decides when a query "finishes"), its clock is the test's, and its sink records
what would go to Foxglove. Only the WebSocket tests start foxglove-sdk's server (on a free port)."""
from __future__ import annotations

import json
import math
import threading
import time
from concurrent.futures import Future

import numpy as np
import pytest

from sculptbot.interfaces import (ArmState, CameraPoses, PlanRequest, PlanReply, PlannerChoice, PointCloud,
                                  PredictReply, QueryTrace, ServiceInfo)
from sculptbot.runtime.messages import Header, encode
from sculptbot.runtime.schemas import ErrorReply
from sculptbot.runtime.service import Harness
from tests.test_viewer import ACTION, CLOUD, TARGET, frame, plan_traces, stamped

pytest.importorskip("foxglove")

from services.viewer.service import ViewerService  # noqa: E402  (after the SDK check)


class ManualExecutor:
    """Holds submitted work until run(): a query is in flight exactly as long as the test says."""

    def __init__(self):
        self.work: list = []

    def submit(self, fn, *args, **kwargs) -> Future:
        future = Future()
        self.work.append((future, fn, args, kwargs))
        return future

    def run(self) -> int:
        work, self.work = self.work, []
        for future, fn, args, kwargs in work:
            try:
                future.set_result(fn(*args, **kwargs))
            except Exception as exc:
                future.set_exception(exc)
        return len(work)

    def shutdown(self, **_):
        pass


class RecordingSink:
    """What the viewer sends to Foxglove: (topic, message, latch key)."""

    def __init__(self, host, port, name, topics):
        self.topics, self.port, self.sent = topics, port, 0
        self.logged: list[tuple] = []

    def watched(self, topic) -> bool:
        return True

    def log(self, topic, msg, log_time, latch=None) -> None:
        self.logged.append((topic, msg, latch))
        self.sent += 1

    def topics_sent(self) -> list[str]:
        return [t for t, _, _ in self.logged]

    def close(self) -> None:
        pass


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def poses(x: float, source: str = "f1", cams=("cam0", "cam1")):
    P = np.stack([np.eye(4)] * len(cams))
    P[:, 0, 3] = x
    return CameraPoses(poses=P, cameras=list(cams)).with_header(Header(source, 1, 5))


def viewer(responders=None, **config) -> tuple[ViewerService, Harness, ManualExecutor, Clock]:
    svc = ViewerService(ViewerService.Config(**{"port": 0, "cameras": ["cam0"], **config}))
    svc.sink_factory, svc.executor, svc.clock = RecordingSink, ManualExecutor(), Clock()
    return svc, Harness(svc, responders=responders or {}), svc.executor, svc.clock


def tf_translations(svc) -> list[float]:
    return sorted(float(T[0, 3]) for T in svc.bridge.camera_poses.values())


# ------------------------------------------------------------------------------------- 1, 5: camera poses

def test_asking_fusion_for_poses_never_blocks_the_loop():
    """A fusion that does not answer (here: for 3 s) used to hold each tick for the query's timeout, one
    message handled per 2 s. The query runs on a worker thread: start, ticks and messages go on meanwhile."""
    release, asked = threading.Event(), threading.Event()

    def slow_fusion(req):
        asked.set()
        release.wait(3.0)
        return poses(0.5)
    svc = ViewerService(ViewerService.Config(port=0, cameras=["cam0"]))
    svc.sink_factory = RecordingSink
    t0 = time.monotonic()
    h = Harness(svc, responders={"fusion/calibration": slow_fusion})
    try:
        for i in range(20):
            h.send("clay_cloud", PointCloud(points=CLOUD))
            h.tick()
        elapsed = time.monotonic() - t0
        assert asked.wait(5.0), "fusion was never asked"
        assert elapsed < 1.0, f"the loop waited for fusion ({elapsed:.1f} s)"
        assert svc.sink.topics_sent().count("/view/fusion/clay_cloud") == 20
        assert svc.health()[1]["camera_poses"] is False
    finally:
        release.set()
        deadline = time.monotonic() + 5
        while not svc.have_poses and time.monotonic() < deadline:   # the answer, handled when it comes
            time.sleep(0.01)
        svc.stop(h.runner.ctx)
    assert svc.have_poses and tf_translations(svc) == [0.5, 0.5]


def test_a_fusion_that_is_down_is_asked_one_query_at_a_time_every_few_seconds():
    svc, h, ex, clock = viewer()   # no responder: every query fails ("timeout")
    assert len(ex.work) == 1   # start asked, and did not wait
    for _ in range(5):
        h.tick()
    assert len(ex.work) == 1   # one in flight at a time
    ex.run()
    state, details = svc.health()
    assert state == "degraded" and "no camera poses from fusion yet" in details["problem"]
    clock.t += 1.0
    h.tick()
    assert ex.work == []   # not again at once
    clock.t += svc.config.poses_retry_s
    h.tick()
    assert len(ex.work) == 1


def test_camera_poses_are_refreshed_and_asked_again_when_fusion_restarts():
    """A recalibrated fusion's new poses replace the old ones; until they come, the heartbeat does not claim
    camera poses."""
    answers = [poses(0.5, "f1")]
    svc, h, ex, clock = viewer({"fusion/calibration": lambda req: answers[-1]})
    ex.run()
    assert tf_translations(svc) == [0.5, 0.5] and svc.health() == ("running", svc.health()[1])
    assert svc.health()[1]["camera_poses"] is True and svc.health()[1]["camera_poses_from"] == "f1"
    assert svc.sink.logged[-1][0] == "/view/tf" and svc.sink.logged[-1][2] == "camera_poses"  # latched

    answers.append(poses(0.7, "f1"))   # recalibrated in place: shows at the next refresh
    clock.t += svc.config.poses_refresh_s - 1
    h.tick()
    assert ex.work == []
    clock.t += 1
    h.tick()
    ex.run()
    assert tf_translations(svc) == [0.7, 0.7]

    # fusion restarts (instance f2): its ServiceInfo makes the poses stale and they are asked for at once
    info = ServiceInfo(service="fusion", kind="fusion", instance="f2", config={}, inputs={}, outputs={},
                       queryables={"calibration": "fusion/calibration"})
    h.send("service_info", info)
    assert svc.health()[1]["camera_poses"] is False and svc.health()[1]["camera_poses_stale"] is True
    assert len(ex.work) == 1
    answers.append(ErrorReply(error="starting", kind="failed"))
    ex.run()
    state, details = svc.health()
    assert state == "degraded" and details["camera_poses"] is False and "not refreshed" in details["problem"]
    answers.append(poses(0.9, "f2"))
    clock.t += svc.config.poses_retry_s
    h.tick()
    ex.run()
    assert tf_translations(svc) == [0.9, 0.9]
    assert svc.health()[0] == "running" and svc.health()[1]["camera_poses_from"] == "f2"
    # another service's info (it serves no poses) changes nothing
    h.send("service_info", ServiceInfo(service="arm", kind="arm", instance="a9", config={}, inputs={}, outputs={},
                                       queryables={"grasp": "arm/grasp"}))
    assert ex.work == [] and svc.health()[1]["camera_poses"] is True


def test_fusions_traced_answer_to_anyone_gives_the_poses_as_in_a_replay():
    svc, h, ex, clock = viewer()
    ex.work.clear()   # the viewer's own query never finishes here
    reply = encode(poses(0.3, "f7"))
    h.send("calibration_trace", QueryTrace(key="fusion/calibration", role="reply", request_source="rec",
                                           request_seq=1, payload=reply))
    assert tf_translations(svc) == [0.3, 0.3] and svc.health()[1]["camera_poses"] is True


# ------------------------------------------------------------------------------------- 2: predictions

def predicted_reply(x: float):
    return PredictReply(clouds=(CLOUD[None] + np.float32(x)).astype(np.float32), centroids=np.zeros((1, 4, 3), np.float32))


def send_plan(h, ns):
    for tr in plan_traces(ns):
        h.send("plan_trace", tr)


def test_predictions_are_asked_without_waiting_and_rarely_while_the_model_fails(caplog):
    model = {"reply": ErrorReply(error="no model", kind="timeout")}
    svc, h, ex, clock = viewer({"model/predict": lambda req: model["reply"]})
    ex.run()   # the poses query (no fusion)
    t0 = time.monotonic()
    send_plan(h, 2_000_000_000)
    assert time.monotonic() - t0 < 0.5 and len(ex.work) == 1   # asked, not waited for
    assert "/view/planner/grasp" in svc.sink.topics_sent()
    with caplog.at_level("WARNING", logger="sculptbot.viewer"):
        ex.run()
        for i in range(3):   # more grasps while the model is down: not asked, no more warnings
            send_plan(h, 3_000_000_000 + i * 10)
            assert ex.work == []
    assert [r.getMessage() for r in caplog.records if "predicted cloud" in r.getMessage()].__len__() == 1
    assert svc.health()[1]["predict"].startswith("failing: no model") and svc.health()[1]["predicts_skipped"] == 3

    model["reply"] = predicted_reply(0.01)
    clock.t += svc.config.predict_retry_s
    send_plan(h, 4_000_000_000)
    assert len(ex.work) == 1
    ex.run()
    assert svc.sink.topics_sent()[-1] == "/view/model/predicted_cloud" and "predict" not in svc.health()[1]


def test_only_the_latest_grasp_is_predicted_and_a_late_answer_is_not_drawn():
    asked = []

    def model(req):
        asked.append(req.actions.copy())
        return predicted_reply(0.01 * len(asked))
    svc, h, ex, clock = viewer({"model/predict": model})
    ex.run()
    send_plan(h, 2_000_000_000)   # grasp 1: asked
    assert len(ex.work) == 1
    send_plan(h, 3_000_000_000)   # grasps 2 and 3 while 1 is in flight: only 3 is asked next
    send_plan(h, 4_000_000_000)
    assert len(ex.work) == 1
    n_before = svc.sink.topics_sent().count("/view/model/predicted_cloud")
    ex.run()   # grasp 1's answer: stale (grasp 3 chosen since), not drawn; grasp 3 asked
    assert svc.sink.topics_sent().count("/view/model/predicted_cloud") == n_before
    assert len(ex.work) == 1
    ex.run()
    assert svc.sink.topics_sent().count("/view/model/predicted_cloud") == n_before + 1
    assert len(asked) == 2 and ex.work == []


# ------------------------------------------------------------------------------------- 3, nits: frames

def test_compressed_frames_are_drawn_under_their_topics_camera():
    from sculptbot.interfaces.frames import compress_frame
    svc, h, ex, clock = viewer()
    assert {"frames/cam0", "compressed/cam0"} <= set(svc.inputs)
    assert svc.inputs["compressed/cam0"].topic == "camera/cam0/compressed"
    h.send("compressed/cam0", compress_frame(frame("cam0"), "zstd", "zstd"))
    (color_topic, color, _), (depth_topic, depth, _), (calib_topic, _, _) = svc.sink.logged[-3:]
    assert (color_topic, depth_topic, calib_topic) == ("/view/camera/cam0/color", "/view/camera/cam0/depth",
                                                       "/view/camera/cam0/calibration")
    assert frame().color.tobytes() in color.encode() and frame().depth_mm.tobytes() in depth.encode()  # decoded
    h.send("frames/cam0", frame("cam9/../../x y"))   # a hostile `camera` field names no topic
    assert svc.sink.topics_sent()[-3:] == ["/view/camera/cam0/color", "/view/camera/cam0/depth",
                                           "/view/camera/cam0/calibration"]
    assert h.runner.errors == 0


# ------------------------------------------------------------------------------------- 6: late clients

def _ws_client(port):
    ws_sync = pytest.importorskip("websockets.sync.client")
    return ws_sync.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], max_size=None,
                           open_timeout=10)


def _subscribe_all(ws, want: int) -> dict[int, str]:
    """Subscribe to every channel advertised until `want` are; {subscription id: topic}."""
    subs, deadline = {}, time.monotonic() + 10
    while len(subs) < want and time.monotonic() < deadline:
        m = ws.recv(timeout=max(0.01, deadline - time.monotonic()))
        if isinstance(m, str) and json.loads(m)["op"] == "advertise":
            chans = json.loads(m)["channels"]
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": c["id"], "channelId": c["id"]}
                                                                      for c in chans]}))
            subs.update({c["id"]: c["topic"] for c in chans})
    return subs


def _receive(ws, subs, topics: set[str], seconds: float = 5.0) -> dict[str, list[bytes]]:
    got, deadline = {}, time.monotonic() + seconds
    while not topics <= set(got) and time.monotonic() < deadline:
        try:
            m = ws.recv(timeout=max(0.01, deadline - time.monotonic()))
        except TimeoutError:
            break
        if isinstance(m, bytes) and m[0] == 1:
            sub = int.from_bytes(m[1:5], "little")
            got.setdefault(subs[sub], []).append(m[13:])
    return got


def test_a_connected_client_gets_each_topics_first_message_and_a_late_one_the_latest_state():
    from services.viewer.bridge import point_cloud, topics_for
    from services.viewer.service import FoxgloveLive
    topics = topics_for(["cam0"])
    sink = FoxgloveLive("127.0.0.1", 0, "test", topics)
    try:
        with _ws_client(sink.port) as ws:
            subs = _subscribe_all(ws, len(topics))
            assert set(subs.values()) == set(topics)   # all advertised before anything was logged
            deadline = time.monotonic() + 10
            while sink.subscriptions < len(topics) and time.monotonic() < deadline:
                time.sleep(0.01)
            sink.log("/view/planner/state", {"planner": "cem", "options": {}}, 1, latch="/view/planner/state")
            sink.log("/view/planner/target", point_cloud(TARGET, 2), 2, latch="/view/planner/target")
            sink.log("/view/planner/step", {"step": 0, "predicted_cd": math.nan}, 3)
            got = _receive(ws, subs, {"/view/planner/state", "/view/planner/target", "/view/planner/step"})
            assert json.loads(got["/view/planner/state"][0]) == {"planner": "cem", "options": {}}
            assert TARGET.tobytes() in got["/view/planner/target"][0]
            assert json.loads(got["/view/planner/step"][0]) == {"step": 0, "predicted_cd": None}  # valid JSON
        with _ws_client(sink.port) as late:   # joins after: the states are re-sent to it, the step is not
            subs = _subscribe_all(late, len(topics))
            got = _receive(late, subs, {"/view/planner/state", "/view/planner/target"})
            assert set(got) >= {"/view/planner/state", "/view/planner/target"}
            assert "/view/planner/step" not in got
    finally:
        sink.close()


def test_a_port_in_use_is_named_with_the_flag_that_changes_it():
    from services.viewer.service import FoxgloveLive, PortUnavailable
    first = FoxgloveLive("127.0.0.1", 0, "first")
    try:
        with pytest.raises(PortUnavailable) as err:
            FoxgloveLive("127.0.0.1", first.port, "second")
        assert f"127.0.0.1:{first.port}" in str(err.value) and "--port" in str(err.value)
    finally:
        first.close()


def test_a_missing_sdk_says_what_to_install(monkeypatch):
    import sys
    from services.viewer.bridge import SdkMissing
    from services.viewer.service import FoxgloveLive
    monkeypatch.setitem(sys.modules, "foxglove", None)   # `import foxglove` raises ImportError
    with pytest.raises(SdkMissing, match="pip install foxglove-sdk"):
        FoxgloveLive("127.0.0.1", 0, "x")


# ------------------------------------------------------------------------------------- 4, nits: flags, config

@pytest.mark.parametrize("argv, says", [(["--cameras", "cam$0"], "'cam$0' is no camera name"),
                                        (["--cameras", ",,,"], "names no camera"),
                                        (["--name", "a/b"], "letters, digits")])
def test_view_refuses_bad_cameras_and_names_before_starting(argv, says, capsys):
    from sculptbot.apps.cli import main
    with pytest.raises(SystemExit) as exit_:
        main(["view", *argv])
    assert exit_.value.code == 2 and says in capsys.readouterr().err


@pytest.mark.parametrize("config, says", [({"port": 70000}, "port must be in 0..65535"),
                                          ({"port": -1}, "port must be in 0..65535"),
                                          ({"cameras": ["cam$0"]}, "no camera name"),
                                          ({"poses_refresh_s": 0}, "poses_refresh_s")])
def test_the_viewers_config_is_checked_before_it_runs(config, says):
    with pytest.raises(ValueError, match=says.replace("$", r"\$").replace(".", r"\.")):
        ViewerService.check_config(config)


# ------------------------------------------------------------------------------------- nits: bad input

def test_bad_input_is_left_out_and_said_once_not_fatal(caplog):
    from services.viewer.bridge import Bridge
    from services.viewer.mcap_sink import encoded
    # a singular pose from fusion: the viewer starts, and draws the good camera
    P = np.stack([np.eye(4), np.zeros((4, 4)), np.diag([1.0, 1, -1, 1])])
    bad = CameraPoses(poses=P, cameras=["cam0", "cam1", "cam2"])
    svc, h, ex, clock = viewer({"fusion/calibration": lambda req: bad})
    ex.run()
    assert h.runner.errors == 0 and list(svc.bridge.camera_poses) == ["cam0"]
    assert svc.health()[1]["camera_poses"] is True and svc.health()[1]["dropped"]["camera_poses"] == 2

    bridge = Bridge()
    cloud = CLOUD.copy()
    cloud[0, 1] = np.nan
    with caplog.at_level("WARNING", logger="sculptbot.viewer.bridge"):
        for _ in range(3):
            out = dict(bridge.convert("fusion/clay_cloud", stamped(PointCloud(points=cloud, frame_id="cam1"))))
    drawn = out["/view/fusion/clay_cloud"].encode()
    assert CLOUD[1:].tobytes() in drawn and b"cam1" in drawn   # without the NaN point, in the cloud's frame
    assert len([r for r in caplog.records if "NaN" in r.getMessage()]) == 1 and bridge.dropped["fusion/clay_cloud"] == 3

    zero_q = stamped(ArmState(position=np.array([0.6, 0, 0.3]), quaternion_xyzw=np.zeros(4), gripper_width=math.nan))
    out = bridge.convert("arm/state", zero_q)
    assert [t for t, _ in out] == ["/view/arm/gripper"]
    assert json.loads(encoded("/view/arm/gripper", out[0][1])[2]) == {"width": None, "phase": "idle"}
    state = bridge.convert("planner/state", stamped(PlannerChoice(planner="cem", options={"x": math.inf})))
    assert json.loads(encoded(*state[0])[2]) == {"planner": "cem", "options": {"x": None}}

    nan_target = TARGET.copy()
    nan_target[3] = np.inf
    req = stamped(PlanRequest(state=CLOUD, target=nan_target, step=0))
    tr = stamped(QueryTrace(key="planner/plan", role="request", request_source="e", request_seq=1, payload=encode(req)))
    cd = dict(bridge.convert("_trace/planner/plan", tr))["/view/sculpt/cd"]   # of the state it plans from
    assert math.isfinite(cd["observed_cd"])
    reply = stamped(PlanReply(action=ACTION, predicted_cd=math.nan, current_cd=0.1, planner="cem", step=0))
    tr = stamped(QueryTrace(key="planner/plan", role="reply", request_source="e", request_seq=1, payload=encode(reply)))
    step = dict(bridge.convert("_trace/planner/plan", tr))["/view/planner/step"]
    assert json.loads(encoded("/view/planner/step", step)[2])["predicted_cd"] is None


def test_a_message_the_sdk_refuses_keeps_the_state_clients_joining_later_get():
    """A PlannerChoice stamped -1 replaced the kept planner state before the SDK refused it: every client that
    joined later got no planner state. (Such a stamp is refused on the wire now, sculptbot/runtime/messages.py.)"""
    from services.viewer.service import FoxgloveLive
    sink = FoxgloveLive("127.0.0.1", 0, "test")
    try:
        sink.log("/view/planner/state", {"planner": "cem", "options": {}}, 5, latch="/view/planner/state")
        with pytest.raises(Exception):
            sink.log("/view/planner/state", {"planner": "bad", "options": {}}, -1, latch="/view/planner/state")
        data, log_time = sink.latched["/view/planner/state"]["/view/planner/state"]
        assert log_time == 5 and json.loads(data)["planner"] == "cem"
    finally:
        sink.close()


def test_a_host_that_is_not_this_machine_is_named_not_the_port():
    """`view --host 192.0.2.1` blamed the port ("is another viewer using that port?")."""
    from services.viewer.service import FoxgloveLive, PortUnavailable, host_problem
    assert host_problem("127.0.0.1") is None
    with pytest.raises(PortUnavailable) as err:
        FoxgloveLive("192.0.2.1", 0, "elsewhere")   # TEST-NET-1: no machine's own address
    said = str(err.value)
    assert "not an address of this machine" in said and "--host" in said and "--port" not in said


def test_a_client_of_the_older_subprotocol_is_refused_and_the_log_says_why(caplog):
    """foxglove-sdk's server accepts only foxglove.sdk.v1; its own log line names no reason."""
    import socket
    from services.viewer.service import FoxgloveLive
    live = FoxgloveLive("127.0.0.1", 0, "t", {})
    try:
        with caplog.at_level("INFO"), socket.create_connection(("127.0.0.1", live.port), timeout=10) as s:
            s.sendall(b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                      b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
                      b"Sec-WebSocket-Protocol: foxglove.websocket.v1\r\n\r\n")
            assert s.recv(64).startswith(b"HTTP/1.1 400")
            deadline = time.monotonic() + 10
            while "handshake failed" not in caplog.text and time.monotonic() < deadline:
                time.sleep(0.05)
    finally:
        live.server.stop()
    assert "this server speaks foxglove.sdk.v1" in caplog.text, caplog.text
