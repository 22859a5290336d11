"""The centroid approximator's edge relaxation (approximator.relax) compiled per candidate with numba.

In torch the relaxation is a dozen whole-batch ops per sweep over (edges x candidates x 3) tensors, each a pass
through memory, 20 sweeps: 0.33-0.43 s at 2500 actions on one thread (measured 2026-12-18, when
dynamics.fast_next_centroids ran it so). Here each candidate's 64 centres and 256 edges stay in cache through
all its sweeps: 0.10-0.12 s (BENCHMARKS.md, "Model service", "approximator (fast)"). Same Jacobi update in
float32; a candidate stops at its own convergence rather than the batch's,
which differs by less than the 1e-7 convergence threshold (tests/test_dynamics.py compares with the reference).
Compiled without the GIL, so the model service's worker threads run it side by side.
"""
from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, nogil=True)
def relax_each(points, held, i, j, rest, min_edge, max_edge, sweeps):
    """points (B, N, 3) float32, relaxed in place and returned; held (B, N) bool; edges i -> j (E,) int64;
    rest (E,) float32, the state's edge lengths (an edge already outside [min_edge, max_edge] keeps its own)."""
    f32 = np.float32
    n, e_n = points.shape[1], i.shape[0]
    lo = np.minimum(rest, f32(min_edge))
    hi = np.maximum(rest, f32(max_edge))
    ci, cj = np.empty(e_n, np.float32), np.empty(e_n, np.float32)
    count, step = np.empty(n, np.float32), np.empty((n, 3), np.float32)
    for b in range(points.shape[0]):
        p = points[b]
        count[:] = 0
        for e in range(e_n):                  # each free end of an edge moves its share of the violation
            wi = f32(0.0) if held[b, i[e]] else f32(1.0)
            wj = f32(0.0) if held[b, j[e]] else f32(1.0)
            share = max(wi + wj, f32(1e-9))
            ci[e], cj[e] = wi / share, -wj / share
            count[i[e]] += wi
            count[j[e]] += wj
        for k in range(n):
            count[k] = max(count[k], f32(1.0))
        for _ in range(sweeps):
            step[:] = 0
            moved = False
            for e in range(e_n):
                a, c = i[e], j[e]
                dx, dy, dz = p[c, 0] - p[a, 0], p[c, 1] - p[a, 1], p[c, 2] - p[a, 2]
                length = max(np.sqrt(dx * dx + dy * dy + dz * dz), f32(1e-9))
                violation = length - min(max(length, lo[e]), hi[e])
                moved |= abs(violation) >= f32(1e-7)
                r = violation / length
                step[a, 0] += dx * r * ci[e]
                step[a, 1] += dy * r * ci[e]
                step[a, 2] += dz * r * ci[e]
                step[c, 0] += dx * r * cj[e]
                step[c, 1] += dy * r * cj[e]
                step[c, 2] += dz * r * cj[e]
            if not moved:
                break
            for k in range(n):                # Jacobi averaging: order-independent, deterministic
                for d in range(3):
                    p[k, d] += step[k, d] / count[k]
    return points
