"""Point-cloud geometry in plain PyTorch (no CUDA extensions): FPS, kNN grouping, Chamfer variants.

Chamfer naming (say which one wherever a number is printed):
- `chamfer_l1`: Point-BERT's ChamferDistanceL1, (mean_i min_j |a_i - b_j| + mean_j min_i |b_j - a_i|) / 2,
  non-squared distances. Used as the training loss on local patches.
- `chamfer_l2`: pytorch3d's default, mean squared NN distance in each direction, the two added
  (Point-BERT's ChamferDistanceL2 is the same sum). This is what the SculptBot code reports.
"""
from __future__ import annotations

import torch


def square_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pairwise squared distances, a (B, N, 3), b (B, M, 3) -> (B, N, M); clamped at 0 against rounding."""
    d = -2.0 * torch.bmm(a, b.transpose(1, 2))
    d += (a * a).sum(-1, keepdim=True)
    d += (b * b).sum(-1).unsqueeze(1)
    return d.clamp_min_(0.0)


def farthest_point_sample(xyz: torch.Tensor, n: int, start: int = 0) -> torch.Tensor:
    """Indices (B, n) of farthest point sampling. Starts at index `start` (Point-BERT's pointnet2 FPS
    starts at 0), so the result is a deterministic function of the point order."""
    bsz, num, _ = xyz.shape
    idx = torch.empty(bsz, n, dtype=torch.long, device=xyz.device)
    dist = torch.full((bsz, num), float("inf"), dtype=xyz.dtype, device=xyz.device)
    far = torch.full((bsz,), start, dtype=torch.long, device=xyz.device)
    rows = torch.arange(bsz, device=xyz.device)
    for i in range(n):
        idx[:, i] = far
        centre = xyz[rows, far].unsqueeze(1)                     # B 1 3
        dist = torch.minimum(dist, ((xyz - centre) ** 2).sum(-1))
        far = dist.argmax(-1)
    return idx


def gather_points(xyz: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """xyz (B, N, C), idx (B, ...) -> (B, ..., C)."""
    bsz = xyz.shape[0]
    flat = idx.reshape(bsz, -1)
    out = torch.gather(xyz, 1, flat.unsqueeze(-1).expand(-1, -1, xyz.shape[-1]))
    return out.reshape(*idx.shape, xyz.shape[-1])


def knn(query: torch.Tensor, ref: torch.Tensor, k: int) -> torch.Tensor:
    """Indices (B, Q, k) of the k nearest `ref` points to each `query` point (self included)."""
    return square_distance(query, ref).topk(k, dim=-1, largest=False, sorted=False).indices


def group(xyz: torch.Tensor, num_group: int, group_size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Point-BERT grouping: FPS centres, then the group_size nearest points to each centre, expressed
    relative to it. Returns neighbourhood (B, G, M, 3) and centre (B, G, 3)."""
    centre = gather_points(xyz, farthest_point_sample(xyz, num_group))
    neighbourhood = gather_points(xyz, knn(centre, xyz, group_size)) - centre.unsqueeze(2)
    return neighbourhood, centre


def nn_dist2(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Squared NN distances both ways: a->b (B, N) and b->a (B, M)."""
    d = square_distance(a, b)
    return d.min(2).values, d.min(1).values


def chamfer_l1(a: torch.Tensor, b: torch.Tensor, reduce: bool = True) -> torch.Tensor:
    """Point-BERT CD-L1 (non-squared, mean each way, halved). Per cloud if reduce=False."""
    d1, d2 = nn_dist2(a, b)
    # sqrt of an exact 0 has an infinite gradient; Point-BERT's extension has the same hazard.
    per = (d1.clamp_min(1e-12).sqrt().mean(1) + d2.clamp_min(1e-12).sqrt().mean(1)) / 2
    return per.mean() if reduce else per


def chamfer_l2(a: torch.Tensor, b: torch.Tensor, reduce: bool = True) -> torch.Tensor:
    """pytorch3d-style CD: squared, mean each way, the two added. Per cloud if reduce=False."""
    d1, d2 = nn_dist2(a, b)
    per = d1.mean(1) + d2.mean(1)
    return per.mean() if reduce else per


def normalize_unit_sphere(xyz: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Centre on the centroid and divide by the max radius, per cloud (B, N, 3).
    Returns (normalised, centroid (B, 1, 3), radius (B, 1, 1)) so callers can undo it."""
    centroid = xyz.mean(1, keepdim=True)
    radius = (xyz - centroid).norm(dim=-1).amax(1).clamp_min(1e-9).view(-1, 1, 1)
    return (xyz - centroid) / radius, centroid, radius
