"""Why `cem-rim` proposes grasps on the outline and re-scores its shortlist (services/planner/planners.py).

On fused states of the in-process simulated cell (fast clay; the start cylinder, or after hand-made rim
pinches from scripts/x_by_hand.py), toward a library target: 2500 candidates, either uniform in the ranges
(random shooting) or on the clay's outline (services/planner/samplers.py, `rim`), are scored by the shipped
model as sent. Two picks, each simulated on the true clay: the best 3 by those scores, and the best 3 after
the 48 best are scored again from three turned views (90, 180, 270 degrees; ScoreRequest.views). Printed:
the simulated CD after each picked grasp over the CD before it (below 1: the grasp helps).

    .venv/bin/python -m scripts.winners_curse      # about 3 minutes on 2 cores
"""
from __future__ import annotations

import numpy as np

from sculptbot.apps.local_cell import LocalCell
from sculptbot.interfaces import ScoreRequest
from sculptbot.interfaces.action import clip_actions, sample_uniform
from sculptbot.interfaces.chamfer import chamfer_scaled
from sculptbot.runtime.service import Harness
from scripts.x_by_hand import rim_pinch
from services.model.service import ModelService
from services.planner.samplers import rim
from services.planner.targets import load_target
from services.world.clay import ClaySim

# (target, hand-made rim pinches done first): states that are not the cylinder, too
CASES = (("X", 2), ("square", 0), ("triangle", 2), ("T", 1))
VIEWS = np.array([90.0, 180.0, 270.0])


def case_states(cell, sim):
    """Per case of CASES: the cell and the simulator reset, the hand-made rim pinches made first on both;
    yields (target name, pinches made, target cloud, the fused state)."""
    pinches = clip_actions([rim_pinch(0.03, a, 0.02) for a in (45, 135, 225, 315)])
    for name, first in CASES:
        cell.reset()
        sim.reset()
        for a in pinches[:first]:
            cell.grasp(a)
            sim.grasp(a)
        yield name, first, load_target(name), np.asarray(cell.observe()[0].points, np.float32)


def main() -> None:
    model = Harness(ModelService(ModelService.Config()))
    sim = ClaySim(fidelity="fast")
    print("| target | pinches first | candidates | best 3 as scored | best 3 re-scored from 3 views |\n|---|---|---|---|---|")
    with LocalCell(weights={}, fidelity="fast") as cell:
        for name, first, target, state in case_states(cell, sim):
            before = chamfer_scaled(sim.surface_points(2048), target)
            for label, actions in (("uniform", sample_uniform(np.random.default_rng(3), 2500)),
                                   ("rim", rim(state, np.random.default_rng(3), 2500))):
                sent = model.query("score", ScoreRequest(state=state, target=target, actions=actions)).cd
                short = np.argsort(sent, kind="stable")[:48]
                turned = model.query("score", ScoreRequest(state=state, target=target, actions=actions[short],
                                                           views=VIEWS)).cd
                picks = [np.argsort(sent, kind="stable")[:3], short[np.argsort(turned, kind="stable")[:3]]]
                cells = []
                for idx in picks:
                    after = [chamfer_scaled(p, target) / before for p in sim.try_actions(actions[idx])]
                    cells.append(" ".join(f"{v:.3f}" for v in after))
                print(f"| {name} | {first} | {label} | {cells[0]} | {cells[1]} |", flush=True)


if __name__ == "__main__":
    main()
