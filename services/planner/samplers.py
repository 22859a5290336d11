"""Candidate grasps for one planning step, as (B, 5) arrays [x, y, z, rz_deg, d] in the robot frame.

The paper's three (docs/NOTES.md §1): its geometric sampler (Algorithm 1), the authors' deployed-code
variant of it (without its double degree conversion), and random shooting; and three of our own for the
planners of our own: `rim` (grasps on the clay's outline), `extent` (squeezes to the target's width) and
`widths` (pinches to the target's width at a grasp line).
Every one takes its randomness from the `rng` it is given (k-means gets an integer random_state drawn from
it), never from global state, and every output is clipped into the paper's ranges.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from sculptbot.interfaces.chamfer import SCALED_ORIGIN, to_scaled  # the code's scaled frame: (p - origin) * 10

from sculptbot.interfaces.action import ACTION_HIGH, ACTION_LOW, clip_actions  # noqa: F401  (the paper's ranges)
from sculptbot.interfaces.action import wrap_yaw as wrap_deg  # noqa: F401
from sculptbot.interfaces.cell import FINGER_WIDTH  # Algorithm 1's end-effector width: one fingertip's
from sculptbot.interfaces.cell import STAGE_TOP


def random_shooting(rng: np.random.Generator, n: int) -> np.ndarray:
    """n actions uniform in the ranges."""
    return ACTION_LOW + rng.random((n, 5)) * (ACTION_HIGH - ACTION_LOW)


def kmeans(points: np.ndarray, clusters: int, random_state: int) -> tuple[np.ndarray, np.ndarray]:
    """(centres (K, 3), labels (N,)). One fixed n_init and a fixed seed: the same call gives the same
    clusters. Fewer points than clusters: K = N.

    On one OpenMP thread: scikit-learn's k-means sums its chunks in an order that depends on the thread
    count, so the same call gave other centres in a process whose thread count differed (a planner
    service against `replay --check` after torch had set one thread; measured: 40 of 360 calls on a
    sculpt recording's states and targets). 2048 points and 45 clusters take milliseconds on one."""
    from sklearn.cluster import KMeans
    from threadpoolctl import threadpool_limits
    pts = np.asarray(points, np.float64)
    k = int(min(clusters, len(pts)))
    with threadpool_limits(limits=1, user_api="openmp"):
        km = KMeans(n_clusters=k, n_init=1, random_state=random_state).fit(pts)
    return km.cluster_centers_, km.labels_


def _seed(rng: np.random.Generator) -> int:
    """One k-means seed for state and target alike: k-means is translation-equivariant, so a target that
    is the state moved gets the same clusters, moved, and the pairs are exact."""
    return int(rng.integers(2**31 - 1))


def _pair(state_c: np.ndarray, target_c: np.ndarray) -> np.ndarray:
    """For each state cluster, the index of the nearest target cluster."""
    dist = np.linalg.norm(state_c[:, None, :] - target_c[None, :, :], axis=-1)
    return np.argmin(dist, axis=1)


def _draw(rng: np.random.Generator, weights: np.ndarray, n: int) -> np.ndarray:
    """n indices drawn with probability proportional to weights (uniform when all are zero: identical
    shapes still get candidates, and the MPC's stop rule ends the run)."""
    w = np.clip(np.asarray(weights, np.float64), 0.0, None)
    p = w / w.sum() if w.sum() > 0 else np.full(len(w), 1.0 / len(w))
    return rng.choice(len(w), size=n, p=p)


def _yaw_deg(delta: np.ndarray) -> np.ndarray:
    """Fingers close along the delta direction: rz = atan2(dy, dx) in degrees, wrapped to [-90, 90)."""
    return wrap_deg(np.degrees(np.arctan2(delta[:, 1], delta[:, 0])))


def geometric(state: np.ndarray, target: np.ndarray, rng: np.random.Generator, n: int = 35,
              clusters: int = 45, ee_width: float = FINGER_WIDTH) -> np.ndarray:
    """The paper's Algorithm 1. k-means on state and on target; each state cluster is paired with its
    nearest target cluster; a pair is drawn with probability proportional to its centroid distance; then
    position = state centroid + 1/2 * unit(delta) * ee_width (delta = target centroid - state centroid, in
    the xy plane, where the fingers move), rz = atan2(delta_y, delta_x), d = 1/2 |target centroid -
    position|, z = the state cluster's height. The paper leaves N open: 45, the deployed code's, is the default."""
    seed = _seed(rng)
    sc, _ = kmeans(state, clusters, seed)
    tc, _ = kmeans(target, clusters, seed)
    tc = tc[_pair(sc, tc)]
    idx = _draw(rng, np.linalg.norm(tc - sc, axis=1), n)
    s, t = sc[idx], tc[idx]
    delta = t - s
    norm_xy = np.linalg.norm(delta[:, :2], axis=1, keepdims=True)
    unit = np.divide(delta[:, :2], norm_xy, out=np.zeros_like(delta[:, :2]), where=norm_xy > 0)
    pos = np.column_stack([s[:, :2] + 0.5 * unit * ee_width, s[:, 2]])
    d = 0.5 * np.linalg.norm(t - pos, axis=1)
    return clip_actions(np.column_stack([pos, _yaw_deg(delta), d]))


def geometric_code(state: np.ndarray, target: np.ndarray, rng: np.random.Generator, n: int = 35,
                   clusters: int = 45) -> np.ndarray:
    """The authors' deployed variant: k-means 45; each state cluster paired with its nearest target cluster,
    the pair scored by its maximum point distance (the farthest a state-cluster point lies from the target
    cluster's nearest point, i.e. the one-sided Hausdorff distance, measured in the code's scaled frame);
    pairs drawn proportionally to that score; grasp at the state cluster centre, rz = atan2(dy, dx) converted
    to degrees once (their code did it twice), d = score / 10 (scaled units back to metres), clipped."""
    sp, tp = to_scaled(state), to_scaled(target)
    seed = _seed(rng)
    sc, slab = kmeans(sp, clusters, seed)
    tc, tlab = kmeans(tp, clusters, seed)
    pair = _pair(sc, tc)
    score = np.zeros(len(sc))
    for i, j in enumerate(pair):  # a tree per target cluster: memory stays linear in the clusters' sizes
        a, b = sp[slab == i], tp[tlab == j]   # (an all-pairs block was 9 GB for 20,000 coincident points)
        score[i] = cKDTree(b).query(a)[0].max() if len(a) and len(b) else 0.0
    idx = _draw(rng, score, n)
    s, t = sc[idx], tc[pair[idx]]
    pos = s / 10.0 + SCALED_ORIGIN
    return clip_actions(np.column_stack([pos, _yaw_deg(t - s), score[idx] / 10.0]))


RIM_BINS = 72          # 5 degree sectors of the clay's outline, seen from above
RIM_DEPTH = 0.02       # how far inside the outline a rim grasp's centre may lie (m): about a finger's width


def rim(state: np.ndarray, rng: np.random.Generator, n: int) -> np.ndarray:
    """n grasps (n, 5) whose centre lies on or just inside the clay's outline seen from above: the grasps
    that change the silhouette (a tab pinched out, a notch pressed in), which a uniform draw over the ranges
    mostly misses: its centre often falls near the rim, but seldom with the yaw and width that pinch along
    it (reports/sculpt/NOTES.md, "cem-rim"). Per grasp: a direction phi from the
    clay's centroid, uniform; the outline's radius R there (the farthest point of that 5 degree sector); the
    centre at R - U(0, RIM_DEPTH); the yaw closing along the rim (phi + 90) for half of them, uniform for the
    rest; z and d uniform in the ranges. Clipped to the ranges."""
    def sector(angle):
        return ((angle + np.pi) / (2 * np.pi) * RIM_BINS).astype(int) % RIM_BINS
    pts = np.asarray(state, np.float64)
    centre = pts[:, :2].mean(0)
    rel = pts[:, :2] - centre
    radius = np.zeros(RIM_BINS)
    np.maximum.at(radius, sector(np.arctan2(rel[:, 1], rel[:, 0])), np.hypot(rel[:, 0], rel[:, 1]))
    phi = rng.uniform(-np.pi, np.pi, n)
    r = radius[sector(phi)] - rng.uniform(0, RIM_DEPTH, n)
    out = random_shooting(rng, n)
    out[:, 0] = centre[0] + np.maximum(r, 0) * np.cos(phi)
    out[:, 1] = centre[1] + np.maximum(r, 0) * np.sin(phi)
    along = rng.random(n) < 0.5
    out[along, 3] = np.degrees(phi[along]) + 90.0
    return clip_actions(out)


EXTENT_YAWS = 36            # closing directions considered per step, 5 degrees apart from a random start
EXTENT_MARGIN = 0.002       # the clay counts as wider than the target along a direction by more than this (m)


def extent(state: np.ndarray, target: np.ndarray, rng: np.random.Generator, n: int) -> np.ndarray:
    """n full-height squeezes that bring the clay's width along a direction down to the target's: the
    grasps that square a disc or narrow it into a bar, which neither the other samplers nor a uniform draw
    propose (a centred squeeze at the stage, yaw and width matched, is about 4e-4 of the ranges' volume).
    Measured from the start cylinder toward square (reports/sculpt/NOTES.md, "Squeezes to the target's
    width"): such a squeeze leaves 0.79 of the start CD on the simulated clay, where cem-rim's own first
    picks left 0.88-0.94, and closing a little narrower (4.6 cm) the model ranks it above those picks.

    Per direction (EXTENT_YAWS of them, from a random offset), the closing axis u: the extent of the clay
    and of the target along u (1st to 99th percentile of the points' projections, so a few stray points of
    an observed cloud do not count). Where the clay is wider than the target by more than EXTENT_MARGIN, a
    grasp may close along u to the target's width (x U(0.9, 1.05)), centred on the middle of the target's
    extent along u (+- 2 mm) and on the clay's centroid across it (+- 3 mm), fingertips 1-7 mm above the
    stage. Directions are drawn in proportion to that excess width (a square is squeezed near its sides,
    most often square on, never across its diagonals, where it is wider than the disc); where the clay fits
    the target's widths everywhere (a target larger than the clay), random shooting's draws stand in."""
    s2, t2 = np.asarray(state, np.float64)[:, :2], np.asarray(target, np.float64)[:, :2]
    yaw = np.radians(rng.uniform(0, 180) + np.arange(EXTENT_YAWS) * 180.0 / EXTENT_YAWS)
    axes = np.stack([np.cos(yaw), np.sin(yaw)], 1)                        # (Y, 2) closing axes
    (s_lo, s_hi), (t_lo, t_hi) = (np.percentile(p @ axes.T, [1, 99], axis=0) for p in (s2, t2))
    excess = np.clip((s_hi - s_lo) - (t_hi - t_lo) - EXTENT_MARGIN, 0, None)
    out = random_shooting(rng, n)
    if not excess.any():
        return clip_actions(out)
    k = rng.choice(EXTENT_YAWS, size=n, p=excess / excess.sum())
    along = (t_lo[k] + t_hi[k]) / 2 + rng.normal(0, 0.002, n)
    across_axes = np.stack([-axes[k, 1], axes[k, 0]], 1)
    across = (s2.mean(0) @ across_axes.T) + rng.normal(0, 0.003, n)
    out[:, :2] = along[:, None] * axes[k] + across[:, None] * across_axes
    out[:, 2] = STAGE_TOP + 0.001 + rng.uniform(0, 0.006, n)
    out[:, 3] = np.degrees(yaw[k])
    out[:, 4] = (t_hi[k] - t_lo[k]) * rng.uniform(0.9, 1.05, n)
    return clip_actions(out)


WIDTHS_BAND = 0.004         # half the width of the strip across a grasp line whose points count (m)
WIDTHS_MARGIN = 0.002       # the clay is wider than the target at a grasp line by more than this (m)
WIDTHS_MIN_POINTS = 8       # fewer points than this at a line give no width (a sparse strip reads too narrow)


def line_extent(points: np.ndarray, centre: np.ndarray, yaw: np.ndarray, z: np.ndarray,
                band: float = WIDTHS_BAND, chunk: int = 1024) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi), each (m,): where `points` within `band` of each grasp line (centre (m, 2), closing axis at
    yaw (m,) radians), above its fingertip bottoms z (m,) + 2 mm, start and end along the closing axis,
    relative to the centre; NaN where fewer than WIDTHS_MIN_POINTS. In chunks of lines, so that memory
    stays (chunk, N) however many lines."""
    centre, yaw, z = np.atleast_2d(centre), np.atleast_1d(yaw), np.atleast_1d(z)
    u = np.stack([np.cos(yaw), np.sin(yaw)], 1)
    w = np.stack([-u[:, 1], u[:, 0]], 1)
    xy, lo, hi = points[:, :2], np.full(len(yaw), np.nan), np.full(len(yaw), np.nan)
    for a in range(0, len(yaw), chunk):
        b = slice(a, a + chunk)
        across = (xy @ w[b].T - (centre[b] * w[b]).sum(1)).T              # (lines, N)
        near = (np.abs(across) < band) & (points[None, :, 2] > z[b, None] + 0.002)
        along = (xy @ u[b].T - (centre[b] * u[b]).sum(1)).T
        enough = near.sum(1) >= WIDTHS_MIN_POINTS
        lo[b] = np.where(enough, np.where(near, along, np.inf).min(1), np.nan)
        hi[b] = np.where(enough, np.where(near, along, -np.inf).max(1), np.nan)
    return lo, hi


def widths(state: np.ndarray, target: np.ndarray, rng: np.random.Generator, n: int) -> np.ndarray:
    """n pinches, each closing the clay at one grasp line to the target's own width there: the local form
    of `extent`, for targets whose width varies along them (a bar of two widths, an X's arm, a T's stem),
    and the kind of grasp every stored sequence of the reachable targets is made of.

    Per candidate line (4n drawn): a centre on the clay (a state point's x, y, jittered 3 mm), a yaw
    uniform, and fingertip bottoms at the stage (half of them, 1-7 mm up) or uniform in the z range, raised
    to stage + 1 mm as the world raises them (so about two thirds of that half are at the stage too). The
    points of the clay and of the target within WIDTHS_BAND of the line, above the fingertip bottoms + 2 mm,
    give each one's extent along the closing axis (at least WIDTHS_MIN_POINTS of them; the extremes, not
    percentiles: a stray point of a fused cloud makes the clay read wider, which only draws that line more
    often). Where the clay's is wider than the target's by more than WIDTHS_MARGIN, the grasp closes to the
    target's width (x U(0.9, 1.05)) centred on the target's extent, drawn in proportion to that excess;
    where the target has no clay at the line, or the clay nowhere exceeds it, random shooting's draws stand
    in. A target width beyond the d range (5 cm) is clipped to it, as every sampler's output is: such a
    pinch closes narrower than the target, and the scoring, not the sampler, turns it down."""
    s, t = np.asarray(state, np.float64), np.asarray(target, np.float64)
    m = 4 * n
    centre = s[rng.integers(len(s), size=m), :2] + rng.normal(0, 0.003, (m, 2))
    yaw = rng.uniform(-np.pi / 2, np.pi / 2, m)
    u = np.stack([np.cos(yaw), np.sin(yaw)], 1)                          # closing axes (m, 2)
    full = rng.random(m) < 0.5
    z = np.where(full, STAGE_TOP + 0.001 + rng.uniform(0, 0.006, m), rng.uniform(ACTION_LOW[2], ACTION_HIGH[2], m))
    z = np.maximum(z, STAGE_TOP + 0.001)   # the world raises lower fingertips to this (services/world/clay.py)

    (s_lo, s_hi), (t_lo, t_hi) = (line_extent(p, centre, yaw, z) for p in (s, t))
    excess = np.nan_to_num((s_hi - s_lo) - (t_hi - t_lo) - WIDTHS_MARGIN, nan=0.0).clip(0, None)
    out = random_shooting(rng, n)
    if not excess.any():
        return clip_actions(out)
    k = rng.choice(m, size=n, p=excess / excess.sum())
    out[:, :2] = centre[k] + u[k] * ((t_lo[k] + t_hi[k]) / 2)[:, None]
    out[:, 2] = z[k]
    out[:, 3] = np.degrees(yaw[k])
    out[:, 4] = (t_hi[k] - t_lo[k]) * rng.uniform(0.9, 1.05, n)
    return clip_actions(out)
