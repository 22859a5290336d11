"""A point cloud as services accept it: (N, 3), at least some points, finite, inside the cell and more than a
point. Written once for the model and the planner, which refuse anything else with the reason."""
from __future__ import annotations

import numpy as np

from sculptbot.runtime.service import Refused

MIN_POINTS = 64  # fewer cannot be told apart from noise (the tokenizer groups 64 centres)
MAX_POINTS = 100_000  # the most a state or target message carries (sculptbot/interfaces/model.py, planner.py)
# Robot base frame, metres. The FR3 reaches 0.855 m and the stage lies 0.6 m out (sculptbot/interfaces/cell.py):
# 1.5 m leaves room for any cell, and refuses a cloud in millimetres (0.6 m reads 600), another frame's, or junk.
REACH_M = 1.5
MIN_EXTENT_M = 0.001  # clay spans centimetres: points all within 1 mm of each other on every axis are none


def checked_cloud(points, what: str, min_points: int = MIN_POINTS) -> np.ndarray:
    """float32 (N, 3), or Refused naming `what` and what is wrong with it."""
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] != 3:
        raise Refused(f"{what} must be (N, 3), got {p.shape}")
    if len(p) < min_points:
        raise Refused(f"{what} has {len(p)} points; needs at least {min_points}")
    if not np.isfinite(p).all():
        raise Refused(f"{what} contains NaN or inf")
    far = float(np.abs(p).max())
    if far > REACH_M:
        centroid = np.round(p.mean(0, dtype=np.float64), 3).tolist()
        raise Refused(f"{what} lies outside the cell: a coordinate of {far:.4g} m, at most {REACH_M} m from the "
                      f"robot base (centroid {centroid}); is it in metres, in the robot frame?")
    extent = float((p.max(0) - p.min(0)).max())
    if extent < MIN_EXTENT_M:
        raise Refused(f"{what}: all {len(p)} points lie within {extent * 1000:.3g} mm of each other; not a clay "
                      f"cloud (at least {MIN_EXTENT_M * 1000:g} mm across)")
    return np.array(p, np.float32)
