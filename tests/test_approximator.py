"""Centroid physics approximator: pushes what the fingers sweep, leaves the rest, batches actions."""
from __future__ import annotations

import numpy as np
import torch

from services.model.approximator import approximate_next_centroids


def _cylinder_centroids(n=64, seed=0):
    rng = np.random.default_rng(seed)
    th = rng.uniform(0, 2 * np.pi, n)
    r = 0.03 * np.sqrt(rng.uniform(0, 1, n))
    z = rng.uniform(0.2275, 0.2525, n)
    return torch.tensor(np.stack([0.6 + r * np.cos(th), r * np.sin(th), z], 1), dtype=torch.float32)


def test_grasp_that_misses_changes_nothing():
    c = _cylinder_centroids()
    far = torch.tensor([[0.6, 0.0, 0.26, 0.0, 0.01]])  # fingertips above the clay top
    np.testing.assert_allclose(approximate_next_centroids(c, far)[0], c, atol=1e-6)


def test_squeezed_centroids_end_on_the_finger_faces():
    c = _cylinder_centroids()
    d = 0.02
    out = approximate_next_centroids(c, torch.tensor([[0.6, 0.0, 0.2, 0.0, d]]))[0]
    band = (c[:, 1].abs() <= 0.009)  # under the fingers (closing along x)
    assert band.sum() > 5
    assert float(((out[band, 0] - 0.6).abs()).max()) <= (d + 0.001) / 2 + 1e-6
    assert float(((c[band, 0] - 0.6).abs()).max()) > 0.02  # there was something to push


def test_batch_equals_one_by_one_and_is_deterministic():
    c = _cylinder_centroids(seed=1)
    actions = torch.tensor([[0.6, 0.0, 0.2, 30.0, 0.01], [0.58, 0.01, 0.23, -60.0, 0.03], [0.62, 0, 0.2, 89, 0.005]])
    batch = approximate_next_centroids(c, actions)
    for k in range(len(actions)):
        np.testing.assert_allclose(batch[k], approximate_next_centroids(c, actions[k:k + 1])[0], atol=1e-6)
    assert torch.equal(batch, approximate_next_centroids(c, actions))


def test_yaw_is_symmetric_modulo_180():
    c = _cylinder_centroids(seed=2)
    a = approximate_next_centroids(c, torch.tensor([[0.6, 0.0, 0.2, 45.0, 0.02], [0.6, 0.0, 0.2, -135.0, 0.02]]))
    np.testing.assert_allclose(a[0], a[1], atol=1e-5)
