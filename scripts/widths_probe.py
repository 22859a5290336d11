"""Do pinches to the target's width at a grasp line (samplers.widths) find gains where oracle-ahead
stopped? For each reachable target named, oracle-ahead's seed-0 run in reports/oracle-ahead is replayed on
the simulated clay (fast, as eval sculpt ran it; the in-process cell executes the grasps as planned) up to
its stop; there N such pinches are simulated, and the best world CD among them is printed beside the
present one and the best that oracle-ahead had simulated there (its last step's predicted CD). The same
from the start cylinder. reports/oracle-ahead-widths/NOTES.md.

    .venv/bin/python -m scripts.widths_probe [N] [TARGET ...]      # 40 line cylinder triangle T: ~5 min

RUNS=reports/NAME/runs.jsonl probes that report's seed-0 runs instead (reports/oracle-ahead-retries/NOTES.md).
"""
from __future__ import annotations

import json
import os
import sys

import numpy as np

from sculptbot.interfaces.chamfer import chamfer_scaled
from services.planner import samplers
from services.planner.targets import load_target
from services.world.clay import ClaySim

RUNS = os.environ.get("RUNS", "reports/oracle-ahead/runs.jsonl")


def main(n: int = 40, names=("line", "cylinder", "triangle", "T")) -> None:
    runs = [json.loads(line) for line in open(RUNS)]
    sim = ClaySim(fidelity="fast")
    for name in names:
        run = next(r for r in runs if r["target"] == f"reachable/{name}" and r["seed"] == 0)
        target = load_target(run["target"])
        executed = [s["executed"] for s in run["steps"] if s.get("executed")]
        for depth in (0, len(executed)):
            sim.reset()
            for action in executed[:depth]:
                sim.grasp(action)
            present = sim.surface_points(2048, 0)
            pinches = samplers.widths(present, target, np.random.default_rng(1), n)
            cds = [chamfer_scaled(c, target) for c in sim.try_actions(pinches, 2048, 0)]
            steps = run["steps"]   # a run that reached the budget has no step after its last grasp
            simulated = steps[depth]["predicted_cd"] if depth < len(steps) and steps[depth]["predicted_cd"] else None
            print(f"reachable/{name} after {depth} grasps: present {chamfer_scaled(present, target) * 1e4:.2f}e-4, "
                  f"oracle-ahead's best simulated {'none' if simulated is None else f'{simulated * 1e4:.2f}e-4'}, "
                  f"best of {n} pinches {min(cds) * 1e4:.2f}e-4", flush=True)


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 40, sys.argv[2:] or ("line", "cylinder", "triangle", "T"))
