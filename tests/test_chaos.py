"""The short chaos suite: a sculpt on a simulated cell survives a planner killed mid-plan, a world killed
mid-grasp, its recorder killed mid-step (both segments pass `replay --check`) and a planner hung mid-plan
(SIGSTOP; `up`'s watchdog, set to 5 s here, restarts it); every input and queryable
refuses hostile payloads; a damaged recording is reported as damage.
(`make chaos` kills every service in turn: sculptbot/apps/commands/chaos.py.)"""
from __future__ import annotations

import json
import os
import random
import subprocess

import pytest
import yaml

from tests.conftest import ROOT, free_port, sculptbot_cmd
from tests.test_sim_cell import _launch_file

pytestmark = pytest.mark.slow


def test_a_sculpt_survives_kills_fuzz_and_damage(tmp_path):
    port = free_port()
    robot_host = f"127.{random.randint(1, 250)}.{random.randint(1, 250)}.{random.randint(2, 250)}"
    launch = _launch_file(tmp_path, port, robot_host)
    with open(launch) as fh:
        doc = yaml.safe_load(fh)
    next(e for e in doc["services"] if e["name"] == "planner")["watchdog_s"] = 5
    with open(launch, "w") as fh:
        yaml.safe_dump(doc, fh)
    out = tmp_path / "chaos"
    run = subprocess.run(sculptbot_cmd("chaos", "--launch", launch, "--faults",
                                       "router,custodian,planner,world,recorder,hang:planner",
                                       "--samples", "100",
                                       "--out", str(out)), cwd=ROOT, capture_output=True, text=True, timeout=1200)
    table = (out / "README.md").read_text() if (out / "README.md").exists() else ""
    assert run.returncode == 0, run.stdout[-6000:] + run.stderr[-3000:]
    report = json.loads((out / "chaos.json").read_text())
    ep = report["episode"]
    assert ep["completed"] and ep["executed_grasps"] == ep["world_grasps"] == 7, ep
    # The choice survived the planner's restarts, the first after the custodian's own (a new custodian,
    # which must have taken the states again).
    assert ep["planner_after"] == "random"
    faults = {f["service"] if f["how"] == "kill" else "hang:" + f["service"]: f for f in report["faults"]}
    hung = faults["hang:planner"]
    assert hung["back_after_s"] is not None and hung["check_rc"] == 0, hung
    assert any("watchdog killed and restarted it" in h for h in hung["happened"]), hung
    assert faults["planner"]["back_after_s"] is not None and faults["planner"]["check_rc"] == 0
    for name in ("router", "custodian"):   # `up`'s own processes, killed mid-episode
        assert faults[name]["back_after_s"] is not None and faults[name]["check_rc"] == 0, faults[name]
    assert faults["world"]["lost"] == "none" and any("clay restored" in h for h in faults["world"]["happened"])
    assert all(r["same_instance"] and r["all_refused"] for r in report["fuzz"]), report["fuzz"]
    assert {r["port"].split()[1] for r in report["fuzz"]} >= {"planner/plan", "planner/use", "model/score",
                                                               "world/squeeze", "world/reset", "arm/grasp", "camera/trigger"}
    assert len(report["segments"]) == 2 and all(r["check_rc"] == 0 for r in report["segments"].values())
    assert "| kill -9 planner |" in table and "| hang planner (SIGSTOP) |" in table and "Survived: yes." in table
    assert os.path.getsize(out / "up.log") > 0
