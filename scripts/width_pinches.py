"""How many executed grasps of an eval sculpt report are pinches to the target's width at their line, as
samplers.widths makes them (reports/oracle-ahead-widths/NOTES.md): d within 0.85-1.1 of the target's
extent along the closing axis (its points within WIDTHS_BAND + 1 mm of the line, above the fingertips +
2 mm, at least WIDTHS_MIN_POINTS), the grasp centred on that extent within 2 mm.

    .venv/bin/python -m scripts.width_pinches reports/oracle-ahead-widths/runs.jsonl reports/oracle-ahead/runs.jsonl
"""
from __future__ import annotations

import json
import sys

import numpy as np

from services.planner import samplers
from services.planner.targets import load_target


def is_width_pinch(action, target: np.ndarray) -> bool:
    x, y, z, rz, d = action
    lo, hi = (v[0] for v in samplers.line_extent(target, np.array([x, y]), np.radians(rz),
                                                 max(z, samplers.STAGE_TOP + 0.001), band=samplers.WIDTHS_BAND + 0.001))
    return bool(np.isfinite(lo)) and 0.85 <= d / (hi - lo) <= 1.1 and abs((lo + hi) / 2) < 0.002


def main(paths: list[str]) -> None:
    for path in paths:
        hits = total = 0
        for line in open(path):
            run = json.loads(line)
            target = load_target(run["target"]).astype(np.float64)
            for step in run["steps"]:
                if step.get("executed"):
                    total += 1
                    hits += is_width_pinch(step["executed"], target)
        print(f"{path}: {hits} of {total} executed grasps are pinches to the target's width at their line")


if __name__ == "__main__":
    main(sys.argv[1:])
