"""How far would the oracle get if it could rehearse? A run's planning seed decides which of many near-equal
grasps the greedy search takes first, and so which local minimum it ends in (reports/oracle-ahead-widths:
reachable/line ends at 1.99x its floor with seed 0 and 1.23x with seed 2). An oracle that rehearses whole
episodes in the simulator, one per seed, and then performs the one whose clay the world scores best ends
where that seed's run ended: the world is deterministic, the in-process cell executes grasps as planned,
and a run's camera noise follows its capture rounds (reports/sculpt/NOTES.md, "Commands").

For each reachable target in RUNS, each run's executed grasps are replayed on the fast clay (as eval sculpt
ran them); the world's CD of the final clay (surface sample against the target, what the oracle decides
by) picks the rehearsal to perform, and that run's observed final CD over the target's observation floor
is what the rehearsing oracle scores. Nothing observed is used to choose. reports/oracle-ahead-retries/NOTES.md.

    .venv/bin/python -m scripts.rehearsed_oracle reports/oracle-ahead-widths/runs.jsonl   # ~3 min
"""
from __future__ import annotations

import json
import sys
from collections import defaultdict

import numpy as np

from sculptbot.interfaces.chamfer import chamfer_scaled
from services.planner.targets import load_target, reachable_floors
from services.world.clay import ClaySim


def main(path: str) -> None:
    floors = reachable_floors()
    by_target = defaultdict(list)
    for line in open(path):
        run = json.loads(line)
        if run["target"] in floors:
            by_target[run["target"]].append(run)
    sim = ClaySim(fidelity="fast")
    chosen, every = [], []
    for name, runs in by_target.items():
        target = load_target(name)
        rows = []
        for run in sorted(runs, key=lambda r: r["seed"]):
            sim.reset()
            for step in run["steps"]:
                if step.get("executed"):
                    sim.grasp(step["executed"])
            world = chamfer_scaled(sim.surface_points(2048, 0), target)
            rows.append((world, run["seed"], run["final_cd"] / floors[name]))
        every += [r[2] for r in rows]
        best = min(rows)
        chosen.append(best[2])
        print(f"{name:20s} " + "  ".join(f"seed {s}: world {w * 1e4:.2f}e-4, observed {o:.2f}x" for w, s, o in rows)
              + f"  -> seed {best[1]}: {best[2]:.2f}x", flush=True)
    print(f"every run {np.mean(every):.2f} ± {np.std(every):.2f}x the floor ({len(every)} runs); "
          f"the rehearsing oracle {np.mean(chosen):.2f} ± {np.std(chosen):.2f}x ({len(chosen)} targets, "
          f"{sum(c <= 1.3 for c in chosen)} within 1.3x)")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "reports/oracle-ahead-widths/runs.jsonl")
