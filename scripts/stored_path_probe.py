"""Where does the oracle's path part from the stored sequence that made a reachable target? For each target
named: the world CD (the clay's surface sample against the target, x 1e-4) after each grasp of its stored
sequence (services/planner/reachable.npz), beside the same after each grasp of oracle-ahead's runs (RUNS,
default reports/oracle-ahead-widths/runs.jsonl), replayed on the simulated clay; then, at each run's end,
the world CD of each stored grasp simulated from there. reports/sculpt/README.md, "Where the searches stop".

    .venv/bin/python -m scripts.stored_path_probe [TARGET ...]      # cylinder triangle: ~3 min
"""
from __future__ import annotations

import json
import os
import sys

import numpy as np

from sculptbot.interfaces.chamfer import chamfer_scaled
from services.planner.targets import load_target
from services.world.clay import ClaySim

RUNS = os.environ.get("RUNS", "reports/oracle-ahead-widths/runs.jsonl")
STORED = "services/planner/reachable.npz"


def _e4(values) -> str:
    return " ".join("-" if v is None else f"{v * 1e4:.1f}" for v in values)


def main(names=("cylinder", "triangle")) -> None:
    runs = [json.loads(line) for line in open(RUNS)]
    stored = np.load(STORED)
    sim = ClaySim(fidelity="fast")   # as eval sculpt ran these runs
    for name in names:
        target, actions = load_target(f"reachable/{name}"), stored[f"{name}/actions"]
        sim.reset()
        path = [chamfer_scaled(sim.surface_points(2048, 0), target)]
        for action in actions:
            sim.grasp(action)
            path.append(chamfer_scaled(sim.surface_points(2048, 0), target))
        print(f"reachable/{name}: the stored sequence's path {_e4(path)}; its clay sampled anew "
              f"{chamfer_scaled(sim.surface_points(2048, 1), target) * 1e4:.1f}", flush=True)
        for run in (r for r in runs if r["target"] == f"reachable/{name}"):
            executed = [s["executed"] for s in run["steps"] if s.get("executed")]
            sim.reset()
            path = [chamfer_scaled(sim.surface_points(2048, 0), target)]
            for action in executed:
                sim.grasp(action)
                path.append(chamfer_scaled(sim.surface_points(2048, 0), target))
            tried = [chamfer_scaled(c, target) for c in sim.try_actions(actions, 2048, 0)]
            print(f"  oracle-ahead seed {run['seed']}: its path {_e4(path)}; each stored grasp from its end "
                  f"{_e4(tried)}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:] or ("cylinder", "triangle"))
