"""Does the planners' objective, the 3D Chamfer distance to the target, rank grasps the way a person judges
the shape from above? And would weighting height down (a footprint CD) rank them better?

Over simulated transitions of data/random_2k (600 drawn with seed 0, states from the cylinder and from
sculpted states), per library target: the Spearman correlation between each metric's improvement and the
improvement of the top-view silhouette IoU (sculptbot/interfaces/shape_metrics.py), and the mean IoU gain of the
5 % of grasps each metric ranks best, beside the best 5 % by IoU itself. CD here: squared nearest-neighbour
distances, mean each way, summed (the planners' variant), with z scaled by the weight before the search.

    .venv/bin/python scripts/metric_alignment.py      # prints a Markdown table (about 1 minute)
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree
from scipy.stats import spearmanr

from sculptbot.interfaces.shape_metrics import shape_scores
from services.model import dataset as ds

Z_WEIGHTS = (1.0, 0.3, 0.0)   # 1: the planners' CD; 0: the footprint alone
TARGETS = ("X", "T", "square", "triangle", "line")


def weighted_cd(a: np.ndarray, b: np.ndarray, z_weight: float) -> float:
    scale = np.array([1.0, 1.0, z_weight])
    a, b = a * scale, b * scale
    to_b, _ = cKDTree(b).query(a)
    to_a, _ = cKDTree(a).query(b)
    return float((to_b ** 2).mean() + (to_a ** 2).mean())


def main() -> None:
    data = ds.load("data/random_2k")
    picked = np.random.default_rng(0).choice(len(data), min(600, len(data)), replace=False)
    targets = np.load("services/planner/targets.npz")
    lines = ["| target | grasps | Spearman with the IoU gain, z x " + " / ".join(map(str, Z_WEIGHTS))
             + " | IoU gain of each metric's best 5 % | of the best 5 % by IoU |", "|---|---|---|---|---|"]
    for name in TARGETS:
        target = targets[name].astype(np.float64)
        rows = []
        for i in picked:
            before, after = data.states[i].astype(np.float64), data.next_states[i].astype(np.float64)
            iou_gain = shape_scores(after, target)["iou"] - shape_scores(before, target)["iou"]
            rows.append([iou_gain] + [weighted_cd(before, target, w) - weighted_cd(after, target, w)
                                      for w in Z_WEIGHTS])
        r = np.array(rows)
        r = r[np.abs(r[:, 1]) > 1e-7]          # grasps that changed the clay
        k = max(1, len(r) // 20)
        rho = [spearmanr(r[:, j], r[:, 0])[0] for j in range(1, len(Z_WEIGHTS) + 1)]
        gain = [r[np.argsort(-r[:, j])[:k], 0].mean() for j in range(1, len(Z_WEIGHTS) + 1)]
        best = r[np.argsort(-r[:, 0])[:k], 0].mean()
        lines.append(f"| {name} | {len(r)} | " + " / ".join(f"{x:+.2f}" for x in rho) + " | "
                     + " / ".join(f"{x:+.3f}" for x in gain) + f" | {best:+.3f} |")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
