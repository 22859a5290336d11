"""How far toward the library X can the gripper go from the start cylinder? A hand-made sequence, not a
planner: four pinches on the rim at the X's arms (45, 135, 225, 315 degrees from the stage centre, 3 cm
out, closing along the rim to 2 cm, fingertips at the stage), then the same four 2.5 cm out to 1.8 cm.
Each grasp on the in-process simulated cell (fast clay, sculptbot/apps/local_cell.py) is observed by the
four cameras and fusion; printed per grasp: the observed CD to X over the observed start CD, the
simulator's surface CD ratio, and the top-view silhouette IoU (sculptbot/interfaces/shape_metrics.py).

    .venv/bin/python -m scripts.x_by_hand [PNG]      # about 1 minute; PNG: also draw the top views
"""
from __future__ import annotations

import math
import sys

import numpy as np

from sculptbot.apps.local_cell import LocalCell
from sculptbot.interfaces.shape_metrics import shape_scores
from sculptbot.interfaces.action import clip_actions
from sculptbot.interfaces.cell import STAGE_CENTER, STAGE_TOP
from sculptbot.interfaces.chamfer import chamfer_scaled
from services.planner.targets import load_target


def rim_pinch(radius: float, angle_deg: float, d: float) -> list[float]:
    """A grasp centred `radius` from the stage centre at `angle_deg`, closing along the rim to d."""
    a = math.radians(angle_deg)
    return [STAGE_CENTER[0] + radius * math.cos(a), STAGE_CENTER[1] + radius * math.sin(a), STAGE_TOP + 0.001,
            angle_deg + 90.0, d]


def main(png: str | None = None) -> list[tuple[float, float, float]]:
    target = load_target("X")
    arms = (45, 135, 225, 315)
    sequence = clip_actions([rim_pinch(0.03, a, 0.02) for a in arms] + [rim_pinch(0.025, a, 0.018) for a in arms])
    rows, clouds = [], []
    with LocalCell(weights={}, fidelity="fast") as cell:
        cell.reset()
        start = cell.observe()[0].points
        start_sim = cell.ground_truth().surface
        for action in sequence:
            cell.grasp(action)
            seen = cell.observe()[0].points
            rows.append((chamfer_scaled(seen, target) / chamfer_scaled(start, target),
                         chamfer_scaled(cell.ground_truth().surface, target) / chamfer_scaled(start_sim, target),
                         shape_scores(seen, target)["iou"]))
            clouds.append(np.asarray(seen))
    print("| grasp | observed final / start CD | simulator's | IoU |\n|---|---|---|---|")
    for i, (obs, sim, iou) in enumerate(rows, 1):
        print(f"| {i} | {obs:.3f} | {sim:.3f} | {iou:.2f} |")
    if png:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, axes = plt.subplots(1, len(clouds) + 1, figsize=(2 * (len(clouds) + 1), 2.2))
        for ax, pts, title in zip(axes, [target] + clouds, ["target X"] + [f"grasp {i}" for i in range(1, 9)]):
            ax.scatter(pts[:, 0], pts[:, 1], s=0.5, c=pts[:, 2], vmin=STAGE_TOP, vmax=STAGE_TOP + 0.04)
            ax.set(xlim=(0.55, 0.65), ylim=(-0.05, 0.05), aspect="equal", xticks=[], yticks=[], title=title)
        fig.savefig(png, dpi=100, bbox_inches="tight")
    return rows


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else None)
