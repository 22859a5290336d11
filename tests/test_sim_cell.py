"""The simulated cell end to end over real processes: `sculptbot up` starts the world, the arm, four
cameras and fusion; `sculptbot arm grasp` squeezes the simulated clay through the real franky client;
frames before and after show the change and the recorder has all of it; `sculptbot collect random`
gathers transitions over the same running cell and resumes where it stopped."""
from __future__ import annotations

import os
import random
import signal
import subprocess
import time

import numpy as np
import pytest
import yaml

from sculptbot.runtime.bus import BusConfig
from sculptbot.apps.cell import Cell
from sculptbot.runtime.recordings import iter_messages
from tests.conftest import ROOT, free_port, sculptbot_cmd, stop

pytestmark = pytest.mark.slow


def _launch_file(tmp_path, port: int, robot_host: str) -> str:
    with open(os.path.join(ROOT, "launch", "sim.yaml")) as fh:
        launch = yaml.safe_load(fh)
    launch["robot"] = f"simcell{port}"
    launch["router"]["listen"] = [f"tcp/127.0.0.1:{port}"]
    for entry in launch["services"]:
        if entry["kind"] == "world":
            entry["config"].update(robot_host=robot_host, fidelity="fast")
        if entry["kind"] == "arm":
            entry["config"]["host"] = robot_host
    path = tmp_path / "sim.yaml"
    path.write_text(yaml.safe_dump(launch))
    return str(path)


@pytest.fixture(scope="module")
def sim_cell(tmp_path_factory):
    """A running simulated cell (fast clay fidelity) on a free port and a random robot address."""
    tmp_path = tmp_path_factory.mktemp("cell")
    port = free_port()
    robot_host = f"127.{random.randint(1, 250)}.{random.randint(1, 250)}.{random.randint(2, 250)}"
    cfg = BusConfig(robot=f"simcell{port}", connect=[f"tcp/127.0.0.1:{port}"])
    up = subprocess.Popen(sculptbot_cmd("up", _launch_file(tmp_path, port, robot_host)), start_new_session=True,
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        with Cell(cfg) as cell:
            cell.wait_for(["world", "arm", "fusion", "model", "planner", "cam0", "cam1", "cam2", "cam3"],
                          timeout=300)
        yield cfg, tmp_path
    finally:
        os.killpg(up.pid, signal.SIGINT)
        stop(up, timeout=40)


def test_grasp_through_franky_squeezes_the_clay_and_everything_is_recorded(sim_cell):
    cfg, tmp_path = sim_cell
    recording = str(tmp_path / "cell.mcap")
    recorder = subprocess.Popen(sculptbot_cmd("record", "-o", recording, *cfg.to_args()),
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        with Cell(cfg) as cell:
            cell.wait_for(["recorder"], timeout=60)
            time.sleep(1.0)
            cell.reset()
            before = cell.capture(timeout=120)
            grasp = subprocess.run(sculptbot_cmd("arm", "grasp", "0.6", "0.0", "0.2", "0.0", "0.012",
                                                 "--timeout", "180", *cfg.to_args()),
                                   capture_output=True, text=True, timeout=240)
            assert grasp.returncode == 0, grasp.stdout + grasp.stderr
            gt = cell.ground_truth(surface_points=512)
            after = cell.capture(timeout=120)
            time.sleep(2.0)
    finally:
        recorder.send_signal(signal.SIGINT)
        recorder.wait(30)
    assert gt.grasps == 1
    # Closing along x to 12 mm: the clay's neck along x is now about that wide (it was 60 mm).
    band = np.abs(gt.particles[:, 1]) < 0.003
    assert np.ptp(gt.particles[band, 0]) < 0.012 + 0.006
    for cam in before:
        b, a = before[cam].depth_mm.astype(int), after[cam].depth_mm.astype(int)
        valid = (a > 0) & (b > 0)
        assert np.mean(np.abs(a - b)[valid] > 4) > 0.002, f"{cam} saw no change"
    topics = {}
    for rec in iter_messages(recording):
        topics[rec.topic] = topics.get(rec.topic, 0) + 1
    for cam in ("cam0", "cam1", "cam2", "cam3"):
        assert topics.get(f"camera/{cam}/frames", 0) >= 2
    assert topics.get("fusion/clay_cloud", 0) >= 2
    assert topics.get("world/squeezes") == 1
    assert topics.get("arm/state", 0) > 5
    assert topics.get("_trace/arm/grasp", 0) == 2  # the grasp request and its reply


def test_collect_random_over_the_running_cell_and_resume(sim_cell):
    cfg, tmp_path = sim_cell
    out = str(tmp_path / "random.npz")
    args = ["collect", "random", "--trajectories", "1", "--grasps", "2", "--out", out, "--seed", "3",
            "--recordings", str(tmp_path), "--no-progress", *cfg.to_args()]
    run = subprocess.run(sculptbot_cmd(*args), capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout + run.stderr
    with np.load(out) as z:
        assert z["states"].shape == (2, 2048, 3) and z["next_states"].shape == (2, 2048, 3)
        assert list(z["trajectory"]) == [0, 0] and list(z["step"]) == [0, 1]
        np.testing.assert_allclose(z["actions"][:, :2], z["requested"][:, :2], atol=3e-3, rtol=0)  # metres
        np.testing.assert_allclose(z["actions"][:, 3], z["requested"][:, 3], atol=0.5, rtol=0)  # degrees
        # Step 1 starts from where step 0 ended.
        np.testing.assert_array_equal(z["states"][1], z["next_states"][0])
        for fused, true in ((z["states"][0], z["gt_states"][0]), (z["next_states"][1], z["gt_next"][1])):
            from scipy.spatial import cKDTree
            err = (cKDTree(true).query(fused)[0].mean() + cKDTree(fused).query(true)[0].mean()) / 2
            # Fusion's own accuracy target (2 mm) is tested in test_fusion at the default clay fidelity; this
            # cell runs the coarser fast fidelity, whose surface sample is rougher.
            assert err < 0.003, f"fused cloud {1000 * err:.2f} mm from the true surface"
    again = subprocess.run(sculptbot_cmd(*args), capture_output=True, text=True, timeout=120)
    assert again.returncode == 0 and "1 of 1 trajectories already" in again.stdout
    assert any(f.startswith("collect-random-") and f.endswith(".mcap") for f in os.listdir(tmp_path))


def test_sculpt_loop_plans_grasps_and_logs_the_cd(sim_cell):
    cfg, tmp_path = sim_cell
    # Without --no-check it ends with `replay --check fusion model planner` on its own recording.
    run = subprocess.run(sculptbot_cmd("sculpt", "--target", "X", "--planner", "random", "--max-grasps", "1",
                                       "--out", str(tmp_path), "--recording", str(tmp_path / "sculpt.mcap"),
                                       *cfg.to_args()), capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "OK fusion" in run.stdout and "OK model" in run.stdout and "OK planner" in run.stdout
    import json
    with open(tmp_path / "sculpt-X.json") as fh:
        steps = json.load(fh)["steps"]
    assert steps[0]["planner"] == "random" and steps[0]["candidates"] == 2500
    assert steps[0]["executed"] is not None and steps[0]["predicted_cd"] > 0
    assert steps[-1]["stop"] in ("max_grasps", "no_improvement")
    assert os.path.exists(tmp_path / "sculpt-X.png")
    topics = {rec.topic for rec in iter_messages(str(tmp_path / "sculpt.mcap"))}
    assert {"_trace/planner/plan", "_trace/model/score", "_trace/arm/grasp", "planner/use"} <= topics


def test_a_sculpt_whose_recorder_dies_records_the_rest_into_a_new_segment(sim_cell):
    """The recorder killed after the first grasp: sculpt says so, records the rest to sculpt-2.mcap, checks
    both segments, and exits 1 (the record has a gap)."""
    import psutil
    cfg, tmp_path = sim_cell
    out = tmp_path / "segments"
    out.mkdir()
    proc = subprocess.Popen(sculptbot_cmd("sculpt", "--target", "X", "--planner", "random", "--planner-option",
                                          "samples=200", "--max-grasps", "2", "--patience", "5", "--keep-going",
                                          "--out", str(out), "--recording", str(out / "sculpt.mcap"),
                                          *cfg.to_args()), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    try:
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("sculpt: step 0") and "->" in line:
                recorders = [p for p in psutil.Process(proc.pid).children(recursive=True)
                             if "record" in p.cmdline()]
                assert len(recorders) == 1, [p.cmdline() for p in recorders]
                recorders[0].kill()
        proc.wait(600)
    finally:
        if proc.poll() is None:
            proc.kill()
    text = "".join(lines)
    assert proc.returncode == 1, text
    assert "WARNING: the recorder of" in text and f"recording the rest of the run to {out / 'sculpt-2.mcap'}" in text
    assert "(2 segments: the recorder was restarted)" in text and "OK planner" in text, text
    assert "the run's record has a gap" in text, text
    assert "2 grasps" in text, text


def test_a_planner_restarted_without_its_kept_choice_is_switched_back(sim_cell):
    """The custodian and the planner killed together: the new planner starts with its configured default,
    the Cell notices (another instance planning otherwise), says so, puts the choice back and plans again.
    A world that comes back with the start cylinder after squeezed clay is said too."""
    import psutil
    from sculptbot.interfaces import ClayState
    from sculptbot.runtime.messages import Header
    from services.planner.targets import load_target
    cfg, _ = sim_cell
    with Cell(cfg) as cell:
        cell.use_planner("random", {"samples": 60})
        cloud, _ = cell.observe()
        first = cell.plan(cloud.points, load_target("cylinder"), step=0, seed=0)
        assert first.planner == "random" and not cell.state_lost
        victims = [p for p in psutil.process_iter(["cmdline"]) if cfg.robot in " ".join(p.info["cmdline"] or [])
                   and ("custodian" in (p.info["cmdline"] or []) or "planner" in (p.info["cmdline"] or []))]
        assert len(victims) == 2, [p.info["cmdline"] for p in victims]
        old = {i for s, i in cell.bus.live_services() if s == "planner"}
        for p in victims:
            p.kill()
        deadline = time.monotonic() + 120
        while not ({i for s, i in cell.bus.live_services() if s == "planner"} - old) or \
                "custodian" not in {s for s, _ in cell.bus.live_services()}:
            assert time.monotonic() < deadline, "the planner and the custodian did not come back"
            time.sleep(0.2)
        again = cell.plan(cloud.points, load_target("cylinder"), step=1, seed=0)
        assert again.planner == "random" and again.candidates == 60, again
        assert len(cell.state_lost) == 1 and "the planner restarted as 'geometric', not 'random'" in cell.state_lost[0]
        with Cell(cfg) as other:   # a live `planner use` from another terminal is the user's: never undone
            other.use_planner("geometric")
        third = cell.plan(cloud.points, load_target("cylinder"), step=2, seed=0)
        assert third.planner == "geometric" and len(cell.state_lost) == 1, cell.state_lost

        world = lambda source, grasps: ClayState(fidelity="fast", x=np.zeros((1, 3), np.float32), v=np.zeros((1, 3), np.float32),
                                                 C=np.zeros((1, 3, 3), np.float32), b=np.zeros((1, 3, 3), np.float32),
                                                 sim_grasps=grasps, grasps=grasps).with_header(Header(source, 0, 0))
        cell._clay = None
        for state in (world("w1", 0), world("w1", 3), world("w2", 3), world("w3", 0)):
            cell._on_clay(state)   # w2: restored, w3: came back with the start cylinder
        assert len(cell.state_lost) == 2 and "3 grasps of squeezed clay are gone" in cell.state_lost[1]


def test_a_round_with_a_camera_that_is_not_running_fails_at_once_naming_it(sim_cell):
    cfg, _ = sim_cell
    with Cell(cfg, cameras=("cam0", "cam9")) as cell:
        cell.wait_for(["cam0"], timeout=60)   # a new session's view of who is live fills in first (as commands do)
        t0 = time.monotonic()
        with pytest.raises(TimeoutError, match=r"\['cam9'\] not running \(no live camera service of that name"):
            cell.capture(timeout=60)
        assert time.monotonic() - t0 < 10   # not the round's 60 s


def test_oracle_plans_over_the_bus_with_the_world_as_its_model(sim_cell):
    """Swapped in live, the oracle has the model shortlist its candidates and the world simulate them."""
    from sculptbot.interfaces import PlannerChoice
    from services.planner.targets import load_target
    cfg, _ = sim_cell
    with Cell(cfg) as cell:
        use = cell.bus.publisher("planner/use", PlannerChoice)
        time.sleep(0.5)  # a just-declared publisher can lose its first message before its routes exist
        cell.reset()
        cloud, _ = cell.observe()
        use.put(PlannerChoice(planner="oracle", options={"samples": 20, "geometric": 2, "keep": 2}))
        time.sleep(1.0)
        try:
            plan = cell.plan(cloud.points, load_target("cylinder"), step=0, seed=0)
            truth = cell.ground_truth(surface_points=2048, seed=0).surface
        finally:
            use.put(PlannerChoice(planner="geometric"))
            time.sleep(0.5)
    assert plan.planner == "oracle" and plan.candidates == 22 and "simulated" in plan.variant
    from sculptbot.interfaces.chamfer import chamfer_scaled
    assert plan.current_cd == pytest.approx(chamfer_scaled(truth, load_target("cylinder")))
    assert plan.stop == (plan.predicted_cd >= plan.current_cd)
