"""Targets no planner was tuned on, as user files: every choice in reports/sculpt was measured on the six
library targets, so these check what a user's own shape gets. Each is a solid of the start clay's volume
on the stage, made like the library's (services/planner/targets.py, solid_cloud), written as a (2048, 3)
robot-frame .npy that `--target` reads:
- L: an L of two 1-by-3 arms, 25 mm tall (a concave corner, like the T's, but one-sided);
- oval: an ellipse 90 x 44 mm (the line's length, rounded; its height follows from the volume);
- star: a five-pointed star, inner radius 0.45 of the outer, 25 mm tall (five narrow lobes, more than the X's four);
- line-turned: the library line turned 30 degrees and moved 8 mm off the stage centre (does a planner
  follow a target it was not aligned with?).
The library's cone and pyramid, which no report tuned on either, complete the set (reports/unseen).

    .venv/bin/python -m scripts.unseen_targets [FOLDER]    # default reports/unseen/targets
"""
from __future__ import annotations

import os
import sys

import numpy as np

from services.planner.targets import (START_VOLUME, polygon_area_centroid, rotate_polygon, scale_to_area, shape_spec,
                                      solid_cloud)


def _centred(poly: np.ndarray) -> np.ndarray:
    return poly - polygon_area_centroid(poly)[1]


def shapes() -> dict[str, tuple[str, np.ndarray, float]]:
    """{name: (kind, footprint polygon centred at 0, the turned line's moved 8 mm, height)}."""
    out = {}
    ell = np.array([[0, 0], [3, 0], [3, 1], [1, 1], [1, 3], [0, 3]], float)
    out["L"] = ("prism", _centred(scale_to_area(ell, START_VOLUME / 0.025)), 0.025)
    t = np.linspace(0, 2 * np.pi, 256, endpoint=False)
    oval = np.column_stack([0.045 * np.cos(t), 0.022 * np.sin(t)])
    out["oval"] = ("prism", oval, START_VOLUME / polygon_area_centroid(oval)[0])
    k = np.arange(10)
    r, a = np.where(k % 2 == 0, 1.0, 0.45), np.pi / 2 + k * np.pi / 5
    out["star"] = ("prism", _centred(scale_to_area(np.column_stack([r * np.cos(a), r * np.sin(a)]), START_VOLUME / 0.025)),
                   0.025)
    kind, line, h = shape_spec("line")
    out["line-turned"] = (kind, rotate_polygon(line, 30) + [0.0, 0.008], h)
    return out


def main(folder: str = "reports/unseen/targets") -> None:
    os.makedirs(folder, exist_ok=True)
    for seed, (name, (kind, poly, h)) in enumerate(shapes().items()):
        path = os.path.join(folder, name + ".npy")
        np.save(path, solid_cloud(kind, poly, h, seed))
        print(f"{path}: {kind}, {h * 1000:.1f} mm tall")


if __name__ == "__main__":
    main(*sys.argv[1:])
