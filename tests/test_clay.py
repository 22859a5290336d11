"""Realism, determinism and API tests of the simulated clay (services/world/clay.py).

One simulator per fidelity per module (Taichi is initialised once per process). The 10-grasp chains run
at the fast fidelity; the default fidelity gets a shorter chain with the same checks.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from services.world.clay import (CLAY_HEIGHT, CLAY_RADIUS, DOMAIN, FINGER_HEIGHT, FINGER_THICK, FINGER_WIDTH,
                                 STAGE_RADIUS, STAGE_TOP, STAGE_XY, ClaySim, neck_extent, neck_width)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LOW = np.array([0.55, -0.035, 0.19, -90.0, 0.005])
HIGH = np.array([0.63, 0.035, 0.25, 90.0, 0.05])


def random_actions(n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(LOW, HIGH, size=(n, 5))


def finger_frame(p: np.ndarray, a) -> tuple[np.ndarray, np.ndarray]:
    """Coordinates along the closing axis and across it, relative to the grasp centre."""
    th = math.radians(a[3])
    r = p[:, :2] - a[:2]
    return r @ [math.cos(th), math.sin(th)], r @ [-math.sin(th), math.cos(th)]


def inside_fingers(p: np.ndarray, a) -> int:
    """Particles strictly inside either closed finger box (executed z, separation d)."""
    along, lat = finger_frame(p, a)
    z = max(a[2], STAGE_TOP + 0.001)
    eps = 1e-5
    in_z = (p[:, 2] > z + eps) & (p[:, 2] < z + FINGER_HEIGHT - eps)
    in_lat = np.abs(lat) < FINGER_WIDTH / 2 - eps
    in_a = (np.abs(along) > a[4] / 2 + eps) & (np.abs(along) < a[4] / 2 + FINGER_THICK - eps)
    return int(np.count_nonzero(in_z & in_lat & in_a))


def squeezed_height(p: np.ndarray, a) -> float:
    """Height of the clay between the closed fingers (their width, |along| < d/2 + 2 mm): the 95th
    percentile of its particles' z, robust to a single peak sagging; the stage top where there is none."""
    along, lat = finger_frame(p, a)
    m = (np.abs(lat) < FINGER_WIDTH / 2) & (np.abs(along) < a[4] / 2 + 0.002)
    return float(np.percentile(p[m, 2], 95)) if m.any() else STAGE_TOP


def run_chain(sim: ClaySim, actions: np.ndarray) -> list[dict]:
    """Run grasps from the start shape, recording what the tests check."""
    sim.reset()
    sp = sim.cfg.spacing
    out = [{"volume": sim.volume()}]
    for a in actions:
        before = sim.particles()
        closed = {}
        reach = a[4] / 2 + FINGER_THICK / 2  # between the closed fingers, not behind them
        info = sim.squeeze(*a, on_closed=lambda p: closed.setdefault("p", p))
        after = sim.particles()
        out.append({
            "a": a, "info": info, "spacing": sp, "volume": sim.volume(), "inside": inside_fingers(closed["p"], a),
            "span_closed": neck_extent(closed["p"], *a[:4], sp, reach),
            "neck_before": neck_width(before, *a[:4], sp), "neck_after": neck_width(after, *a[:4], sp, reach),
            "h_before": squeezed_height(before, a), "h_after": squeezed_height(after, a),
            "in_domain": bool(np.all((after >= sim.origin) & (after <= sim.origin + DOMAIN))),
            # clay spread past the stage's edge may sag below its top; over the stage it never goes in
            "above_stage": bool(np.all(after[np.hypot(after[:, 0] - STAGE_XY[0], after[:, 1] - STAGE_XY[1])
                                             < STAGE_RADIUS, 2] >= STAGE_TOP - 1e-6)),
        })
    return out


@pytest.fixture(scope="module")
def fast() -> ClaySim:
    return ClaySim("fast")


@pytest.fixture(scope="module")
def fast_chain(fast) -> list[dict]:
    return run_chain(fast, random_actions(10, seed=7))


@pytest.fixture(scope="module")
def default_chain() -> tuple[ClaySim, list[dict]]:
    sim = ClaySim("default")
    return sim, run_chain(sim, random_actions(3, seed=11))


def squeezed(rec: dict) -> bool:
    """The fingers squeezed clay: it was > 5 mm wider than d at the grasp line, and when the fingers
    reached d the clay through the grasp centre touched both faces (within a lattice spacing)."""
    lo, hi = rec["span_closed"]
    half, sp = rec["a"][4] / 2, rec["spacing"]
    return rec["neck_before"] > 2 * half + 0.005 and lo <= -half + sp and hi >= half - sp


# ---------------------------------------------------------------- start shape and API
def test_start_shape(fast):
    fast.reset()
    p = fast.particles()
    assert p.dtype == np.float32 and p.shape == (fast.n, 3)
    r = np.hypot(p[:, 0] - STAGE_XY[0], p[:, 1] - STAGE_XY[1])
    assert r.max() <= CLAY_RADIUS and p[:, 2].min() > STAGE_TOP and p[:, 2].max() < STAGE_TOP + CLAY_HEIGHT
    assert abs(fast.volume() / (math.pi * CLAY_RADIUS**2 * CLAY_HEIGHT) - 1) < 0.01


def test_default_fidelity_has_enough_particles(default_chain):
    sim, _ = default_chain
    assert sim.n >= 15000


def test_surface_points_deterministic_distinct_and_on_the_surface(fast):
    fast.reset()
    a, b, c = fast.surface_points(2048, seed=3), fast.surface_points(2048, seed=3), fast.surface_points(2048, 4)
    assert a.shape == (2048, 3) and a.dtype == np.float32
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert len(np.unique(a, axis=0)) == 2048
    # every point lies within ~1.5 lattice spacings of the cylinder's surface (side, top or bottom)
    r = np.hypot(a[:, 0] - STAGE_XY[0], a[:, 1] - STAGE_XY[1])
    gap = np.minimum.reduce([CLAY_RADIUS - r, a[:, 2] - STAGE_TOP, STAGE_TOP + CLAY_HEIGHT - a[:, 2]])
    assert gap.max() < 1.5 * fast.cfg.spacing
    assert np.count_nonzero(a[:, 2] - STAGE_TOP < fast.cfg.spacing) > 200  # bottom face included
    assert np.count_nonzero(STAGE_TOP + CLAY_HEIGHT - a[:, 2] < fast.cfg.spacing) > 200  # top face


def test_state_roundtrip_and_fork_are_exact(fast):
    fast.reset()
    a, b = [0.6, 0.0, 0.23, 30.0, 0.02], [0.58, 0.01, 0.22, -60.0, 0.01]
    start = fast.get_state()
    fork = fast.fork()
    fast.squeeze(*a)
    fork.squeeze(*a)
    assert np.array_equal(fast.particles(), fork.particles())
    after = fast.get_state()
    fork.squeeze(*b)  # the shared engine now holds the fork's state ...
    assert np.array_equal(fast.get_state()["x"], after["x"])  # ... and the original is untouched
    fast.squeeze(*b)  # must run from its own state, not the fork's
    assert np.array_equal(fast.particles(), fork.particles())
    fast.set_state(start)
    fast.squeeze(*a)
    assert np.array_equal(fast.get_state()["x"], after["x"])
    with pytest.raises(ValueError):
        fast.set_state({k: v[:10] if v.ndim else v for k, v in start.items()})


def test_executed_values_are_normalised(fast):
    """rz is wrapped to [-90, 90) and fingertips never go below stage top + 1 mm."""
    fast.reset()
    s0 = fast.get_state()
    info = fast.squeeze(0.6, 0.0, 0.15, 100.0, 0.02)
    assert info["executed"]["z"] == pytest.approx(STAGE_TOP + 0.001) and info["executed"]["rz"] == pytest.approx(-80)
    x1 = fast.get_state()["x"]
    fast.set_state(s0)
    fast.squeeze(0.6, 0.0, STAGE_TOP + 0.001, -80.0, 0.02)
    assert np.array_equal(fast.get_state()["x"], x1)
    with pytest.raises(ValueError):
        fast.squeeze(0.6, 0.0, 0.22, 0.0, 0.09)
    with pytest.raises(ValueError):
        fast.squeeze(0.6, float("nan"), 0.22, 0.0, 0.02)


# ---------------------------------------------------------------- realism over 10 random grasps
def test_volume_stays_within_3_percent(fast_chain):
    v0 = fast_chain[0]["volume"]
    drift = [rec["volume"] / v0 - 1 for rec in fast_chain[1:]]
    assert max(abs(d) for d in drift) < 0.03, drift


def test_neck_matches_d_after_release(fast_chain):
    recs = [r for r in fast_chain[1:] if squeezed(r)]
    assert len(recs) >= 4  # the seeded actions must exercise the property
    errors = [r["neck_after"] - r["a"][4] for r in recs]
    assert max(abs(e) for e in errors) < 0.003, errors


def strong(rec: dict) -> bool:
    """At least 30 % of the clay's width at the grasp line was squeezed out."""
    return rec["neck_before"] - rec["a"][4] >= 0.3 * rec["neck_before"]


def rise(rec: dict) -> float:
    return rec["h_after"] - rec["h_before"]


def check_rises(recs: list[dict]) -> None:
    """Strongly squeezed clay gets > 1 mm taller between the fingers, lightly squeezed clay never loses
    more than 0.5 mm. One strong squeeze per chain may instead extrude sideways (measured: 2 of 33 squeezed
    grasps over 6 seeded fast chains, both pinching a raised top above high fingertips), sinking the top
    by up to 4 mm, never more."""
    strong_recs = [r for r in recs if strong(r)]
    assert sum(rise(r) > 0.001 for r in strong_recs) >= len(strong_recs) - 1, [rise(r) for r in strong_recs]
    assert all(rise(r) > -0.004 for r in strong_recs), [rise(r) for r in strong_recs]
    assert all(rise(r) > -0.0005 for r in recs if not strong(r)), [rise(r) for r in recs]


def test_clay_rises_where_squeezed(fast_chain):
    recs = [r for r in fast_chain[1:] if squeezed(r)]
    assert sum(strong(r) for r in recs) >= 2
    check_rises(recs)
    first = fast_chain[1]  # from the start cylinder: a clean case, it must rise
    assert squeezed(first) and strong(first) and rise(first) > 0.002


def test_no_particle_in_a_finger_or_outside_the_domain(fast_chain):
    for rec in fast_chain[1:]:
        assert rec["inside"] == 0
        lo, hi = rec["span_closed"]
        assert not hi - lo > rec["a"][4] + 1e-4  # closed clay is never wider than the fingers (nan: none)
        assert rec["in_domain"] and rec["above_stage"]


def test_chain_is_stable(fast_chain):
    for rec in fast_chain[1:]:
        assert rec["info"]["finite"]
        assert rec["info"]["max_speed"] < 5.0  # fingers move at 0.8 m/s; an explosion is far faster
    assert sum(r["info"]["contact_pushes"] > 0 for r in fast_chain[1:]) >= 6


def test_default_fidelity_realism(default_chain):
    _, chain = default_chain
    v0 = chain[0]["volume"]
    for rec in chain[1:]:
        assert abs(rec["volume"] / v0 - 1) < 0.03
        assert rec["inside"] == 0 and rec["in_domain"] and rec["info"]["finite"]
        if squeezed(rec):
            assert abs(rec["neck_after"] - rec["a"][4]) < 0.003
    check_rises([r for r in chain[1:] if squeezed(r)])
    assert any(squeezed(r) for r in chain[1:])


# ---------------------------------------------------------------- determinism across processes and threads
CHILD = """
import hashlib, json, sys
from services.world.clay import ClaySim
sim = ClaySim("fast", threads=int(sys.argv[1]))
for a in json.loads(sys.argv[2]):
    sim.squeeze(*a)
st = sim.get_state()
print("HASH", hashlib.sha256(b"".join(st[k].tobytes() for k in sorted(st))).hexdigest())
"""


def test_bitwise_deterministic_across_processes_and_thread_counts(fast):
    actions = random_actions(2, seed=5).tolist()
    hashes = []
    for threads in (1, 2):
        out = subprocess.run([sys.executable, "-c", CHILD, str(threads), json.dumps(actions)], cwd=ROOT,
                             capture_output=True, text=True, timeout=240)
        assert out.returncode == 0, out.stderr[-2000:]
        hashes.append([ln.split()[1] for ln in out.stdout.splitlines() if ln.startswith("HASH")][0])
    fast.reset()
    for a in actions:
        fast.squeeze(*a)
    st = fast.get_state()
    here = hashlib.sha256(b"".join(st[k].tobytes() for k in sorted(st))).hexdigest()
    assert hashes[0] == hashes[1] == here


def test_neck_width_measure():
    """The measure itself, on a synthetic slab 2 cm wide with a lump 3 cm away (behind a finger)."""
    s = 0.001
    g = np.arange(-0.0095, 0.0096, s)
    slab = np.array([[0.6 + u, v, STAGE_TOP + 0.01] for u in g for v in (-0.001, 0.0, 0.001)])
    both = np.vstack([slab, slab[:5] + [0.03, 0, 0]])
    assert neck_width(both, 0.6, 0.0, 0.2, 0.0, s, reach=0.015) == pytest.approx(0.02, abs=1e-6)
    assert neck_width(both, 0.6, 0.0, 0.2, 0.0, s) == pytest.approx(0.032, abs=1e-6)  # lump (to +21.5 mm) in reach
    assert neck_width(both, 0.6, 0.0, 0.2, 90.0, s) == pytest.approx(0.003, abs=1e-6)  # across the slab
    assert math.isnan(neck_width(slab, 0.6, 0.0, 0.25, 0.0, s))  # nothing above the fingertips
