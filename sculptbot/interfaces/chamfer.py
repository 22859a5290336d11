"""The Chamfer distance every SculptBot report uses for "CD to the target" (docs/NOTES.md §1): the paper's
variant as its code computes it (pytorch3d: squared nearest-neighbour distances, mean each way, summed) in
its scaled frame (p - [0.6, 0, 0.24]) * 10, so CDs are in dm^2. numpy/scipy only: the world, the planner
tools and the reports use it without torch (the model service has the same formula in torch)."""
from __future__ import annotations

import numpy as np

SCALED_ORIGIN = np.array([0.6, 0.0, 0.24])
CD_NAME = "CD-L2 (squared, mean each way, summed; scaled frame, dm^2)"


def to_scaled(points) -> np.ndarray:
    return (np.asarray(points, np.float64) - SCALED_ORIGIN) * 10.0


def chamfer_scaled(a, b, z_weight: float = 1.0) -> float:
    """CD between two clouds (N, 3) and (M, 3), robot frame in metres, every point of both; z_weight scales
    height in the scaled frame (ScoreRequest.z_weight; 1: the paper's CD)."""
    from scipy.spatial import cKDTree
    a, b = to_scaled(a), to_scaled(b)
    if z_weight != 1.0:
        a[:, 2] *= z_weight
        b[:, 2] *= z_weight
    return float(np.mean(cKDTree(b).query(a)[0] ** 2) + np.mean(cKDTree(a).query(b)[0] ** 2))
