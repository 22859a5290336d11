"""What two dynamics models predict for the first grasps `cem-rim` took toward X with the width-128 rim model
(reports/sculpt/runs.jsonl, seeds 0-2; those grasps lowered the observed CD by 5-17 %), from the fused start
cylinder of the in-process simulated cell (fast clay, as reports/sculpt): the predicted gain over the best
no-contact prediction (1 - CD / noop_cd) from the observed view and from three views turned 90, 180, 270
degrees (as cem-rim re-scores its shortlist), and the best of 1000 outline grasps (samplers.rim, seed 0).
Why the squeeze-data model stops at once toward X (reports/cem-rim-squeeze-extent/NOTES.md).

    .venv/bin/python -m scripts.x_first_picks [WEIGHTS ...]     # about a minute on 2 cores
"""
from __future__ import annotations

import json
import sys

import numpy as np

from sculptbot.apps.local_cell import LocalCell
from sculptbot.interfaces import ScoreRequest
from services.planner import samplers
from services.planner.targets import load_target

WEIGHTS = ("services/model/weights/dynamics_rim_w128.pt", "services/model/weights/dynamics_squeeze_w128.pt")
RUNS, METHOD = "reports/sculpt/runs.jsonl", "cem-rim/random2k-rim-w128"


def main(weights=WEIGHTS) -> None:
    runs = [json.loads(line) for line in open(RUNS) if line.strip()]
    picks = [r["steps"][0]["action"] for r in runs if r["target"] == "X" and r["method"] == METHOD]
    target = load_target("X")
    with LocalCell(weights={w: w for w in weights}, fidelity="fast") as cell:
        cell.reset()
        start = cell.observe()[0].points
        outline = samplers.rim(start, np.random.default_rng(0), 1000)
        for w in weights:
            model = cell.models[w]
            for label, views in (("one view", None), ("three turned views", np.array([90.0, 180.0, 270.0]))):
                extra = {} if views is None else {"views": views}
                r = model.query("score", ScoreRequest(state=start, target=target, actions=np.array(picks),
                                                      points=512, noop_probes=128, **extra))
                print(f"{w.split('/')[-1]}, {label}: the picks {np.round(1 - np.asarray(r.cd) / r.noop_cd, 3)}",
                      flush=True)
            r = model.query("score", ScoreRequest(state=start, target=target, actions=outline, points=512,
                                                  noop_probes=128))
            print(f"{w.split('/')[-1]}: best of 1000 outline grasps {1 - float(np.min(r.cd)) / r.noop_cd:.3f}",
                  flush=True)


if __name__ == "__main__":
    main(tuple(sys.argv[1:]) or WEIGHTS)
