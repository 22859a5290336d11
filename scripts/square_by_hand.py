"""How far toward the library square can plain squeezes go, and does the model see it? From the start
cylinder (6 cm across) toward the square (4.9 cm wide, services/planner/targets.py), on the in-process
simulated cell (fast clay, as reports/sculpt; sculptbot/apps/local_cell.py):

1. The first grasp: a squeeze through the stage centre along a side (yaw 0), fingertips at the stage,
   closing to 4.6 or 4.9 cm, the same 12.5 and 17.5 mm above the stage, and the first grasps `cem-rim` chose
   toward square in reports/sculpt (the width-128 model, seeds 0-2). Each is scored by that model from the
   observed start (predicted CD over the no-contact baseline, from 3 turned views as cem-rim re-scores)
   and simulated from the start (observed CD over the observed start's).
2. Sequences: the centred squeeze alternating yaw 0 and 90 six times, closing to 4.6 or 4.9 cm:
   observed CD over the start's, silhouette IoU and the clay's top height after each grasp.

    .venv/bin/python -m scripts.square_by_hand [WEIGHTS]   # about 2 minutes on 2 cores

WEIGHTS: the model that scores the first grasps (default the width-128 rim model below).
"""
from __future__ import annotations

import json
import os
import sys

import numpy as np

from sculptbot.apps.local_cell import LocalCell
from sculptbot.interfaces import ScoreRequest
from sculptbot.interfaces.action import clip_actions
from sculptbot.interfaces.cell import STAGE_CENTER, STAGE_TOP
from sculptbot.interfaces.chamfer import chamfer_scaled
from sculptbot.interfaces.shape_metrics import shape_scores
from services.planner.targets import load_target

WEIGHTS = "services/model/weights/dynamics_rim_w128.pt"
RUNS = "reports/sculpt/runs.jsonl"
METHOD = "cem-rim/random2k-rim-w128"


def squeeze(yaw: float, d: float, lift: float = 0.001) -> list[float]:
    return clip_actions([[STAGE_CENTER[0], STAGE_CENTER[1], STAGE_TOP + lift, yaw, d]])[0].tolist()


def first_picks() -> list[tuple[int, list[float]]]:
    """(seed, first action) of cem-rim's square runs in reports/sculpt."""
    picks = {}
    if os.path.exists(RUNS):
        for line in open(RUNS):
            r = json.loads(line)
            if r["method"] == METHOD and r["target"] == "square" and r["steps"]:
                picks[r["seed"]] = r["steps"][0]["action"]
    return sorted(picks.items())


def main(weights: str = WEIGHTS) -> None:
    target = load_target("square")
    firsts = [("centred squeeze, yaw 0, to 4.6 cm", squeeze(0, 0.046)), ("the same to 4.9 cm", squeeze(0, 0.049)),
              ("to 4.6 cm, fingertips 12.5 mm up", squeeze(0, 0.046, 0.0125)),
              ("to 4.6 cm, fingertips 17.5 mm up", squeeze(0, 0.046, 0.0175))]
    firsts += [(f"cem-rim's first pick, seed {seed}", a) for seed, a in first_picks()]
    with LocalCell(weights={"w128": weights}, fidelity="fast") as cell:
        cell.reset()
        start = cell.observe()[0].points
        start_cd = chamfer_scaled(start, target)
        acts = np.array([a for _, a in firsts])
        reply = cell.models["w128"].query("score", ScoreRequest(state=start, target=target, actions=acts, points=512,
                                                                noop_probes=128, views=np.array([90.0, 180.0, 270.0])))
        predicted = np.asarray(reply.cd) / reply.noop_cd
        print("| first grasp [x, y, z, rz, d] | | predicted CD / no-contact | simulated: observed CD / start |")
        print("|---|---|---|---|")
        for (label, a), p in zip(firsts, predicted):
            cell.reset()
            cell.observe()
            cell.grasp(a)
            seen = cell.observe()[0].points
            print(f"| {label} | {np.round(a, 3).tolist()} | {p:.3f} | {chamfer_scaled(seen, target) / start_cd:.3f} |")
        print("\n| sequence (yaw 0, 90, 0, ...) | after each grasp: observed CD / start, IoU, top (mm) |\n|---|---|")
        for d in (0.046, 0.049):
            cell.reset()
            start_cd = chamfer_scaled(cell.observe()[0].points, target)
            row = []
            for k in range(6):
                cell.grasp(squeeze(90.0 * (k % 2), d))
                seen = cell.observe()[0].points
                row.append(f"{chamfer_scaled(seen, target) / start_cd:.3f}, {shape_scores(seen, target)['iou']:.2f}, "
                           f"{(seen[:, 2].max() - STAGE_TOP) * 1000:.1f}")
            print(f"| to {d * 100:.1f} cm | {'; '.join(row)} |")


if __name__ == "__main__":
    main(*sys.argv[1:2])
