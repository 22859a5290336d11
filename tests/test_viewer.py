"""Seeing the cell: the bridge into Foxglove's schemas (services/viewer/bridge.py), viewable recordings read by
an outside reader (Rerun), and the live WebSocket server read by an outside client (@foxglove/ws-protocol)."""
from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import threading
import time

import numpy as np
import pytest

from sculptbot.interfaces import (ArmState, CameraFrame, CameraIntrinsics, CameraPoses, PlannerChoice, PlanReply,
                                  PlanRequest, PointCloud, QueryTrace, ServiceInfo)
from sculptbot.interfaces.cell import FINGER_HEIGHT, FINGER_THICK
from sculptbot.runtime.bus import Bus
from sculptbot.runtime.messages import Header, encode
from sculptbot.runtime.recordings import MESSAGE_ENCODING, RecordingReader, RecordingWriter
from tests.conftest import ROOT

pytest.importorskip("foxglove")

W, H, N = 64, 48, 300
K = CameraIntrinsics(width=W, height=H, fx=50.0, fy=50.0, cx=32.0, cy=24.0)
RNG = np.random.default_rng(0)
CLOUD = (RNG.random((N, 3)) * 0.05 + [0.58, -0.02, 0.23]).astype(np.float32)
TARGET = (RNG.random((N, 3)) * 0.05 + [0.58, -0.02, 0.23]).astype(np.float32)
ACTION = np.array([0.6, 0.01, 0.235, 30.0, 0.02])


def stamped(msg, source="test", seq=1, ns=1_000_000_000):
    return msg.with_header(Header(source, seq, ns))


def frame(cam="cam0", n=1, ns=1_000_000_000):
    return stamped(CameraFrame(camera=cam, frame=n, capture_ns=ns, intrinsics=K,
                               color=np.full((H, W, 3), 90, np.uint8), depth_mm=np.full((H, W), 450, np.uint16)),
                   source=cam, seq=n, ns=ns)


def plan_traces(ns=2_000_000_000):
    request = stamped(PlanRequest(state=CLOUD, target=TARGET, step=0), "episode", 1, ns)
    reply = stamped(PlanReply(action=ACTION, predicted_cd=0.002, current_cd=0.003, planner="cem", step=0),
                    "planner", 1, ns + 1)
    return [stamped(QueryTrace(key="planner/plan", role=role, request_source="episode", request_seq=1,
                               payload=encode(inner)), "planner", i, ns + i)
            for i, (role, inner) in enumerate((("request", request), ("reply", reply)), 1)]


def _squeezing():
    return stamped(ArmState(position=np.array([0.6, 0.0, 0.23]), quaternion_xyzw=np.array([1.0, 0, 0, 0]),
                            gripper_width=0.02, phase="close"), "arm", 1)


def _plan(bridge, state, target, stop=False, ns=3_000_000_000):
    """The bridge's output for one plan request from `state` toward `target` and its reply."""
    request = stamped(PlanRequest(state=state, target=target, step=0), "episode", 1, ns)
    reply = stamped(PlanReply(action=ACTION, predicted_cd=0.002, current_cd=0.003, planner="cem", step=0, stop=stop,
                              reason="no_improvement" if stop else ""), "planner", 1, ns + 1)
    out = []
    for i, (role, inner) in enumerate((("request", request), ("reply", reply)), 1):
        tr = stamped(QueryTrace(key="planner/plan", role=role, request_source="episode", request_seq=1,
                                payload=encode(inner)), "planner", i, ns + i)
        out += bridge.convert("_trace/planner/plan", tr)
    return out


def test_the_observed_cd_is_one_point_per_observation_against_its_episodes_target():
    """Two episodes toward different targets: each cloud planned from is measured against its own request's
    target (the next episode's first cloud comes before its request), the cloud after the last grasp once,
    and a stop takes the chosen grasp's boxes and predicted cloud away."""
    from sculptbot.interfaces.chamfer import chamfer_scaled
    from services.viewer.bridge import Bridge
    bridge = Bridge()
    other_target = TARGET + np.float32([0.01, 0, 0])
    after = CLOUD + np.float32([0.002, 0, 0])

    def cds(pairs):
        return [m["observed_cd"] for t, m in pairs if t == "/view/sculpt/cd"]
    assert cds(bridge.convert("fusion/clay_cloud", stamped(PointCloud(points=CLOUD)))) == []   # no target yet
    assert cds(_plan(bridge, CLOUD, TARGET)) == [pytest.approx(chamfer_scaled(CLOUD, TARGET))]
    bridge.convert("arm/state", _squeezing())
    assert cds(bridge.convert("fusion/clay_cloud", stamped(PointCloud(points=after)))) == \
        [pytest.approx(chamfer_scaled(after, TARGET))]                       # after the grasp, at once
    stopped = _plan(bridge, after, TARGET, stop=True)
    assert cds(stopped) == []                                                 # measured already
    kinds = {t: type(m).__name__ for t, m in stopped}
    assert kinds["/view/planner/grasp"] == "SceneUpdate" and b"grasp" in dict(stopped)["/view/planner/grasp"].encode()
    assert bridge.chosen is None and len(dict(stopped)["/view/model/predicted_cloud"].encode()) < 200   # emptied
    # The next episode, toward another target: its first cloud is not measured against the old target.
    assert cds(bridge.convert("fusion/clay_cloud", stamped(PointCloud(points=CLOUD)))) == []
    assert cds(_plan(bridge, CLOUD, other_target)) == [pytest.approx(chamfer_scaled(CLOUD, other_target))]
    # --keep-going makes a stop's best grasp anyway: its boxes come back at the squeeze, its result is measured.
    _plan(bridge, CLOUD, other_target, stop=True)
    redrawn = bridge.convert("arm/state", _squeezing())
    assert "/view/planner/grasp" in dict(redrawn) and bridge.chosen is not None
    assert cds(bridge.convert("fusion/clay_cloud", stamped(PointCloud(points=after)))) == \
        [pytest.approx(chamfer_scaled(after, other_target))]


def test_the_bridge_draws_images_clouds_the_grasp_and_the_cds():
    """Foxglove's message objects are opaque: what they carry is checked in their encoding (arrays travel as
    their raw bytes), the geometry in the bridge's own functions, the plots as the dicts they are."""
    from services.viewer.bridge import Bridge, finger_boxes
    bridge = Bridge()
    (color_topic, color), (depth_topic, depth), (calib_topic, calib) = bridge.convert("camera/cam0/frames", frame())
    assert (color_topic, depth_topic) == ("/view/camera/cam0/color", "/view/camera/cam0/depth")
    assert calib_topic == "/view/camera/cam0/calibration" and type(calib).__name__ == "CameraCalibration"
    k = frame().intrinsics   # K row-major as doubles in the encoding, the frame id the camera's
    assert np.array([k.fx, 0, k.cx, 0, k.fy, k.cy, 0, 0, 1], "<f8").tobytes() in calib.encode()
    assert b"cam0" in calib.encode()
    assert type(color).__name__ == type(depth).__name__ == "RawImage"
    assert np.full((H, W, 3), 90, np.uint8).tobytes() in color.encode() and b"rgb8" in color.encode()
    assert np.full((H, W), 450, np.uint16).tobytes() in depth.encode() and b"16UC1" in depth.encode()

    out = dict(p for t in plan_traces() for p in bridge.convert("_trace/planner/plan", t))
    assert TARGET.tobytes() in out["/view/planner/target"].encode()
    assert out["/view/planner/step"] == {"step": 0, "planner": "cem", "predicted_cd": 0.002, "current_cd": 0.003,
                                    "stop": False, "reason": ""}
    assert type(out["/view/planner/grasp"]).__name__ == "SceneUpdate"
    centres = np.array([c for c, _, _ in finger_boxes(ACTION)])
    axis = np.array([math.cos(math.radians(30.0)), math.sin(math.radians(30.0))])
    half = ACTION[4] / 2 + FINGER_THICK / 2  # fingertip inner faces d apart, along the closing axis at rz
    np.testing.assert_allclose(centres[:, :2], [ACTION[:2] - half * axis, ACTION[:2] + half * axis], atol=1e-9)
    np.testing.assert_allclose(centres[:, 2], ACTION[2] + FINGER_HEIGHT / 2)

    bridge.convert("arm/state", _squeezing())   # the grasp is made: the next cloud is its result
    clouds = dict(bridge.convert("fusion/clay_cloud", stamped(PointCloud(points=CLOUD))))
    assert CLOUD.tobytes() in clouds["/view/fusion/clay_cloud"].encode()
    assert clouds["/view/sculpt/cd"]["observed_cd"] > 0  # the CD to the target the planner was last given
    assert bridge.convert("fusion/clay_cloud", stamped(PointCloud(points=np.zeros((0, 3), np.float32),
                                                                  status="error: x"))) == []

    poses = np.stack([np.eye(4)] * 2)
    poses[1, :3, 3] = [0.1, 0.2, 0.3]
    (tf_topic, tfs), = bridge.convert("x", stamped(CameraPoses(cameras=["cam0", "cam1"], poses=poses)))
    assert tf_topic == "/view/tf" and type(tfs).__name__ == "FrameTransforms"
    assert all(name in tfs.encode() for name in (b"robot", b"cam0", b"cam1"))
    arm = dict(bridge.convert("arm/state", stamped(ArmState(position=np.array([0.6, 0.0, 0.3]),
                                                            quaternion_xyzw=np.array([1.0, 0, 0, 0]),
                                                            gripper_width=0.05, phase="close"))))
    assert b"fingertips" in arm["/view/tf"].encode() and arm["/view/arm/gripper"] == {"width": 0.05, "phase": "close"}


def write_recording(path):
    """A small recording as the recorder writes one: fusion's info (with its camera poses), frames, a cloud,
    a plan request and reply, the arm, the planner's choice."""
    poses = {"cam0": np.eye(4).tolist(), "cam1": np.eye(4).tolist()}
    w = RecordingWriter(str(path))
    t = 1_000_000_000
    msgs = [("_info/fusion/f1", stamped(ServiceInfo(service="fusion", kind="fusion", instance="f1",
                                                    config={"poses": poses, "cameras": ["cam0", "cam1"]},
                                                    inputs={}, outputs={}, queryables={}), "f1"))]
    msgs += [(f"camera/{c}/frames", frame(c)) for c in ("cam0", "cam1")]
    msgs += [("fusion/clay_cloud", stamped(PointCloud(points=CLOUD), "f1"))]
    msgs += [("_trace/planner/plan", tr) for tr in plan_traces()]
    msgs += [("arm/state", stamped(ArmState(position=np.array([0.6, 0.0, 0.3]),
                                            quaternion_xyzw=np.array([1.0, 0, 0, 0])), "arm"))]
    msgs += [("planner/state", stamped(PlannerChoice(planner="cem", options={}), "planner"))]
    for i, (topic, msg) in enumerate(msgs):
        w.write(topic, encode(msg), t + i)
    w.close()


def rerun_entities(mcap_path, tmp_path) -> str:
    """What Rerun's MCAP loader makes of a file: `rerun mcap convert`, then `rerun rrd print`."""
    rerun = shutil.which("rerun", path=os.path.dirname(os.sys.executable)) or shutil.which("rerun")
    if rerun is None:
        pytest.skip("rerun-sdk is not installed (it is a dev dependency: make test installs it)")
    rrd = tmp_path / "view.rrd"
    subprocess.run([rerun, "mcap", "convert", str(mcap_path), "-o", str(rrd)], check=True, capture_output=True,
                   timeout=120)
    return subprocess.run([rerun, "rrd", "print", str(rrd)], check=True, capture_output=True, text=True,
                          timeout=120).stdout


def test_an_exported_recording_opens_in_rerun_as_clouds_images_and_transforms(tmp_path):
    src, dst = tmp_path / "run.mcap", tmp_path / "view.mcap"
    write_recording(src)
    r = subprocess.run([os.sys.executable, "-m", "sculptbot", "recordings", "export", "--foxglove", str(src), "-o",
                        str(dst)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "rerun" in r.stdout  # it says how to open the file
    printed = rerun_entities(dst, tmp_path)
    rows = {line.split(" - ")[1]: line for line in printed.splitlines() if line.startswith("Chunk(") and " - " in line}
    assert "Points3D:positions" in rows["/view/fusion/clay_cloud"] and "Points3D:positions" in rows["/view/planner/target"]
    assert "Image:buffer" in rows["/view/camera/cam0/color"] and "Image:buffer" in rows["/view/camera/cam1/depth"]
    assert any("Transform3D:translation" in line for line in printed.splitlines() if " - /view/tf " in line)


def test_a_viewable_recording_keeps_the_exact_channels_for_replay(router, tmp_path):
    """`record --viewable`: Foxglove channels beside the msgpack ones; the project's readers skip them."""
    from sculptbot.apps.viewable import Viewable
    from sculptbot.runtime.recorder import Recorder
    from sculptbot.runtime.recording_index import RecordingIndex
    path = tmp_path / "viewable.mcap"
    with Bus(router) as bus:
        rec = Recorder(bus, str(path), derive=Viewable())
        rec.start()
        pub_cloud = bus.publisher("fusion/clay_cloud", PointCloud)
        pub_frame = bus.publisher("camera/cam0/frames", CameraFrame)
        time.sleep(0.5)
        for _ in range(3):
            pub_cloud.put(PointCloud(points=CLOUD))
            pub_frame.put(frame())
            time.sleep(0.1)
        time.sleep(0.5)
        stats = rec.stop()
    records = list(RecordingReader(str(path)).messages())
    exact = [r for r in records if r.encoding == MESSAGE_ENCODING]
    viewable = [r for r in records if r.encoding != MESSAGE_ENCODING]
    assert {r.topic for r in exact} >= {"fusion/clay_cloud", "camera/cam0/frames"}
    assert {r.topic for r in viewable} == {"/view/fusion/clay_cloud", "/view/camera/cam0/color", "/view/camera/cam0/depth",
                                           "/view/camera/cam0/calibration"}
    assert {r.schema for r in viewable} == {"foxglove.PointCloud", "foxglove.RawImage", "foxglove.CameraCalibration"}
    assert stats["viewable"] == len(viewable) == 12 and stats["viewable_failed"] == 0   # 3 rounds: a cloud and a frame's 3 each
    assert stats["written"] == len(exact)  # the exact channels are counted as before
    index = RecordingIndex.read(str(path))
    assert "/view/fusion/clay_cloud" not in index.topics and len(index.messages("fusion/clay_cloud")) == 3


NODE_DIR = os.path.join(ROOT, "tests", "node")


def _node_client() -> list[str]:
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        pytest.skip("node and npm are not installed: the outside Foxglove client (@foxglove/ws-protocol) needs them")
    if not os.path.isdir(os.path.join(NODE_DIR, "node_modules", "@foxglove", "ws-protocol")):
        r = subprocess.run([npm, "install", "--no-audit", "--no-fund", "--loglevel", "error"], cwd=NODE_DIR,
                           capture_output=True, text=True, timeout=300)
        if r.returncode != 0:
            pytest.skip(f"npm could not install @foxglove/ws-protocol (no registry?): {r.stderr[-500:]}")
    return [node, os.path.join(NODE_DIR, "foxglove_client.cjs")]


def test_the_live_viewer_serves_a_foxglove_client(router):
    """The viewer service on the bus; the client of @foxglove/ws-protocol (Foxglove's protocol library) subscribes
    and receives a point cloud and an image of the right sizes."""
    from sculptbot.runtime.live import run_live
    from services.viewer.service import ViewerService
    client = _node_client()
    viewer = ViewerService(ViewerService.Config(port=0, cameras=["cam0"], predict=False))
    stop = threading.Event()
    thread = threading.Thread(target=run_live, args=(viewer, router, stop, False), daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 30
        while viewer.sink is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert viewer.sink is not None, "the viewer did not start"
        url = f"ws://127.0.0.1:{viewer.sink.port}"
        proc = subprocess.Popen([*client, url, "40", "/view/fusion/clay_cloud", "/view/camera/cam0/color"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        with Bus(router) as bus:
            pub_cloud = bus.publisher("fusion/clay_cloud", PointCloud)
            pub_frame = bus.publisher("camera/cam0/frames", CameraFrame)
            n = 0
            while proc.poll() is None and n < 150:  # Foxglove keeps no history: publish until it has both
                n += 1
                pub_cloud.put(PointCloud(points=CLOUD))
                pub_frame.put(frame(n=n))
                time.sleep(0.2)
        out, err = proc.communicate(timeout=60)
    finally:
        stop.set()
        thread.join(20)
    assert proc.returncode == 0, out + err
    got = json.loads(out)["got"]
    cloud, image = got["/view/fusion/clay_cloud"], got["/view/camera/cam0/color"]
    assert (cloud["schemaName"], cloud["encoding"]) == ("foxglove.PointCloud", "protobuf")
    assert (image["schemaName"], image["encoding"]) == ("foxglove.RawImage", "protobuf")
    assert 12 * N <= cloud["bytes"] <= 12 * N + 512  # N points of x, y, z float32, plus the message's fields
    assert W * H * 3 <= image["bytes"] <= W * H * 3 + 512


def test_the_committed_foxglove_layout_is_current():
    """services/viewer/layout.json is what `python -m services.viewer.layout` writes (from foxglove-sdk's
    layout classes): the viewer's topics, a 3D panel, four image panels and the CD plot."""
    from services.viewer.layout import LAYOUT_PATH, render
    with open(LAYOUT_PATH) as f:
        assert f.read() == render(), "run `python -m services.viewer.layout`"
    text = render()
    for topic in ("/view/fusion/clay_cloud", "/view/planner/target", "/view/model/predicted_cloud", "/view/planner/grasp",
                  "/view/camera/cam3/color", "/view/sculpt/cd.observed_cd", "/view/planner/step.predicted_cd"):
        assert topic in text, topic
    assert text.count('"panelType": "Image"') == 4 and '"panelType": "ThreeDee"' in text


def test_the_viewer_is_a_service_kind_a_launch_file_can_start():
    from sculptbot.runtime.launch import check_services, plan, validate
    doc = validate({"services": [{"kind": "viewer", "config": {"host": "0.0.0.0", "port": 8765, "images": False}}]})
    assert check_services(doc) == []
    assert any("viewer" in e.cmd and "--config-json" in e.cmd for e in plan(doc))
    bad = validate({"services": [{"kind": "viewer", "config": {"prot": 8765}}]})
    assert "unknown config keys ['prot']" in check_services(bad)[0]


def test_a_failed_export_names_the_problem_and_leaves_no_file(tmp_path):
    bad, out = tmp_path / "notes.mcap", tmp_path / "view.mcap"
    bad.write_text("not a recording")
    r = subprocess.run([os.sys.executable, "-m", "sculptbot", "recordings", "export", "--foxglove", str(bad), "-o",
                        str(out)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "not an MCAP recording" in r.stderr and "Traceback" not in r.stderr
    assert not out.exists() and not (tmp_path / "view.mcap.part").exists()


def test_the_bridge_decodes_only_what_it_can_draw():
    """A viewable recorder decodes every payload it is offered: topics and traces the bridge draws nothing
    from (clay states, renders, scores, heartbeats) are skipped before decoding."""
    from services.viewer.bridge import Bridge
    wanted = ["camera/cam2/frames", "fusion/clay_cloud", "planner/state", "arm/state", "_trace/planner/plan",
              "_trace/model/predict", "_trace/fusion/calibration"]
    skipped = ["world/state", "_trace/world/render", "_trace/model/score", "_heartbeat/arm/1", "_info/fusion/1",
               "fusion/scene_cloud", "camera/trigger"]
    assert [t for t in wanted if Bridge.wants(t)] == wanted
    assert [t for t in skipped if Bridge.wants(t)] == []
