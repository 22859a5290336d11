"""Does the model predict the outline a grasp leaves? (why `cem-rim`'s `outline_band` did not help:
reports/sculpt/NOTES.md, "Choosing by outline where the CD cannot tell").

On fused states of the in-process simulated cell (fast clay; as scripts/winners_curse.py), toward a library
target: `cem-rim`'s kind of shortlist (2500 candidates on the clay's outline, the 48 the model scores best).
For each, the top-view silhouette IoU with the target (sculptbot/interfaces/shape_metrics.py) of the
model's predicted cloud and of the simulated outcome on the true clay. Printed per state: the Spearman rank
correlation of predicted against simulated IoU, and of predicted against simulated CD (the model's own
objective), and the simulated IoU of the candidate each ranking would pick beside the best of the 48.

    .venv/bin/python -m scripts.outline_prediction     # about 4 minutes on 2 cores
"""
from __future__ import annotations

import numpy as np
from scipy.stats import spearmanr

from sculptbot.apps.local_cell import LocalCell
from sculptbot.interfaces import PredictRequest, ScoreRequest
from sculptbot.interfaces.chamfer import chamfer_scaled
from sculptbot.interfaces.shape_metrics import silhouette, silhouette_iou
from sculptbot.runtime.service import Harness
from scripts.winners_curse import case_states
from services.model.service import ModelService
from services.planner.samplers import rim
from services.world.clay import ClaySim


def main() -> None:
    model = Harness(ModelService(ModelService.Config()))
    sim = ClaySim(fidelity="fast")
    print("| target | pinches first | rank corr. IoU predicted / simulated | rank corr. CD predicted / simulated "
          "| simulated IoU: before, pick by predicted CD, by predicted IoU, best of 48 |\n|---|---|---|---|---|")
    with LocalCell(weights={}, fidelity="fast") as cell:
        for name, first, target, state in case_states(cell, sim):
            goal = silhouette(target)
            actions = rim(state, np.random.default_rng(3), 2500)
            cd = model.query("score", ScoreRequest(state=state, target=target, actions=actions)).cd
            short = actions[np.argsort(cd, kind="stable")[:48]]
            predicted = model.query("predict", PredictRequest(state=state, actions=short)).clouds
            outcomes = sim.try_actions(short)
            p_iou = np.array([silhouette_iou(silhouette(c), goal) for c in predicted])
            s_iou = np.array([silhouette_iou(silhouette(c), goal) for c in outcomes])
            p_cd = np.array([chamfer_scaled(c, target) for c in predicted])
            s_cd = np.array([chamfer_scaled(c, target) for c in outcomes])
            before = silhouette_iou(silhouette(sim.surface_points(2048)), goal)
            print(f"| {name} | {first} | {spearmanr(p_iou, s_iou)[0]:.2f} | {spearmanr(p_cd, s_cd)[0]:.2f} | "
                  f"{before:.3f}, {s_iou[np.argmin(p_cd)]:.3f}, {s_iou[np.argmax(p_iou)]:.3f}, {s_iou.max():.3f} |",
                  flush=True)


if __name__ == "__main__":
    main()
