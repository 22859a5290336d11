"""What the dynamics models predict the hand-made X's first four rim pinches to gain (scripts/x_by_hand.py;
reports/sculpt/NOTES.md, "A sharper model").

On the fused start cylinder of data/random.npz, toward X and square: the four pinches, scored from three
views turned 90, 180, 270 degrees (as cem-rim re-scores its shortlist), and 600 outline grasps (samplers.rim)
as sent; printed as the predicted gain over the best no-contact prediction (1 - CD / noop_cd) for the
width-48 shipped model, the width-96 one, and the width-96 one trained with data/rim_400 too.

    PYTHONPATH=. .venv/bin/python scripts/pinch_predictions.py [WEIGHTS ...]    # about a minute

WEIGHTS: other models to compare (default the three above).
"""
from __future__ import annotations

import sys

import numpy as np

from sculptbot.interfaces import ScoreRequest
from sculptbot.interfaces.action import clip_actions
from sculptbot.runtime.service import Harness
from scripts.x_by_hand import rim_pinch
from services.model.service import ModelService
from services.planner.samplers import rim
from services.planner.targets import load_target

WEIGHTS = ("services/model/weights/dynamics_approx.pt", "services/model/weights/dynamics_random2k_w96.pt",
           "services/model/weights/dynamics_rim_w96.pt")


def main(weights=WEIGHTS) -> None:
    with np.load("data/random.npz") as z:
        state = z["states"][0].astype(np.float32)
    pinches = clip_actions([rim_pinch(0.03, a, 0.02) for a in (45, 135, 225, 315)])
    outline = rim(state, np.random.default_rng(3), 600)
    models = {w: Harness(ModelService(ModelService.Config(weights=w))) for w in weights}
    for name in ("X", "square"):
        target = load_target(name)
        for w, h in models.items():
            r = h.query("score", ScoreRequest(state=state, target=target, actions=pinches, noop_probes=128,
                                              views=np.array([90.0, 180.0, 270.0])))
            r2 = h.query("score", ScoreRequest(state=state, target=target, actions=outline, noop_probes=128))
            print(f"{name} {w.split('/')[-1]}: the four pinches {np.round(1 - np.asarray(r.cd) / r.noop_cd, 3)}, "
                  f"best of 600 outline grasps {1 - float(np.min(r2.cd)) / r2.noop_cd:.3f}", flush=True)


if __name__ == "__main__":
    main(tuple(sys.argv[1:]) or WEIGHTS)
