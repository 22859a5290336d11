"""A point cloud as services accept it: (N, 3), at least some points, finite. Written once for the model
and the planner, which refuse anything else with the reason."""
from __future__ import annotations

import numpy as np

from sculptbot.runtime.service import Refused

MIN_POINTS = 64  # fewer cannot be told apart from noise (the tokenizer groups 64 centres)
MAX_POINTS = 100_000  # the most a state or target message carries (sculptbot/interfaces/model.py, planner.py)


def checked_cloud(points, what: str, min_points: int = MIN_POINTS) -> np.ndarray:
    """float32 (N, 3), or Refused naming `what` and what is wrong with it."""
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] != 3:
        raise Refused(f"{what} must be (N, 3), got {p.shape}")
    if len(p) < min_points:
        raise Refused(f"{what} has {len(p)} points; needs at least {min_points}")
    if not np.isfinite(p).all():
        raise Refused(f"{what} contains NaN or inf")
    return np.array(p, np.float32)
