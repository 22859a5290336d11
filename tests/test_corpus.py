"""Procedural pretraining corpus: deterministic, unit sphere, every family valid, unions hollow."""
from __future__ import annotations

import numpy as np
import pytest

from services.model import corpus as C


def test_corpus_is_deterministic_and_normalised():
    a = C.make_corpus(12, seed=5)
    b = C.make_corpus(12, seed=5)
    assert a.shape == (12, 2048, 3) and a.dtype == np.float32
    assert np.array_equal(a, b)
    assert np.isfinite(a).all()
    assert np.allclose(np.linalg.norm(a, axis=2).max(1), 1.0, atol=1e-5)
    assert np.abs(a.mean(1)).max() < 1e-5
    # A slice of the corpus is the same as the same shapes generated inside the whole corpus.
    assert np.array_equal(C.make_corpus(4, seed=5, start=8), a[8:])
    assert not np.array_equal(C.make_corpus(2, seed=6), a[:2])


def test_train_and_heldout_seeds_differ():
    assert C.TRAIN_SEED != C.HELDOUT_SEED
    assert not np.allclose(C.make_corpus(1, C.TRAIN_SEED), C.make_corpus(1, C.HELDOUT_SEED))


def test_points_have_no_index_structure():
    # Point-BERT's FPS starts at index 0: the first points must not all come from one face.
    rng = np.random.default_rng(0)
    pts = C.make_shape(rng)
    assert len(np.unique(pts.round(5), axis=0)) > 1900      # few duplicates


@pytest.mark.parametrize("surface", [
    C.Box([0.5, 0.3, 0.2]), C.Frustum(0.4, 0.4, 1.0), C.Frustum(0.5, 0.0, 0.8), C.Frustum(0.5, 0.2, 0.6),
    C.Superquadric([0.6, 0.4, 0.3], 0.4, 1.2), C.Torus(0.6, 0.2), C.Capsule(0.3, 0.8),
    C.Extrusion(C.random_polygon(np.random.default_rng(1)), 0.5)])
def test_samples_lie_on_the_surface_not_inside(surface):
    rng = np.random.default_rng(2)
    pts = surface.sample(2000, rng)
    assert pts.shape == (2000, 3) and np.isfinite(pts).all()
    assert not surface.inside(pts).any()                      # on the boundary
    # Points pushed slightly toward the centroid are mostly inside (closed surfaces).
    shrunk = pts + 1e-3 * (pts.mean(0) - pts) / (np.linalg.norm(pts.mean(0) - pts, axis=1, keepdims=True) + 1e-9)
    if not isinstance(surface, C.Torus):                      # the torus' centroid is in its hole
        assert surface.inside(shrunk).mean() > 0.6


def test_box_sampling_is_uniform_in_area():
    box = C.Box([1.0, 0.5, 0.25])
    pts = box.sample(40_000, np.random.default_rng(3))
    on_x_faces = np.isclose(np.abs(pts[:, 0]), 1.0).mean()
    assert on_x_faces == pytest.approx(0.5 * 0.25 / (1 * 0.5 + 0.5 * 0.25 + 1 * 0.25), abs=0.01)


def test_frustum_side_density_follows_radius():
    cone = C.Frustum(1.0, 0.0, 1.0)
    pts = cone.sample(40_000, np.random.default_rng(4))
    side = pts[pts[:, 2] > -0.5 + 1e-9]
    # On a cone the area below mid-height is 3/4 of the side area.
    assert (side[:, 2] < 0).mean() == pytest.approx(0.75, abs=0.01)


def test_union_drops_points_inside_other_parts():
    a = C.Placed(C.Box([0.5, 0.5, 0.5]), np.eye(3), [0, 0, 0])
    b = C.Placed(C.Box([0.5, 0.5, 0.5]), np.eye(3), [0.5, 0, 0])
    u = C.Union([a, b])
    pts = u.sample(3000, np.random.default_rng(5))
    assert not a.inside(pts).any() and not b.inside(pts).any()
    assert pts[:, 0].min() >= -0.5 - 1e-9 and pts[:, 0].max() <= 1.0 + 1e-9


def test_letters_and_point_in_polygon():
    for ch in C.LETTERS:
        pts = C.letter(ch, 0.5, 0.6).sample(1024, np.random.default_rng(6))
        assert pts.shape == (1024, 3) and np.isfinite(pts).all()
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]])
    inside = C._point_in_polygon(np.array([[0.5, 0.5], [1.5, 0.5], [-0.1, 0.2]]), square)
    assert inside.tolist() == [True, False, False]


def test_random_rotation_is_proper():
    r = C.random_rotation(np.random.default_rng(7))
    assert np.allclose(r @ r.T, np.eye(3), atol=1e-9) and np.linalg.det(r) == pytest.approx(1.0)
