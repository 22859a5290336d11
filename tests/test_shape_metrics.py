"""Silhouette IoU and height error (sculptbot/interfaces/shape_metrics.py) on solids whose answers are known."""
from __future__ import annotations

import numpy as np
import pytest

from sculptbot.interfaces.shape_metrics import shape_scores, silhouette
from services.planner.targets import _circle, _rect, make_target, sample_prism

STAGE = np.array([0.6, 0.0, 0.2275])


def prism(poly, height, seed=0, n=2048):
    pts = sample_prism(poly, height, n, np.random.default_rng(seed))
    return pts + STAGE


def test_same_shape_scores_one_and_zero_whatever_the_sampling():
    a, b = prism(_circle(0.03), 0.025, seed=0), prism(_circle(0.03), 0.025, seed=1)
    s = shape_scores(a, b)
    assert s["iou"] > 0.95 and s["height_error_mm"] < 1.0


def test_footprint_area_matches_the_solid():
    fp = silhouette(prism(_rect(0.04, 0.02), 0.02))
    assert fp.sum() * 1e-6 == pytest.approx(0.04 * 0.02, rel=0.12)      # 1 mm pixels: +1 row and column
    disc = silhouette(prism(_circle(0.03), 0.025))
    assert disc.sum() * 1e-6 == pytest.approx(np.pi * 0.03 ** 2, rel=0.05)


def test_known_overlaps_and_heights():
    # Two 4 x 2 cm rectangles crossing at right angles: intersection 2 x 2, union 12 cm^2 -> IoU 1/3.
    s = shape_scores(prism(_rect(0.04, 0.02), 0.02), prism(_rect(0.02, 0.04), 0.02))
    assert s["iou"] == pytest.approx(1 / 3, abs=0.05)
    # Same footprint, 1 cm taller: the height error is that centimetre.
    s = shape_scores(prism(_circle(0.03), 0.025), prism(_circle(0.03), 0.035))
    assert s["iou"] > 0.95 and s["height_error_mm"] == pytest.approx(10.0, abs=1.0)


def test_library_targets_differ_from_each_other():
    x, t, cyl = make_target("X"), make_target("T"), make_target("cylinder")
    assert shape_scores(x, x)["iou"] == 1.0
    assert shape_scores(x, t)["iou"] < 0.7 and shape_scores(x, cyl)["iou"] < 0.7


@pytest.mark.parametrize("name", ["line", "X", "T"])
def test_a_sparse_sample_of_a_shape_scores_close_to_the_shape(name):
    """A user's target of few points is closed with a wider disc: with the 2048-point disc, a 512-point
    sample of the line scored IoU 0.68 against the line (2026-12-24)."""
    whole = make_target(name)
    for n, least in ((128, 0.85), (512, 0.95)):
        part = whole[np.random.default_rng(n).choice(len(whole), n, replace=False)]
        s = shape_scores(part, whole)
        assert s["iou"] > least and s["height_error_mm"] < 4.0, (n, s)
    # and a wider disc never merges two shapes a dense cloud tells apart
    assert shape_scores(make_target("X")[::8], make_target("T"))["iou"] < 0.75


def test_a_cloud_of_a_few_points_or_one_is_scored_without_running_out_of_memory():
    """The closing disc grew as 1/sqrt(points) without a bound: a one-point cloud ran out of memory."""
    from sculptbot.interfaces.shape_metrics import MAX_CLOSE_RADIUS, close_radius
    assert close_radius(1) == MAX_CLOSE_RADIUS and close_radius(64) < MAX_CLOSE_RADIUS
    one = np.array([[0.6, 0.0, 0.24]])
    scores = shape_scores(one, one)
    assert scores["iou"] == 1.0 and scores["height_error_mm"] == 0.0
