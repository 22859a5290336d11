"""The target shape library, and loading a user's own target.

Each target is a 2048-point cloud of a solid's whole surface, bottom face included (fusion closes the base
at the stage height), robot frame, metres. Every solid stands on the stage (base at z = 0.2275) with its
footprint's centroid at the stage centre (0.6, 0), and has the start cylinder's volume
V0 = pi * 0.03^2 * 0.025 m^3 (clay is incompressible): one dimension of each is solved for V0, the others
are fixed proportions:

- X: two crossed bars at +-45 deg, each length L and width L/3, 2.5 cm tall; L solved (about 7.1 cm).
- T: a bar L x L/3 (along y) on a stem (2L/3) x L/3 (along -x), 2.5 cm tall; L solved (about 7.1 cm).
- square: a square prism 3 cm tall; side solved (about 4.9 cm).
- line: a bar 9 cm long along x, 3 cm tall; width solved (about 2.6 cm).
- cylinder: taller and narrower than the start: 4.5 cm diameter; height solved (about 4.4 cm).
- triangle: an equilateral triangular prism 3 cm tall, a vertex towards +x; side solved (about 7.4 cm).
- cone: 3.8 cm base radius; height solved (about 4.7 cm).
- pyramid: a square pyramid with a 6.5 cm base; height solved (about 5.0 cm).

Round shapes are 256-gons, and the volume is solved for the polygon actually sampled. Sampling is
deterministic: 16384 points uniform by area from a fixed seed (one per shape), then farthest point sampling
from index 0 down to 2048 for even coverage. `python -m services.planner.targets` rebuilds targets.npz.
"""
from __future__ import annotations

import os
import zipfile
import zlib

import numpy as np

from sculptbot.interfaces.cloud import MAX_POINTS, MIN_POINTS
from sculptbot.interfaces.shape_metrics import HALF_WINDOW

STAGE_TOP = 0.2275
STAGE_CENTRE = np.array([0.6, 0.0])
START_VOLUME = np.pi * 0.03 ** 2 * 0.025
POINTS = 2048
LIBRARY = os.path.join(os.path.dirname(os.path.abspath(__file__)), "targets.npz")
NAMES = ("X", "T", "square", "line", "cylinder", "triangle", "cone", "pyramid")
# The reachable targets (`sculptbot targets reachable`, sculptbot/apps/commands/targets.py): per library shape,
# the clay a stored sequence of at most 8 grasps leaves on the simulated stage. Named "reachable/X" etc.
REACHABLE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "reachable.npz")
REACHABLE_PREFIX = "reachable/"
REACHABLE_FIELDS = ("actions", "cloud", "cd_ideal", "floor_cd", "fidelity")
_OVERSAMPLE = 16384
# A user's target (check_cloud): at most OUTSIDE_ALLOWED of its points (a scanner's strays) may lie more than
# TARGET_SLACK below the stage top, or outside the square the clay can be shaped in: the top-view IoU's window
# (sculptbot/interfaces/shape_metrics.py HALF_WINDOW), which holds every library and reachable target.
TARGET_SLACK = 0.005
REACH_HALF_WIDTH = HALF_WINDOW
OUTSIDE_ALLOWED = 0.05
MIN_SPAN = 0.005


# ------------------------------------------------------------------------------------ geometry helpers

def polygon_area_centroid(poly: np.ndarray) -> tuple[float, np.ndarray]:
    """Shoelace area and area centroid of a simple counter-clockwise polygon (V, 2)."""
    x, y = poly[:, 0], poly[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    area = cross.sum() / 2.0
    centroid = np.array([((x + xn) * cross).sum(), ((y + yn) * cross).sum()]) / (6.0 * area)
    return float(area), centroid


def _fan(poly: np.ndarray, apex: np.ndarray, base_z: float) -> np.ndarray:
    """Triangles (T, 3, 3) from apex to each polygon edge at base_z."""
    a = np.column_stack([poly, np.full(len(poly), base_z)])
    b = np.roll(a, -1, axis=0)
    return np.stack([np.broadcast_to(apex, a.shape), a, b], axis=1)


def _sample_triangles(tris: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    area = 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)
    idx = rng.choice(len(tris), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1  # fold the unit square onto the triangle: uniform by area
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tris[idx]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])


def inside_polygon(poly: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Even-odd rule point-in-polygon, vectorised over points and edges."""
    x, y = pts[:, 0:1], pts[:, 1:2]
    x0, y0 = poly[:, 0], poly[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    crosses = ((y0 > y) != (y1 > y)) & (x < (x1 - x0) * (y - y0) / np.where(y1 == y0, 1e-30, y1 - y0) + x0)
    return crosses.sum(axis=1) % 2 == 1


def _sample_in_polygon(poly: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    lo, hi = poly.min(axis=0), poly.max(axis=0)
    out = np.empty((0, 2))
    while len(out) < n:  # rejection from the bounding box
        cand = lo + rng.random((2 * n, 2)) * (hi - lo)
        out = np.vstack([out, cand[inside_polygon(poly, cand)]])
    return out[:n]


def sample_prism(poly: np.ndarray, height: float, n: int, rng: np.random.Generator) -> np.ndarray:
    """A polygon extruded from z = 0 to height: walls, top and bottom, each share by its area."""
    area, _ = polygon_area_centroid(poly)
    edges = np.roll(poly, -1, axis=0) - poly
    lengths = np.linalg.norm(edges, axis=1)
    wall = lengths.sum() * height
    counts = rng.multinomial(n, np.array([wall, area, area]) / (wall + 2 * area))
    e = rng.choice(len(poly), size=counts[0], p=lengths / lengths.sum())
    side = np.column_stack([poly[e] + rng.random(counts[0])[:, None] * edges[e], height * rng.random(counts[0])])
    top = np.column_stack([_sample_in_polygon(poly, counts[1], rng), np.full(counts[1], height)])
    bottom = np.column_stack([_sample_in_polygon(poly, counts[2], rng), np.zeros(counts[2])])
    return np.vstack([side, top, bottom])


def sample_pointed(poly: np.ndarray, height: float, n: int, rng: np.random.Generator) -> np.ndarray:
    """A cone over a polygon base (a cone, a pyramid) with its apex above the base's centroid."""
    _, c = polygon_area_centroid(poly)
    tris = np.concatenate([_fan(poly, np.array([c[0], c[1], height]), 0.0), _fan(poly[::-1], np.array([c[0], c[1], 0.0]), 0.0)])
    return _sample_triangles(tris, n, rng)


def farthest_points(points: np.ndarray, n: int) -> np.ndarray:
    """Farthest point sampling from index 0 (deterministic)."""
    chosen = np.zeros(n, dtype=np.int64)
    dist = np.linalg.norm(points - points[0], axis=1)
    for i in range(1, n):
        chosen[i] = int(np.argmax(dist))
        dist = np.minimum(dist, np.linalg.norm(points - points[chosen[i]], axis=1))
    return points[chosen]


def _circle(r: float, k: int = 256) -> np.ndarray:
    t = np.linspace(0, 2 * np.pi, k, endpoint=False)
    return r * np.column_stack([np.cos(t), np.sin(t)])


def _rect(w: float, h: float) -> np.ndarray:
    return np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]])


def rotate_polygon(poly: np.ndarray, deg: float) -> np.ndarray:
    """The polygon turned counter-clockwise by deg degrees about the origin."""
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return poly @ np.array([[c, s], [-s, c]])


def _plus(length: float) -> np.ndarray:
    a, b = length / 2, length / 6
    return np.array([[a, -b], [a, b], [b, b], [b, a], [-b, a], [-b, b], [-a, b], [-a, -b], [-b, -b], [-b, -a],
                     [b, -a], [b, -b]])


def _tee(length: float) -> np.ndarray:
    """Bar along y at the top (+x), stem towards -x; both length/3 wide."""
    w, s = length / 3, length - length / 3
    return np.array([[-s, -w / 2], [0, -w / 2], [0, -length / 2], [w, -length / 2], [w, length / 2], [0, length / 2],
                     [0, w / 2], [-s, w / 2]])


def scale_to_area(unit_poly: np.ndarray, area: float) -> np.ndarray:
    """Scale a polygon (made at size 1) to the given area."""
    return unit_poly * np.sqrt(area / polygon_area_centroid(unit_poly)[0])


# ------------------------------------------------------------------------------------------- shapes

def shape_spec(name: str) -> tuple[str, np.ndarray, float]:
    """(kind "prism" | "pointed", footprint polygon (counter-clockwise, centroid at 0), height)."""
    v = START_VOLUME
    if name == "X":
        kind, poly, h = "prism", scale_to_area(rotate_polygon(_plus(1.0), 45), v / 0.025), 0.025
    elif name == "T":
        kind, poly, h = "prism", scale_to_area(_tee(1.0), v / 0.025), 0.025
    elif name == "square":
        kind, poly, h = "prism", scale_to_area(_rect(1.0, 1.0), v / 0.03), 0.03
    elif name == "line":
        kind, poly, h = "prism", _rect(0.09, v / (0.09 * 0.03)), 0.03
    elif name == "cylinder":
        poly = _circle(0.0225)
        kind, h = "prism", v / polygon_area_centroid(poly)[0]
    elif name == "triangle":
        tri = np.array([[1.0, 0.0], [np.cos(2 * np.pi / 3), np.sin(2 * np.pi / 3)],
                        [np.cos(4 * np.pi / 3), np.sin(4 * np.pi / 3)]])
        kind, poly, h = "prism", scale_to_area(tri, v / 0.03), 0.03
    elif name == "cone":
        poly = _circle(0.038)
        kind, h = "pointed", 3 * v / polygon_area_centroid(poly)[0]
    elif name == "pyramid":
        poly = _rect(0.065, 0.065)
        kind, h = "pointed", 3 * v / polygon_area_centroid(poly)[0]
    else:
        raise KeyError(f"unknown target {name!r}; library targets: {', '.join(NAMES)}")
    _, c = polygon_area_centroid(poly)
    return kind, poly - c, float(h)


def make_target(name: str, n: int = POINTS) -> np.ndarray:
    """The (n, 3) float32 surface cloud of a library shape, robot frame (deterministic)."""
    kind, poly, h = shape_spec(name)
    return solid_cloud(kind, poly, h, zlib.crc32(name.encode()), n)  # a fixed seed per shape


def solid_cloud(kind: str, poly: np.ndarray, height: float, seed: int, n: int = POINTS) -> np.ndarray:
    """(n, 3) float32 surface cloud of a solid ("prism" or "pointed") over a footprint polygon (metres,
    counter-clockwise, about the stage centre: its centroid at 0 unless moved on purpose) standing on the
    stage, robot frame: how every library target is made,
    and any shape of a user's (scripts/unseen_targets.py)."""
    rng = np.random.default_rng(seed)
    sampler = sample_prism if kind == "prism" else sample_pointed
    dense = sampler(poly, height, _OVERSAMPLE, rng)
    pts = farthest_points(dense, n)
    pts[:, :2] += STAGE_CENTRE
    pts[:, 2] += STAGE_TOP
    return pts.astype(np.float32)


def build_library(path: str = LIBRARY) -> None:
    np.savez_compressed(path, **{name: make_target(name) for name in NAMES})


# -------------------------------------------------------------------------------------------- loading

_cache: dict[str, np.ndarray] = {}


def library_names() -> list[str]:
    return list(NAMES)


def load_reachable_file(path: str = REACHABLE) -> dict[str, dict]:
    """{shape: {"actions" (K, 5), "cloud" (2048, 3), "cd_ideal" (K + 1,), "floor_cd" (R,), "fidelity"}}, or a
    ValueError where the file is not one of these (another .npz, not an .npz at all)."""
    if not zipfile.is_zipfile(path):   # numpy would say "pickled data" of any other file
        raise ValueError(f"{path}: not a reachable-targets file (not an .npz archive)")
    with np.load(path, allow_pickle=False) as z:
        files = set(z.files)
        shapes = sorted({k.split("/")[0] for k in files}, key=lambda s: NAMES.index(s) if s in NAMES else 99)
        lacking = [f"{s}/{f}" for s in shapes for f in REACHABLE_FIELDS if f"{s}/{f}" not in files]
        if not files or lacking:
            raise ValueError(f"{path}: not a reachable-targets file (it lacks {', '.join(lacking[:3]) or 'everything'}"
                             f"; each shape has {', '.join(REACHABLE_FIELDS)})")
        return {s: {f: (str(z[f"{s}/{f}"]) if f == "fidelity" else z[f"{s}/{f}"]) for f in REACHABLE_FIELDS}
                for s in shapes}


def save_reachable_file(path: str, targets: dict[str, dict]) -> None:
    """Atomic rewrite (an interrupted build keeps every shape finished before)."""
    flat = {f"{s}/{f}": np.asarray(v[f]) for s, v in targets.items() for f in REACHABLE_FIELDS}
    tmp = path + ".tmp.npz"
    np.savez_compressed(tmp, **flat)
    os.replace(tmp, path)


def reachable_floors(path: str = REACHABLE) -> dict[str, float]:
    """{"reachable/<shape>": observation floor}: the mean CD between observations of the target's own clay,
    what a perfect planner scores ({} where the file has not been built)."""
    if not os.path.exists(path):
        return {}
    return {REACHABLE_PREFIX + s: float(np.mean(v["floor_cd"])) for s, v in load_reachable_file(path).items()}


def reachable_names() -> list[str]:
    if not os.path.exists(REACHABLE):
        return []
    return [REACHABLE_PREFIX + s for s in load_reachable_file(REACHABLE)]


POINT_CLOUD_FILES = (".ply", ".pcd", ".xyz", ".pts")   # the open3d point-cloud formats accepted


def load_target(name_or_path: str) -> np.ndarray:
    """A library target by name ("X"), a reachable one ("reachable/X"), or a user's file of (N, 3) points
    (robot frame, metres): a .npy array, or a point cloud open3d reads (.ply, .pcd, .xyz, .pts)."""
    if str(name_or_path).startswith(REACHABLE_PREFIX) and not os.path.exists(name_or_path):
        shape = name_or_path[len(REACHABLE_PREFIX):]
        known = load_reachable_file(REACHABLE) if os.path.exists(REACHABLE) else {}
        if shape not in known:
            raise ValueError(f"target {name_or_path!r}: no such reachable target (there are: "
                             f"{', '.join(REACHABLE_PREFIX + k for k in known) or 'none; run sculptbot targets reachable'})")
        return known[shape]["cloud"].astype(np.float32)
    if name_or_path in NAMES:
        if not _cache:
            with np.load(LIBRARY) as z:
                _cache.update({k: z[k] for k in z.files})
        return _cache[name_or_path].copy()
    path = str(name_or_path)
    if not os.path.exists(path):
        raise ValueError(f"target {path!r} is neither a library target ({', '.join(NAMES)}) nor an existing file")
    ext = os.path.splitext(path)[1].lower()
    if ext == ".npy":
        try:
            pts = np.load(path, allow_pickle=False)
        except Exception as exc:
            raise ValueError(f"target file {path}: not a readable .npy array ({exc})") from exc
    elif ext in POINT_CLOUD_FILES:
        import open3d as o3d
        # a scanner's organised cloud holds NaN where it saw nothing: those are not points
        cloud = o3d.io.read_point_cloud(path, format=ext[1:], remove_nan_points=True, remove_infinite_points=True)
        pts = np.asarray(cloud.points)
        if len(pts) == 0:
            raise ValueError(f"target file {path}: no points could be read (not a point cloud {ext[1:].upper()}?)")
    else:
        raise ValueError(f"target file {path}: expected a .npy array or a point cloud "
                         f"({', '.join(POINT_CLOUD_FILES)})")
    return check_cloud(pts, path)


def check_cloud(pts, what: str) -> np.ndarray:
    """(N, 3) finite points of a solid on the stage, within reach, else a clear error naming what is wrong
    (millimetres, the camera frame and a wrong scale are the usual mistakes)."""
    pts = np.asarray(pts)
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.issubdtype(pts.dtype, np.number) or np.iscomplexobj(pts):
        raise ValueError(f"target {what}: expected (N, 3) real numeric points, got shape {pts.shape} dtype {pts.dtype}")
    if len(pts) < MIN_POINTS:
        raise ValueError(f"target {what}: {len(pts)} points; at least {MIN_POINTS} needed")
    if len(pts) > MAX_POINTS:
        raise ValueError(f"target {what}: {len(pts)} points; at most {MAX_POINTS} travel in a plan request "
                         "(downsample it, e.g. open3d's voxel_down_sample or farthest point sampling)")
    if not np.isfinite(pts).all():
        raise ValueError(f"target {what}: contains NaN or inf")
    pts = pts.astype(np.float64)
    centre = pts.mean(axis=0)
    where = f"({STAGE_CENTRE[0]}, {STAGE_CENTRE[1]}, z >= {STAGE_TOP})"
    if np.linalg.norm(centre[:2] - STAGE_CENTRE) > 0.1 or not (STAGE_TOP - 0.05 < centre[2] < STAGE_TOP + 0.15):
        unit = " (millimetres? divide by 1000)" if np.abs(centre).max() > 100 else ""
        raise ValueError(f"target {what}: centred at {np.round(centre, 4).tolist()}, not on the stage at {where}: "
                         f"robot frame, metres expected{unit}")
    below = float(np.mean(pts[:, 2] < STAGE_TOP - TARGET_SLACK))
    if below > OUTSIDE_ALLOWED:
        raise ValueError(f"target {what}: {below:.0%} of its points are below the stage top (z < "
                         f"{STAGE_TOP - TARGET_SLACK:.4f}); a target stands on the stage at {where}")
    outside = float(np.mean(np.abs(pts[:, :2] - STAGE_CENTRE).max(axis=1) > REACH_HALF_WIDTH))
    if outside > OUTSIDE_ALLOWED:
        raise ValueError(f"target {what}: {outside:.0%} of its points lie more than {REACH_HALF_WIDTH * 100:.0f} cm "
                         f"from the stage centre in x or y, where the clay (6 cm across) cannot be shaped and the "
                         f"IoU is not measured: scaled wrong?")
    span = float(np.ptp(pts[:, :2], axis=0).max())
    if span < MIN_SPAN:
        raise ValueError(f"target {what}: its points span {span * 1000:.1f} mm across; a shape to sculpt spans "
                         f"at least {MIN_SPAN * 1000:.0f} mm")
    return pts.astype(np.float32)


if __name__ == "__main__":
    build_library()
    print(f"wrote {LIBRARY}")
