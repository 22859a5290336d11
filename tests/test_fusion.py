"""Fusion on rendered frames of the simulated cell: accuracy against the clay's ground truth, determinism,
capture-round synchronisation and bad input, through the service Harness (no bus) and once live."""
from __future__ import annotations

import dataclasses
import logging
import threading
import time

import numpy as np
import pytest
from scipy.spatial import cKDTree

from sculptbot.runtime.bus import Bus
from sculptbot.runtime.messages import encode_body
from sculptbot.interfaces import CameraFrame, PointCloud, Tick
from sculptbot.runtime.service import Harness
from sculptbot.runtime.live import run_live
from services.fusion import DEFAULT_CALIBRATION, calibrate
from services.fusion.pipeline import FusionError, Params, View, fuse
from services.fusion.service import FusionService
from services.world import render, scene

CAMS = scene.default_cameras()
CALIBRATED = calibrate.load(DEFAULT_CALIBRATION)  # what `sculptbot calibrate` wrote for the simulated cell
S = 1_000_000_000  # ns per s


def render_round(particles, spacing, seed=0):
    state = scene.SceneState(particles=particles, particle_radius=spacing / 2)
    return {c.name: render.render(state, c, seed=seed * 10 + i) for i, c in enumerate(CAMS)}


def views_of(images, poses=CALIBRATED):
    return [View(c.name, *images[c.name], c.intrinsics, 0.001, poses[c.name]) for c in CAMS]


def accuracy_mm(cloud, truth):
    """Mean nearest-neighbour distance fused -> true surface and true surface -> fused, in mm."""
    return (cKDTree(truth).query(cloud)[0].mean() * 1000, cKDTree(cloud).query(truth)[0].mean() * 1000)


@pytest.fixture(scope="module")
def clay_states():
    """(name, particles, true surface) for the start shape and after each of two seeded random grasps."""
    from services.world.clay import ClaySim
    sim = ClaySim("default", threads=1)
    out = [("start", sim.particles(), sim.surface_points(4096, seed=0))]
    rng = np.random.default_rng(7)
    for g in range(2):  # the paper's action ranges; z above the stage top, where the fingers can go
        action = [rng.uniform(0.55, 0.63), rng.uniform(-0.035, 0.035), rng.uniform(0.2285, 0.25),
                  rng.uniform(-90, 90), rng.uniform(0.005, 0.05)]
        sim.squeeze(*action)
        out.append((f"grasp {g + 1}", sim.particles(), sim.surface_points(4096, seed=0)))
    return out, sim.cfg.spacing


@pytest.fixture(scope="module")
def start_images(clay_states):
    states, spacing = clay_states
    return render_round(states[0][1], spacing)


def frames_of(images, frame, capture_ns=0, **changes):
    out = {}
    for c in CAMS:
        color, depth = images[c.name]
        out[c.name] = CameraFrame(camera=c.name, frame=frame, capture_ns=capture_ns, intrinsics=c.intrinsics,
                                  color=color, depth_mm=depth, serial="sim")
        if c.name in changes:
            out[c.name] = dataclasses.replace(out[c.name], **changes[c.name])
    return out


def harness(**config):
    return Harness(FusionService.from_config_dict(config))


def send_round(h, frames, at_ns, skip=()):
    """Deliver a round's frames 10 ms apart; return what was published."""
    out = []
    for i, (cam, f) in enumerate(sorted(frames.items())):
        if cam not in skip:
            out += h.send(f"frames/{cam}", f, at_ns=at_ns + i * 10_000_000)
    return out


# ------------------------------------------------------------------------------------------ accuracy

def test_fused_cloud_matches_the_true_surface_within_2_mm(clay_states):
    states, spacing = clay_states
    for i, (name, particles, truth) in enumerate(states):
        cloud = fuse(views_of(render_round(particles, spacing, seed=i)), Params()).points
        to_true, from_true = accuracy_mm(cloud, truth)
        print(f"{name}: fused -> true {to_true:.2f} mm, true -> fused {from_true:.2f} mm")
        assert (to_true + from_true) / 2 <= 2.0, name
        assert max(to_true, from_true) <= 2.5, name


def test_exactly_2048_distinct_points_on_the_stage(start_images):
    cloud = fuse(views_of(start_images), Params()).points
    assert cloud.shape == (2048, 3) and cloud.dtype == np.float32
    assert len(np.unique(cloud, axis=0)) == 2048  # no point drawn twice
    r = np.hypot(cloud[:, 0] - 0.6, cloud[:, 1])
    assert r.max() < 0.035 and cloud[:, 2].min() >= scene.STAGE_TOP - 1e-6 and cloud[:, 2].max() < 0.26
    _, counts = np.unique(cloud[:, 2], return_counts=True)
    assert counts.max() > 100  # the base plane (one height) closes the shell


def test_same_input_same_bytes_and_the_seed_only_moves_the_sample(start_images):
    a, b = (fuse(views_of(start_images), Params()).points for _ in range(2))
    assert a.tobytes() == b.tobytes()
    c = fuse(views_of(start_images), Params(seed=5)).points
    assert c.tobytes() != a.tobytes()
    assert cKDTree(a).query(c)[0].mean() < 0.0015  # another sample of the same surface


# ------------------------------------------------------------------------------------------ service

def test_a_complete_round_gives_one_cloud_with_its_frame_numbers(start_images):
    h = harness()
    out = send_round(h, frames_of(start_images, 7), at_ns=S)
    assert [name for name, _ in out] == ["clay_cloud"]
    cloud = out[0][1]
    assert cloud.status == "ok" and cloud.flags == [] and cloud.points.shape == (2048, 3)
    assert cloud.source_frames == {c.name: 7 for c in CAMS} and cloud.frame_id == "robot"
    np.testing.assert_array_equal(cloud.points, fuse(views_of(start_images), Params()).points)
    assert h.service.health()[0] == "running"


def test_service_output_is_byte_identical_across_runs(start_images):
    bodies = []
    for _ in range(2):
        h = harness(publish_scene=True)
        out = send_round(h, frames_of(start_images, 1), at_ns=S)
        bodies.append([(name, encode_body(msg)) for name, msg in out])
    assert [n for n, _ in bodies[0]] == ["clay_cloud", "scene_cloud"]
    assert bodies[0] == bodies[1]


def test_a_missing_camera_times_out_in_event_time_and_is_flagged(start_images):
    h = harness(round_timeout_s=1.0)
    assert send_round(h, frames_of(start_images, 3), at_ns=S, skip=("cam2",)) == []
    assert h.send("trigger", Tick(count=4, value=0.0), at_ns=int(1.5 * S)) == []  # before the deadline
    out = h.send("trigger", Tick(count=5, value=0.0), at_ns=int(2.1 * S))  # event time passes it
    cloud = out[0][1]
    assert cloud.status == "ok" and cloud.flags == ["missing:cam2"]
    assert cloud.source_frames == {"cam0": 3, "cam1": 3, "cam3": 3}
    assert cloud.points.shape == (2048, 3)
    state, details = h.service.health()
    assert state == "degraded" and "missing:cam2" in details["problem"]


def test_a_late_frame_of_a_closed_round_is_never_mixed_into_a_later_one(start_images):
    h = harness(round_timeout_s=1.0)
    send_round(h, frames_of(start_images, 1), at_ns=S, skip=("cam3",))
    late = frames_of(start_images, 1)["cam3"]
    out = h.send("frames/cam3", late, at_ns=int(2.5 * S))  # after the deadline: closes round 1 first ...
    assert len(out) == 1 and out[0][1].flags == ["missing:cam3"]
    assert h.service.stats["stale_frames"] == 1  # ... then is dropped as stale
    out = send_round(h, frames_of(start_images, 2), at_ns=3 * S)
    assert out[0][1].source_frames == {c.name: 2 for c in CAMS} and out[0][1].flags == []
    assert h.send("frames/cam0", frames_of(start_images, 1)["cam0"], at_ns=4 * S) == []
    assert h.service.stats["stale_frames"] == 2


def restart_logs(caplog) -> dict[str, list[str]]:
    said = {"warning": [], "info": []}
    for r in caplog.records:
        if "frame numbers restarted" in r.getMessage() and r.levelname.lower() in said:
            said[r.levelname.lower()].append(r.getMessage())
    return said


def test_a_restarted_trigger_count_is_not_taken_for_stale_frames(start_images, caplog):
    caplog.set_level(logging.INFO)
    h = harness()
    assert send_round(h, frames_of(start_images, 40, capture_ns=S), at_ns=S)[0][1].source_frames["cam0"] == 40
    assert send_round(h, frames_of(start_images, 39, capture_ns=S), at_ns=2 * S) == []  # old: stale
    out = send_round(h, frames_of(start_images, 1, capture_ns=10 * S), at_ns=10 * S)  # new capture, count reset
    assert out[0][1].status == "ok" and out[0][1].source_frames == {c.name: 1 for c in CAMS}
    assert len(restart_logs(caplog)["warning"]) == 1   # no trigger said so: worth a warning


def test_a_restart_the_trigger_announced_is_said_as_info(start_images, caplog):
    """A cell's reset counts its rounds from 1 again and triggers round 1 first (sculptbot/apps/local_cell.py
    reset, as every new session does): each episode of `collect` warned "frame numbers restarted"."""
    caplog.set_level(logging.INFO)
    h = harness()
    send_round(h, frames_of(start_images, 40, capture_ns=S), at_ns=S)
    h.send("trigger", Tick(count=1, value=0.0), at_ns=10 * S - 1)
    out = send_round(h, frames_of(start_images, 1, capture_ns=10 * S), at_ns=10 * S)
    assert out[0][1].status == "ok" and out[0][1].source_frames == {c.name: 1 for c in CAMS}
    said = restart_logs(caplog)
    assert said["warning"] == [] and len(said["info"]) == 1


def test_a_frame_captured_long_before_the_others_is_left_out_as_stale(start_images):
    h = harness()
    frames = frames_of(start_images, 4, capture_ns=10 * S, cam1={"capture_ns": 8 * S})
    cloud = send_round(h, frames, at_ns=10 * S)[0][1]
    assert cloud.flags == ["stale:cam1"] and "cam1" not in cloud.source_frames


def test_a_newer_complete_round_closes_an_older_incomplete_one_first(start_images):
    h = harness(round_timeout_s=100.0)
    send_round(h, frames_of(start_images, 1), at_ns=S, skip=("cam0",))
    out = send_round(h, frames_of(start_images, 2), at_ns=2 * S)
    assert [m.source_frames.get("cam1") for _, m in out] == [1, 2]
    assert out[0][1].flags == ["missing:cam0"] and out[1][1].flags == []


def _grey(images):
    return {k: (np.full_like(c, 128), d) for k, (c, d) in images.items()}


@pytest.mark.parametrize("case, match", [
    ("zero_depth_in_every_view", "bad:cam1: depth image is all zero"),
    # (NaN ones are refused at the wire: test_messages)
    ("zero_focal_length_in_all_views_but_one", "1 usable camera(s) ['cam3'], 2 needed (bad:cam0: focal lengths"),
    ("empty_crop", "stage crop is empty"),
    ("no_colour", "colour threshold selects nothing"),
    ("too_few_cameras", "2 needed"),
])
def test_bad_input_gives_an_error_status_and_the_service_keeps_serving(start_images, case, match):
    h = harness(round_timeout_s=1.0)
    frames = frames_of(start_images, 1)
    if case == "zero_depth_in_every_view":
        frames = {k: dataclasses.replace(f, depth_mm=np.zeros((480, 640), np.uint16)) for k, f in frames.items()}
    elif case == "zero_focal_length_in_all_views_but_one":
        for i, cam in enumerate(("cam0", "cam1", "cam2")):
            frames[cam] = dataclasses.replace(frames[cam], intrinsics=dataclasses.replace(CAMS[i].intrinsics, fx=0.0))
    elif case == "empty_crop":  # everything 3 m away: nothing in the stage volume
        frames = {k: dataclasses.replace(f, depth_mm=np.full((480, 640), 3000, np.uint16)) for k, f in frames.items()}
    elif case == "no_colour":
        frames = frames_of(_grey(start_images), 1)
    skip = ("cam0", "cam1", "cam2") if case == "too_few_cameras" else ()
    out = send_round(h, frames, at_ns=S, skip=skip)
    if case == "too_few_cameras":
        out = h.send("trigger", Tick(count=2, value=0.0), at_ns=3 * S)
    assert len(out) == 1
    bad = out[0][1]
    assert bad.status.startswith("error: ") and match in bad.status, bad.status
    assert bad.points.shape == (0, 3)
    assert bad.source_frames == {c.name: 1 for c in CAMS if c.name not in skip}  # the round's waiter finds it
    assert h.service.health()[0] == "degraded" and match in h.service.health()[1]["problem"]
    good = send_round(h, frames_of(start_images, 5), at_ns=5 * S)[-1][1]  # still serving
    assert good.status == "ok" and good.points.shape == (2048, 3)
    assert h.service.health()[0] == "running"


@pytest.mark.parametrize("change, reason", [
    ({"depth_mm": np.zeros((480, 640), np.uint16)}, "depth image is all zero"),
    ({"depth_mm": np.zeros((240, 320), np.uint16)}, "colour (480, 640, 3) and depth (240, 320) are not aligned"),
    ({"intrinsics": dataclasses.replace(CAMS[1].intrinsics, width=320)}, "intrinsics are 320x480"),
])
def test_one_bad_view_is_left_out_and_flagged_and_the_others_are_fused(start_images, change, reason):
    cloud = send_round(harness(), frames_of(start_images, 1, cam1=change), at_ns=S)[0][1]
    assert cloud.status == "ok" and len(cloud.flags) == 1, (cloud.status, cloud.flags)
    assert cloud.flags[0].startswith("bad:cam1: ") and reason in cloud.flags[0]
    assert cloud.source_frames == {"cam0": 1, "cam2": 1, "cam3": 1}
    others = [v for v in views_of(start_images) if v.camera != "cam1"]
    np.testing.assert_array_equal(cloud.points, fuse(others, Params()).points)


@pytest.mark.parametrize("intrinsics", [{"cx": 1e6}, {"fx": 1e-9}])
def test_a_view_that_gives_no_clay_point_is_flagged_empty_and_is_no_source(start_images, intrinsics):
    def blind(i):
        return {"intrinsics": dataclasses.replace(CAMS[i].intrinsics, **intrinsics)}
    cloud = send_round(harness(), frames_of(start_images, 1, cam1=blind(1)), at_ns=S)[0][1]
    assert cloud.status == "ok" and cloud.flags == ["empty:cam1"]
    assert cloud.source_frames == {"cam0": 1, "cam2": 1, "cam3": 1}
    # Fewer than min_cameras views that gave points: an error, naming the empty ones.
    cloud = send_round(harness(), frames_of(start_images, 1, cam0=blind(0), cam1=blind(1), cam2=blind(2)),
                       at_ns=S)[0][1]
    assert cloud.status == "error: 1 usable camera(s) ['cam3'], 2 needed (empty:cam0; empty:cam1; empty:cam2)"
    assert cloud.points.shape == (0, 3)


def test_a_negative_frame_number_or_trigger_count_is_refused_saying_so(start_images):
    h = harness()
    assert send_round(h, frames_of(start_images, -1), at_ns=S) == []
    assert h.runner.errors == 4 and "frame number must be >= 0, got -1" in h.runner.last_error
    assert h.service.stats["refused_frames"] == 4 and h.service.stats["stale_frames"] == 0
    assert h.send("trigger", Tick(count=-1, value=0.0), at_ns=2 * S) == []
    assert h.runner.errors == 5 and "trigger count must be >= 0, got -1" in h.runner.last_error
    good = send_round(h, frames_of(start_images, 0), at_ns=3 * S)[0][1]  # still serving, from round 0
    assert good.status == "ok" and good.source_frames == {c.name: 0 for c in CAMS}


def test_one_frame_far_ahead_in_number_or_capture_time_never_makes_later_rounds_stale(start_images):
    big = 2 ** 63 - 1
    h = harness(round_timeout_s=1.0)
    h.send("trigger", Tick(count=1, value=0.0), at_ns=S)
    send_round(h, frames_of(start_images, 1, capture_ns=S), at_ns=S)
    # A number no trigger asked for: refused.
    assert h.send("frames/cam0", frames_of(start_images, big, capture_ns=big)["cam0"], at_ns=int(1.5 * S)) == []
    assert f"frame {big} from cam0 is {big - 1} rounds ahead of the latest trigger (1)" in h.runner.last_error
    assert h.service.stats["refused_frames"] == 1 and h.runner.errors == 1
    # A round asked for, but only one frame of it arrives, with a clock far ahead: it closes on its own ...
    h.send("trigger", Tick(count=2, value=0.0), at_ns=2 * S)
    h.send("frames/cam0", frames_of(start_images, 2, capture_ns=big)["cam0"], at_ns=2 * S)
    lone = h.send("trigger", Tick(count=3, value=0.0), at_ns=4 * S)[0][1]
    assert lone.status.startswith("error: 1 usable camera(s) ['cam0']") and lone.source_frames == {"cam0": 2}
    out = send_round(h, frames_of(start_images, 3, capture_ns=5 * S), at_ns=5 * S)
    assert [(m.status, m.source_frames) for _, m in out] == [("ok", {c.name: 3 for c in CAMS})]
    # ... and does not hide a new cell session counting from 1 again (the restart rule).
    out = send_round(h, frames_of(start_images, 1, capture_ns=10 * S), at_ns=10 * S)
    assert [(m.status, m.source_frames) for _, m in out] == [("ok", {c.name: 1 for c in CAMS})]
    assert h.service.stats["stale_frames"] == 0


def test_a_lone_frame_no_trigger_asked_for_closes_alone_and_moves_no_bookkeeping(start_images):
    h = harness(round_timeout_s=1.0)  # no trigger heard (free-running cameras): the number is not refused
    send_round(h, frames_of(start_images, 1, capture_ns=S), at_ns=S)
    assert h.send("frames/cam0", frames_of(start_images, 10 ** 12, capture_ns=2 * S)["cam0"], at_ns=2 * S) == []
    round_2 = frames_of(start_images, 2, capture_ns=int(2.5 * S))
    send_round(h, round_2, at_ns=int(2.5 * S), skip=("cam2", "cam3"))
    # cam2 and cam3 deliver late. The lone frame's round times out first; had it moved the last closed round
    # to 10**12, round 2 would be taken for a restart, fused half and then again from the late frames.
    out = send_round(h, round_2, at_ns=int(3.2 * S), skip=("cam0", "cam1"))
    assert [m.source_frames for _, m in out] == [{"cam0": 10 ** 12}, {c.name: 2 for c in CAMS}]
    assert out[0][1].status.startswith("error: 1 usable camera(s) ['cam0'], 2 needed")
    assert out[1][1].status == "ok" and out[1][1].flags == []
    assert h.service.last_closed == 2 and h.service.stats["stale_frames"] == 0


def test_config_without_a_pose_for_a_camera_is_refused(tmp_path):
    path = tmp_path / "cal.yaml"
    calibrate.save(str(path), {"cam0": calibrate.Registration(np.eye(4), 1.0, 0.0, 100)})
    with pytest.raises(FusionError, match="no calibrated pose"):
        FusionService.from_config_dict({"calibration": str(path)})
    service = FusionService.from_config_dict({"calibration": str(path), "cameras": ["cam0"]})
    assert service.config.poses["cam0"] == np.eye(4).tolist()  # kept in the config: replay needs no file


def test_live_round_over_the_bus(router, start_images):
    service = FusionService.from_config_dict({})
    stop = threading.Event()
    live = threading.Thread(target=run_live, args=(service, router, stop), kwargs={"install_signals": False})
    live.start()
    got, done = [], threading.Event()
    try:
        with Bus(router) as bus:
            bus.subscribe("fusion/clay_cloud", lambda m: (got.append(m), m.status == "ok" and done.set()),
                          PointCloud)
            pubs = {c.name: bus.publisher(f"camera/{c.name}/frames", CameraFrame) for c in CAMS}
            frames = frames_of(start_images, 9)
            for attempt in range(20):  # until the service's subscriptions have reached the router
                for cam, f in frames.items():
                    pubs[cam].put(dataclasses.replace(f, frame=9 + attempt))
                if done.wait(1.0):
                    break
    finally:
        stop.set()
        live.join(10)
    assert done.is_set() and got[-1].status == "ok" and got[-1].points.shape == (2048, 3)


def test_replay_check_reproduces_the_recorded_clouds(router, start_images, tmp_path):
    """Record a live fusion service through a complete round, a round missing a camera (closed by event
    time) and a late stale frame, then `replay --check fusion` re-executes it: byte-identical clouds."""
    from sculptbot.apps.commands.replay import render_check
    from sculptbot.runtime.replay import check
    from tests.conftest import ROOT, start, stop
    from tests.test_recorder import start_recorder, stop_recorder, wait_live
    path = tmp_path / "fusion.mcap"
    rec = start_recorder(router, path)
    proc = start(router, "run", "fusion", "--set", "round_timeout_s=1.0", cwd=ROOT)
    clouds, arrived = [], threading.Semaphore(0)
    try:
        wait_live(router, "fusion")
        with Bus(router) as bus:
            bus.subscribe("fusion/clay_cloud", lambda m: (clouds.append(m), arrived.release()), PointCloud)
            pubs = {c.name: bus.publisher(f"camera/{c.name}/frames", CameraFrame) for c in CAMS}
            trigger = bus.publisher("camera/trigger", Tick)
            time.sleep(0.5)
            for cam, f in frames_of(start_images, 1).items():
                pubs[cam].put(f)
            assert arrived.acquire(timeout=20)
            for cam, f in frames_of(start_images, 2).items():
                if cam != "cam2":
                    pubs[cam].put(f)
            time.sleep(1.2)
            trigger.put(Tick(count=3, value=0.0))  # event time passes round 2's deadline
            assert arrived.acquire(timeout=20)
            pubs["cam2"].put(frames_of(start_images, 2)["cam2"])  # late: dropped as stale
            for cam, f in frames_of(start_images, 3).items():
                pubs[cam].put(f)
            assert arrived.acquire(timeout=20)
            time.sleep(1.5)  # the recorder has the last cloud
    finally:
        stop(proc)
        stop_recorder(rec)
    assert [c.flags for c in clouds] == [[], ["missing:cam2"], []]
    result = check(str(path), ["fusion"])
    lines = render_check(result)
    assert result.rc == 0, "\n".join(lines)
    assert any(line.startswith("OK fusion") for line in lines), lines
    # All of it was checked: every frame and trigger fed on its own port, the three clouds compared.
    counts = result.instances[0].counts
    assert counts.outputs == 3 and counts.inputs == 12 + 1 and not counts.skipped, lines


# ------------------------------------------------------------------------------------ compressed frames

def send_compressed(h, frames, at_ns, codecs, skip=(), spoil=None):
    """As send_round, each frame compressed with codecs ("zstd", "jpeg"); spoil(cam, msg) may damage one."""
    from sculptbot.interfaces.frames import compress_frame
    out = []
    for i, (cam, f) in enumerate(sorted(frames.items())):
        if cam not in skip:
            msg = compress_frame(f, *codecs)
            out += h.send(f"compressed/{cam}", spoil(cam, msg) if spoil else msg, at_ns=at_ns + i * 10_000_000)
    return out


def test_lossless_compressed_frames_fuse_to_the_same_cloud_and_jpeg_colour_to_nearly_it(start_images):
    raw = send_round(harness(), frames_of(start_images, 3), at_ns=S)[0][1]
    for codecs in (("zstd", "zstd"), ("png", "zstd")):
        got = send_compressed(harness(), frames_of(start_images, 3), S, codecs)
        assert [n for n, _ in got] == ["clay_cloud"], codecs
        assert got[0][1].points.tobytes() == raw.points.tobytes() and got[0][1].source_frames == raw.source_frames
    jpeg = send_compressed(harness(), frames_of(start_images, 3), S, ("zstd", "jpeg"))[0][1]
    assert jpeg.status == "ok" and jpeg.points.shape == (2048, 3)
    there, back = cKDTree(raw.points).query(jpeg.points)[0], cKDTree(jpeg.points).query(raw.points)[0]
    assert (there.mean() + back.mean()) / 2 < 0.0015         # another sample of the same surface


def test_a_compressed_frame_that_does_not_decode_is_refused_and_the_round_goes_on(start_images):
    h = harness(round_timeout_s=1.0)

    def spoil(cam, msg):
        return dataclasses.replace(msg, depth=msg.depth[:100]) if cam == "cam2" else msg
    out = send_compressed(h, frames_of(start_images, 1), S, ("zstd", "jpeg"), spoil=spoil)
    assert out == [] and h.runner.errors == 1                 # refused: logged and counted, no cloud yet
    assert "from cam2" in h.runner.last_error and "depth" in h.runner.last_error
    out = h.send("trigger", Tick(count=2, value=0.0), at_ns=3 * S)  # the round times out without cam2
    assert out[0][1].status == "ok" and "missing:cam2" in out[0][1].flags
    good = send_compressed(h, frames_of(start_images, 5), 5 * S, ("zstd", "zstd"))[-1][1]
    assert good.status == "ok" and good.flags == []


def test_a_calibration_file_fusion_cannot_use_is_refused_by_its_config_naming_file_camera_and_key(tmp_path):
    """Checked where `up --dry-run` sees it (the Config), not once the service starts: a file that does not
    parse, is not a mapping, has a camera without a pose or a pose of the wrong shape, or lacks a configured
    camera. A file not there yet is said and refused at start (exit 2)."""
    def refused(text, *expected):
        path = tmp_path / f"cal{len(list(tmp_path.iterdir()))}.yaml"
        path.write_text(text)
        with pytest.raises(FusionError) as caught:
            FusionService.check_config({"calibration": str(path)})
        for part in (str(path), *expected):
            assert part in str(caught.value), (part, str(caught.value))
    refused("cameras: [a, b\n", "not valid YAML (line 2")
    refused("- cam0\n- cam1\n", "must be a mapping", "got list")
    refused("cameras: [cam0]\n", "`cameras` must map")
    refused("cameras:\n  cam0: {fitness: 1}\n", "camera 'cam0'", "pose_robot_camera")
    refused("cameras:\n  cam0: {pose_robot_camera: [[1, 0], [0, 1]]}\n", "camera 'cam0'", "no valid 4x4 pose")
    refused("cameras:\n  cam0: {pose_robot_camera: [[1, 0, 0, a], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}\n",
            "camera 'cam0'", "4 rows of 4 numbers")
    two = tmp_path / "two.yaml"
    calibrate.save(str(two), {c: calibrate.Registration(CALIBRATED[c], 1.0, 0.0, 100) for c in ("cam0", "cam1")})
    with pytest.raises(FusionError, match=r"no calibrated pose for \['cam2', 'cam3'\] \(calibration .*two.yaml"):
        FusionService.check_config({"calibration": str(two)})
    absent = tmp_path / "absent.yaml"
    assert FusionService.check_config({"calibration": str(absent)}).poses is None   # said, not refused ...
    with pytest.raises(FusionError, match=f"calibration {absent}: no such file"):
        FusionService.from_config_dict({"calibration": str(absent)})                # ... until it starts


def test_a_pose_that_is_not_rigid_is_refused_in_a_file_and_inline():
    """A scaled, sheared or mirrored matrix, or one whose last row is not [0, 0, 0, 1], is no camera pose:
    accepted, it fused every camera's points to the wrong size or place."""
    import re
    good = CALIBRATED["cam0"]
    shear = good.copy()
    shear[0, 1] += 0.01
    mirrored = good @ np.diag([1.0, 1.0, -1.0, 1.0])
    last_row = good.copy()
    last_row[3] = [0, 0, 0, 2]
    millimetres = good.copy()
    millimetres[:3, 3] *= 1000
    for bad, why in ((np.diag([2.0, 2.0, 2.0, 1.0]), "not a rotation"), (shear, "not a rotation"),
                     (mirrored, "not a rotation"), (last_row, "last row must be [0, 0, 0, 1]"),
                     (millimetres, "millimetres")):
        poses = {c: CALIBRATED[c].tolist() for c in CALIBRATED} | {"cam1": bad.tolist()}
        with pytest.raises(FusionError, match=r"camera 'cam1': pose_robot_camera: .*" + re.escape(why)):
            FusionService.check_config({"poses": poses})
    nearly = good.copy()
    nearly[:3, :3] = np.round(nearly[:3, :3], 4)   # typed by hand to 4 decimals: still a rotation
    FusionService.check_config({"poses": {c: CALIBRATED[c].tolist() for c in CALIBRATED} | {"cam0": nearly.tolist()}})


def test_fusion_config_values_are_checked_by_type_and_range():
    for values, match in (({"cameras": []}, "cameras must be a list of one or more"),
                          ({"cameras": ["cam0", "cam0"]}, r"\['cam0'\] named more than once"),
                          ({"cameras": ["cam 0"]}, "is not a camera name"),
                          ({"round_timeout_s": 0}, "round_timeout_s must be more than 0"),
                          ({"max_skew_s": -1}, "max_skew_s must be at least 0"),
                          ({"min_cameras": 0}, "min_cameras must be at least 1"),
                          ({"max_pending": 0}, "max_pending must be at least 1"),
                          ({"voxel": 0}, "voxel must be more than 0"),
                          ({"voxel": 1.5}, "voxel must be at most 0.01"),
                          ({"n_points": 10}, "n_points must be at least 64"),
                          ({"seed": -1}, "seed must be at least 0"),
                          ({"lab_min": [None, None]}, r"lab_min must be \[L, a, b\]"),
                          ({"lab_max": [None, "x", None]}, r"lab_max must be \[L, a, b\]"),
                          ({"lab_min": [None, 0, None], "lab_max": [None, -5, None]}, "the a bounds select no colour"),
                          ({"trigger_topic": "camera/**"}, "trigger_topic must be a topic")):
        with pytest.raises(ValueError, match=match):
            FusionService.check_config(values)
