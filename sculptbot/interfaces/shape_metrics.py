"""What a person sees, as two numbers beside the CD (sculptbot/interfaces/chamfer.py): the top-view silhouette IoU
between a result and its target, and the height error between their top-view height maps.

Both clouds are rasterised looking down onto the stage (robot frame, metres) on a 1 mm grid over a fixed
12 cm square centred at the stage (DEVELOPERS.md, "Cell geometry"). A 2048-point surface cloud of the
clay has roughly 2 mm between neighbouring points, so each point is first drawn as a disc of radius
`CLOSE_RADIUS` and the union is then eroded by the same disc (a morphological closing) and its small holes
filled (up to twice the disc's radius: gaps between points; a ring's middle stays open): a dense footprint, neither grown nor shrunk at its outline. Every cloud gets the same treatment,
so result and target are compared alike whether they come from fusion, the simulator or a solid. A sparser
cloud (a user's target of fewer points) has wider gaps, so its disc grows as 1/sqrt(points) below
`DENSE_POINTS` (close_radius): a 512-point sample of the line scored 0.68 against the line with 3 mm, and
0.98 with this (tests/test_shape_metrics.py).

Height map: the highest point within the closing radius of each pixel of the footprint, stage top elsewhere.
The height error is the mean |h_result - h_target| over the union of both footprints, in millimetres: a
flat disc against a tall cylinder of the same footprint scores its height difference, and a shape that
misses a bar entirely scores that bar's height over its area.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from sculptbot.interfaces.cell import STAGE_CENTER as STAGE_XY, STAGE_TOP
PIXEL = 0.001          # metres
HALF_WINDOW = 0.06     # the grid spans the stage centre +- this, which holds every reachable clay shape
CLOSE_RADIUS = 0.003   # metres: above the ~2 mm spacing of a 2048-point surface sample
DENSE_POINTS = 2048    # clouds of at least this many points in the window are closed with CLOSE_RADIUS
# The widest closing disc: a target file has at least 64 points (17 mm); fewer, down to one point, would
# grow a disc wider than the window (a 1-point cloud's ran out of memory in the erosion).
MAX_CLOSE_RADIUS = 0.02


def _disc(radius_px: int) -> np.ndarray:
    r = np.arange(-radius_px, radius_px + 1)
    return (r[:, None] ** 2 + r[None, :] ** 2) <= radius_px ** 2


def _pixels(points) -> tuple[np.ndarray, np.ndarray, int]:
    p = np.asarray(points, np.float64).reshape(-1, 3)
    n = int(round(2 * HALF_WINDOW / PIXEL))
    ij = np.floor((p[:, :2] - STAGE_XY + HALF_WINDOW) / PIXEL).astype(np.int64)
    inside = np.all((ij >= 0) & (ij < n), axis=1)
    return ij[inside], p[inside, 2], n


def close_radius(points_in_window: int) -> float:
    """The closing disc's radius (metres) for a cloud of this many points: the gaps between neighbours
    grow as 1/sqrt(points) on the same surface."""
    return min(MAX_CLOSE_RADIUS, CLOSE_RADIUS * max(1.0, np.sqrt(DENSE_POINTS / max(points_in_window, 1))))


def silhouette(points) -> np.ndarray:
    """(n, n) bool top-view footprint of a cloud (x along rows, y along columns)."""
    ij, _, n = _pixels(points)
    grid = np.zeros((n, n), bool)
    grid[ij[:, 0], ij[:, 1]] = True
    disc = _disc(int(round(close_radius(len(ij)) / PIXEL)))
    # Pad so the erosion does not eat a footprint that touches the window's edge.
    pad = disc.shape[0]
    grid = np.pad(grid, pad)
    closed = ndimage.binary_erosion(ndimage.binary_dilation(grid, disc), disc)
    return _small_holes_filled(closed, disc.shape[0])[pad:-pad, pad:-pad]


def _small_holes_filled(footprint: np.ndarray, disc_px: int) -> np.ndarray:
    """Holes narrower than about twice the closing disc are gaps between points, and are filled; wider ones
    (a ring's middle) are the shape's, and stay open."""
    holes, count = ndimage.label(~footprint)
    if count <= 1:
        return footprint
    sizes = np.bincount(holes.ravel())
    outside = np.unique(np.concatenate([holes[0], holes[-1], holes[:, 0], holes[:, -1]]))
    small = sizes <= np.pi * disc_px ** 2   # a hole within a disc of twice the closing radius
    small[0] = False
    small[outside] = False
    return footprint | small[holes]


def height_map(points, footprint: np.ndarray | None = None) -> np.ndarray:
    """(n, n) top height (metres) inside the footprint, STAGE_TOP outside it."""
    ij, z, n = _pixels(points)
    top = np.full((n, n), STAGE_TOP)
    np.maximum.at(top, (ij[:, 0], ij[:, 1]), z)
    top = ndimage.grey_dilation(top, footprint=_disc(int(round(close_radius(len(ij)) / PIXEL))))
    fp = silhouette(points) if footprint is None else footprint
    return np.where(fp, np.maximum(top, STAGE_TOP), STAGE_TOP)


def silhouette_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two footprints (silhouette()); 1 when both are empty."""
    union = np.count_nonzero(a | b)
    return np.count_nonzero(a & b) / union if union else 1.0


def shape_scores(result, target) -> dict:
    """{"iou": top-view silhouette intersection over union (1: the same outline seen from above),
    "height_error_mm": mean |top height difference| over the union of both footprints}."""
    sa, sb = silhouette(result), silhouette(target)
    union = sa | sb
    if not union.any():
        return {"iou": 1.0, "height_error_mm": 0.0}
    iou = silhouette_iou(sa, sb)
    diff = np.abs(height_map(result, sa) - height_map(target, sb))[union]
    return {"iou": float(iou), "height_error_mm": float(diff.mean() * 1000.0)}
