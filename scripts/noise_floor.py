"""How close a perfect dynamics model could come to Table I's "tokenizer floor" (services/model/eval_dynamics.py).

Table I scores a prediction against the fused observation A of the next state, and calls the dVAE's
reconstruction of A itself the floor. A model predicts from the state before the grasp, so even a perfect
one knows the clay but not A's camera noise: the best it can output is the reconstruction of another
observation B of the same clay. On the in-process simulated cell (fast clay, as data/random_2k), for the
start cylinder and after 1-6 random grasps, two capture rounds A and B of one clay state are fused and
compared. Printed per state, and as the mean over states:
- floor: CD(reconstruction of A, A), Table I's floor;
- cross: CD(reconstruction of B, A), what a model that predicts the true clay perfectly scores;
- raw: CD(B, A), two observations of one state.
cross / floor is the least "x the floor" that Table I can report for any model with this tokenizer.

    .venv/bin/python -m scripts.noise_floor [STATES]     # about 2 minutes for 12 states on 2 cores
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

from sculptbot.apps.local_cell import LocalCell
from sculptbot.interfaces.action import sample_uniform
from services.model.dynamics import load_model
from services.model.eval_dynamics import cd
from services.model.geometry import normalize_unit_sphere

WEIGHTS = Path("services/model/weights/dynamics_random2k.pt")


def reconstruct(model, cloud: np.ndarray) -> torch.Tensor:
    u, c, r = normalize_unit_sphere(torch.from_numpy(cloud).unsqueeze(0))
    return model.tokenizer.reconstruct(u) * r + c


def main(states: int = 12) -> None:
    torch.set_num_threads(1)
    model = load_model(WEIGHTS)
    rows = []
    print("| state | floor | cross | raw | cross / floor |\n|---|---|---|---|---|")
    with LocalCell(weights={}, fidelity="fast") as cell, torch.no_grad():
        for i in range(states):
            cell.reset()
            grasps = i % 7                               # 0..6 random grasps from the cylinder
            for a in sample_uniform(np.random.default_rng(i), grasps):
                cell.grasp(a)
            a_obs, b_obs = (np.asarray(cell.observe()[0].points, np.float32) for _ in range(2))
            a_t = torch.from_numpy(a_obs).unsqueeze(0)
            floor = float(cd(reconstruct(model, a_obs), a_t))
            cross = float(cd(reconstruct(model, b_obs), a_t))
            raw = float(cd(torch.from_numpy(b_obs).unsqueeze(0), a_t))
            rows.append((floor, cross, raw))
            print(f"| {i} ({grasps} grasps) | {floor:.5f} | {cross:.5f} | {raw:.5f} | {cross / floor:.2f} |", flush=True)
    f, c, r = np.mean(rows, axis=0)
    print(f"| mean of {len(rows)} | {f:.5f} | {c:.5f} | {r:.5f} | {c / f:.2f} |")


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:]))
