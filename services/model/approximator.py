"""The centroid physics approximator of the paper's code: where the 64 patch centres go under a grasp.

Cheap geometry instead of physics, vectorised over a batch of actions:
1. the two fingers are boxes (FINGER_WIDTH wide, FINGER_HEIGHT tall from the fingertip bottoms up) that sweep
   from the open hand (open_width apart) to d + 1 mm; a centroid inside a finger's swept box is pushed along
   the closing axis onto that finger's final face;
2. a k-nearest-neighbour graph (k = 4) over the state's centroids is relaxed for up to `sweeps` passes,
   keeping every edge between `min_edge` and `max_edge` long, so the clay next to a pushed centroid follows
   (an edge already outside that band keeps its own length as the bound).
   Centroids held by a finger do not move in the relaxation.

Robot frame, metres; actions [x, y, z, rz_deg, d] with z the fingertip-bottom height (DEVELOPERS.md).
The paper's code sweeps from 10 cm (a comment there says 8 cm, the hand's real opening); we use the hand's
8 cm by default.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from sculptbot.interfaces.cell import FINGER_HEIGHT, FINGER_WIDTH  # the cell's fingers


@dataclass(frozen=True)
class ApproximatorConfig:
    open_width: float = 0.08
    clearance: float = 0.001  # the final face is at (d + clearance) / 2 from the grasp centre
    k: int = 4
    sweeps: int = 20
    min_edge: float = 0.0025
    max_edge: float = 0.013
    stage_top: float = 0.2275


def knn_edges(points: torch.Tensor, k: int) -> torch.Tensor:
    """(E, 2) directed edges i -> j to each point's k nearest other points."""
    dist = torch.cdist(points, points)
    dist.fill_diagonal_(float("inf"))
    nbr = dist.topk(k, largest=False).indices  # (N, k)
    src = torch.arange(points.shape[0], device=points.device).repeat_interleave(k)
    return torch.stack([src, nbr.reshape(-1)], dim=1)


def push_by_fingers(centroids: torch.Tensor, actions: torch.Tensor, cfg: ApproximatorConfig):
    """centroids (N, 3), actions (B, 5) -> pushed (B, N, 3) and held (B, N) bool."""
    x, y, z, rz, d = actions.unbind(-1)
    z = torch.clamp(z, min=cfg.stage_top + 0.001)
    th = torch.deg2rad(rz)
    n = torch.stack([torch.cos(th), torch.sin(th)], -1)  # closing axis (B, 2)
    t = torch.stack([-torch.sin(th), torch.cos(th)], -1)  # along the finger faces
    rel = centroids[None, :, :2] - torch.stack([x, y], -1)[:, None, :]  # (B, N, 2)
    a = (rel * n[:, None]).sum(-1)  # coordinate along the closing axis
    b = (rel * t[:, None]).sum(-1)
    face = ((d + cfg.clearance) / 2)[:, None]
    pz = centroids[None, :, 2]
    in_height = (pz >= z[:, None]) & (pz <= (z + FINGER_HEIGHT)[:, None])
    in_width = b.abs() <= FINGER_WIDTH / 2
    swept = (a.abs() >= face) & (a.abs() <= cfg.open_width / 2)
    # Clay between the faces stays; clay the fingers swept over ends up on the faces.
    held = in_height & in_width & swept
    new_a = torch.where(held, torch.sign(a) * face, a)
    shift = (new_a - a)[..., None] * n[:, None, :]  # (B, N, 2)
    pushed = centroids[None].repeat(actions.shape[0], 1, 1)
    pushed[..., :2] = pushed[..., :2] + shift
    return pushed, held


def relax(points: torch.Tensor, held: torch.Tensor, edges: torch.Tensor, rest: torch.Tensor,
          cfg: ApproximatorConfig) -> torch.Tensor:
    """Position-based relaxation of edge lengths into [min_edge, max_edge]; held points stay put.
    An edge already outside that band in the state (`rest` lengths) keeps its own length as the bound, so a
    grasp that touches nothing changes nothing."""
    i, j = edges[:, 0], edges[:, 1]
    lo = torch.minimum(rest, torch.full_like(rest, cfg.min_edge))[None, :, None]
    hi = torch.maximum(rest, torch.full_like(rest, cfg.max_edge))[None, :, None]
    free = (~held).to(points.dtype)[..., None]  # (B, N, 1)
    for _ in range(cfg.sweeps):
        delta = points[:, j] - points[:, i]  # (B, E, 3)
        length = delta.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        target = torch.minimum(torch.maximum(length, lo), hi)
        violation = length - target  # > 0: too long, pull together; < 0: too short, push apart
        if bool((violation.abs() < 1e-7).all()):
            break
        wi, wj = free[:, i], free[:, j]
        share = (wi + wj).clamp_min(1e-9)
        corr = violation * delta / length / share  # each free end moves its share of the violation
        step = torch.zeros_like(points)
        count = torch.zeros_like(points[..., :1])
        step.index_add_(1, i, corr * wi)
        step.index_add_(1, j, -corr * wj)
        count.index_add_(1, i, wi)
        count.index_add_(1, j, wj)
        points = points + step / count.clamp_min(1.0)  # Jacobi averaging: order-independent, deterministic
    return points


def approximate_next_centroids(centroids: torch.Tensor, actions: torch.Tensor,
                               cfg: ApproximatorConfig = ApproximatorConfig()) -> torch.Tensor:
    """centroids (N, 3) of the state, actions (B, 5) -> predicted next centroids (B, N, 3)."""
    if centroids.ndim != 2 or centroids.shape[1] != 3:
        raise ValueError(f"centroids must be (N, 3), got {tuple(centroids.shape)}")
    if actions.ndim != 2 or actions.shape[1] != 5:
        raise ValueError(f"actions must be (B, 5), got {tuple(actions.shape)}")
    centroids, actions = centroids.double(), actions.double()
    edges = knn_edges(centroids, cfg.k)
    rest = (centroids[edges[:, 1]] - centroids[edges[:, 0]]).norm(dim=-1)
    pushed, held = push_by_fingers(centroids, actions, cfg)
    return relax(pushed, held, edges, rest, cfg).to(torch.float32)
