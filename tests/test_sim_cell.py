"""Issue 3's "done when", end to end over real processes: `sculptbot up` starts the world, the arm and four
cameras; `sculptbot arm grasp` squeezes the simulated clay through the real franky client; frames before and
after the grasp show the change; and the recorder has all of it."""
from __future__ import annotations

import os
import random
import signal
import subprocess
import time

import numpy as np
import yaml

from sculptbot.bus import BusConfig
from sculptbot.cell import Cell
from sculptbot.recordings import iter_messages
from tests.conftest import ROOT, free_port, sculptbot_cmd, stop

pytestmark = __import__("pytest").mark.slow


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


def test_grasp_through_franky_squeezes_the_clay_and_everything_is_recorded(tmp_path):
    port = free_port()
    robot_host = f"127.{random.randint(1, 250)}.{random.randint(1, 250)}.{random.randint(2, 250)}"
    launch = _launch_file(tmp_path, port, robot_host)
    cfg = BusConfig(robot=f"simcell{port}", connect=[f"tcp/127.0.0.1:{port}"])
    recording = str(tmp_path / "cell.mcap")
    up = subprocess.Popen(sculptbot_cmd("up", launch), start_new_session=True,
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    recorder = None
    try:
        with Cell(cfg) as cell:
            cell.wait_for(["world", "arm", "cam0", "cam1", "cam2", "cam3"], timeout=240)
            recorder = subprocess.Popen(sculptbot_cmd("record", "-o", recording, *cfg.to_args()),
                                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            cell.wait_for(["recorder"], timeout=60)
            time.sleep(1.0)
            before = cell.capture(timeout=120)
            grasp = subprocess.run(sculptbot_cmd("arm", "grasp", "0.6", "0.0", "0.2", "0.0", "0.012",
                                                 "--timeout", "180", *cfg.to_args()),
                                   capture_output=True, text=True, timeout=240)
            assert grasp.returncode == 0, grasp.stdout + grasp.stderr
            gt = cell.ground_truth(surface_points=512)
            after = cell.capture(timeout=120)
            time.sleep(2.0)
        assert gt.grasps == 1
        # Closing along x to 12 mm: the clay's neck along x is now about that wide (it was 60 mm).
        band = np.abs(gt.particles[:, 1]) < 0.003
        assert np.ptp(gt.particles[band, 0]) < 0.012 + 0.006
        for cam in before:
            b, a = before[cam].depth_mm.astype(int), after[cam].depth_mm.astype(int)
            valid = (a > 0) & (b > 0)
            assert np.mean(np.abs(a - b)[valid] > 4) > 0.002, f"{cam} saw no change"
    finally:
        if recorder is not None:
            recorder.send_signal(signal.SIGINT)
            recorder.wait(30)
        os.killpg(up.pid, signal.SIGINT)
        stop(up, timeout=40)
    topics = {}
    for rec in iter_messages(recording):
        topics[rec.topic] = topics.get(rec.topic, 0) + 1
    for cam in ("cam0", "cam1", "cam2", "cam3"):
        assert topics.get(f"camera/{cam}/frames", 0) >= 2
    assert topics.get("world/squeezes") == 1
    assert topics.get("arm/state", 0) > 5
    assert topics.get("_trace/arm/grasp", 0) == 2  # the grasp request and its reply
