"""What does a perfect sculpture of each library target score? The library's ideal solids are not clay the
cameras have seen, so their best observed CD is not known the way the reachable targets' is (the noise
floor of observing the same clay twice). Here the simulated clay is made into the solid itself: the world's
particles are laid on a lattice of the clay's own spacing filling the target's prism (services/planner/
targets.py, shape_spec), the same count as the start cylinder's, and the four cameras and fusion observe
it as they observe any clay (sculptbot/apps/local_cell.py; fast clay, as reports/sculpt). Printed per
target, mean over `ROUNDS` capture rounds: the observed CD of the perfect solid to the target over the
observed start cylinder's (what a perfect sculpture reports as final / start CD), its silhouette IoU and
height error (sculptbot/interfaces/shape_metrics.py). The particles are placed, not simulated: nothing
settles, so this is the shape exactly, seen through the cameras' noise and fusion's cleaning.

    .venv/bin/python -m scripts.library_floor [TARGET ...]     # about a minute for the six on 2 cores
"""
from __future__ import annotations

import sys

import numpy as np

from sculptbot.apps.commands.eval_sculpt_setup import LIBRARY
from sculptbot.apps.local_cell import LocalCell
from sculptbot.interfaces import ClayState
from sculptbot.interfaces.chamfer import chamfer_scaled
from sculptbot.interfaces.shape_metrics import shape_scores
from services.planner.targets import STAGE_CENTRE, STAGE_TOP, inside_polygon, load_target, shape_spec
from services.world.clay import FIDELITIES

ROUNDS = 3


def solid_particles(name: str, n: int, spacing: float, rng: np.random.Generator) -> np.ndarray:
    """n particle centres (robot frame) on a lattice of `spacing` filling the prism of library target
    `name`: the lattice points inside, then n of them at random (or some twice, jittered, if short)."""
    kind, poly, height = shape_spec(name)
    if kind != "prism":
        raise ValueError(f"{name}: only prisms are laid out here")
    half = np.abs(poly).max() + spacing
    g = np.arange(-half, half, spacing) + spacing / 2
    gx, gy = np.meshgrid(g, g, indexing="ij")
    xy = np.column_stack([gx.ravel(), gy.ravel()])
    xy = xy[inside_polygon(poly, xy)]
    layers = max(1, round(height / spacing))
    z = (np.arange(layers) + 0.5) * height / layers
    pts = np.concatenate([np.column_stack([xy, np.full(len(xy), zi)]) for zi in z])
    if len(pts) >= n:
        pts = pts[rng.choice(len(pts), n, replace=False)]
    else:
        extra = pts[rng.choice(len(pts), n - len(pts))] + rng.uniform(-spacing / 4, spacing / 4, (n - len(pts), 3))
        pts = np.concatenate([pts, extra])
    return pts + [STAGE_CENTRE[0], STAGE_CENTRE[1], STAGE_TOP]     # shape_spec's footprints are centred


def main(targets=LIBRARY, fidelity: str = "fast") -> dict[str, dict]:
    rng = np.random.default_rng(0)
    found = {}
    with LocalCell(weights={}, fidelity=fidelity) as cell:
        world = cell.world.service
        clay = world.clay
        cell.reset()
        start_rounds = [cell.observe()[0].points for _ in range(ROUNDS)]
        state = clay.get_state()
        origin = clay.particles()[0].astype(np.float64) - state["x"][0]
        for name in targets:
            target = load_target(name)
            start = np.mean([chamfer_scaled(s, target) for s in start_rounds])
            parts = solid_particles(name, len(state["x"]), FIDELITIES[fidelity].spacing, rng)
            # the world's own restore path (a restarted world's): the clay state it loads and renders
            world.restore(cell.world.runner.ctx, None, ClayState(
                fidelity=fidelity, x=(parts - origin).astype(np.float32), v=state["v"], C=state["C"], b=state["b"],
                sim_grasps=0, grasps=0, calibration_yaw_deg=float("nan")))
            seen = [cell.observe()[0].points for _ in range(ROUNDS)]
            scores = [shape_scores(s, target) for s in seen]
            found[name] = {"ratio": float(np.mean([chamfer_scaled(s, target) for s in seen]) / start),
                           "iou": float(np.mean([s["iou"] for s in scores])),
                           "height_error_mm": float(np.mean([s["height_error_mm"] for s in scores]))}
    print("| target | perfect solid: observed CD / start CD | IoU | height error (mm) |\n|---|---|---|---|")
    for name, f in found.items():
        print(f"| {name} | {f['ratio']:.3f} | {f['iou']:.3f} | {f['height_error_mm']:.1f} |")
    print(f"| mean | {np.mean([f['ratio'] for f in found.values()]):.3f} | "
          f"{np.mean([f['iou'] for f in found.values()]):.3f} | |")
    return found


if __name__ == "__main__":
    main(tuple(sys.argv[1:]) or LIBRARY)
