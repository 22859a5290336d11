"""Do a planner's predicted gains come true? Over the executed grasps in a report's runs.jsonl, per method:
the predicted gain (1 - predicted CD / the baseline it had to beat) against the observed gain (1 - observed
CD after / before), in bins of the predicted gain, and the share of grasps that lowered the observed CD.

    .venv/bin/python -m scripts.gain_calibration [reports/sculpt/runs.jsonl] [METHOD ...]
"""
from __future__ import annotations

import json
import sys

import numpy as np

BINS = ((0.0, 0.03), (0.03, 0.06), (0.06, 0.10), (0.10, 1.0))


def gains(path: str, method: str) -> tuple[np.ndarray, np.ndarray]:
    predicted, observed = [], []
    with open(path) as f:
        for line in f:
            run = json.loads(line)
            if run["method"] != method:
                continue
            for s in run["steps"]:
                if s.get("executed") is None or s.get("observed_cd_after") is None:
                    continue
                predicted.append(1 - s["predicted_cd"] / s["baseline_cd"])
                observed.append(1 - s["observed_cd_after"] / s["observed_cd"])
    return np.array(predicted), np.array(observed)


def main(path: str, methods: list[str]) -> None:
    head = " | ".join(f"observed gain, predicted {lo:.2f}-{hi:.2f}" for lo, hi in BINS)
    print(f"| method | grasps | predicted gain | observed gain | lowered the CD | {head} |")
    print("|---" * (5 + len(BINS)) + "|")
    for m in methods:
        p, o = gains(path, m)
        if not len(p):
            continue
        cells = [f"{o[(p >= lo) & (p < hi)].mean():+.3f} (n={((p >= lo) & (p < hi)).sum()})"
                 if ((p >= lo) & (p < hi)).any() else "-" for lo, hi in BINS]
        print(f"| {m} | {len(p)} | {p.mean():.3f} | {o.mean():.3f} | {(o > 0).mean():.0%} | {' | '.join(cells)} |")


if __name__ == "__main__":
    args = sys.argv[1:]
    path = args.pop(0) if args and args[0].endswith(".jsonl") else "reports/sculpt/runs.jsonl"
    main(path, args or ["random/random-data", "cem/random-data", "cem-rim/random-data", "horizon/random-data"])
