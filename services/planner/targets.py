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
from index 0 down to 2048 for even coverage. `sculptbot targets library` (or `python -m services.planner.targets`) rebuilds targets.npz.
"""
from __future__ import annotations

import logging
import os
import warnings
import zipfile
import zlib

import numpy as np

from sculptbot.interfaces.cloud import MIN_POINTS
from sculptbot.interfaces.shape_metrics import HALF_WINDOW, PIXEL, height_map, silhouette
from sculptbot.runtime.files import atomic_write
from sculptbot.runtime.mesh_files import MeshFileError, check_regular_file, declared_counts, read_mesh, read_points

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
# A user's target (check_placement): at most OUTSIDE_ALLOWED of its points (a scanner's strays) may lie more than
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
    """Write every library target to `path` (.npz), whole or not at all."""
    clouds = {name: make_target(name) for name in NAMES}

    def write(tmp: str) -> None:
        with open(tmp, "wb") as fh:   # a file, not its name: numpy would add ".npz" to the temporary name
            np.savez_compressed(fh, **clouds)
    atomic_write(path, write)


# -------------------------------------------------------------------------------------------- loading

_cache: dict[str, np.ndarray] = {}


def library_names() -> list[str]:
    return list(NAMES)


def load_reachable_file(path: str = REACHABLE) -> dict[str, dict]:
    """{shape: {"actions" (K, 5), "cloud" (2048, 3), "cd_ideal" (K + 1,), "floor_cd" (R,), "fidelity",
    "settings"}}, or a ValueError where the file is not one of these (another .npz, not an .npz at all).
    "settings": what the shape was made with (`sculptbot targets reachable`: grasps, shortlist, explore, seed,
    fidelity, floor_rounds, model, model_sha256); a shape stored before they were recorded (the committed
    reachable.npz) has {"fidelity": its fidelity} only, the rest unknown."""
    if not zipfile.is_zipfile(path):   # numpy would say "pickled data" of any other file
        raise ValueError(f"{path}: not a reachable-targets file (not an .npz archive)")
    try:
        return _read_reachable(path)
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError) as exc:   # a damaged member: bad CRC, cut
        raise ValueError(f"{path} is damaged ({type(exc).__name__}: {exc}): move it away to build it again") from None


def _read_reachable(path: str) -> dict[str, dict]:
    import json
    with np.load(path, allow_pickle=False) as z:
        files = set(z.files)
        shapes = sorted({k.split("/")[0] for k in files}, key=lambda s: NAMES.index(s) if s in NAMES else 99)
        lacking = [f"{s}/{f}" for s in shapes for f in REACHABLE_FIELDS if f"{s}/{f}" not in files]
        if not files or lacking:
            raise ValueError(f"{path}: not a reachable-targets file (it lacks {', '.join(lacking[:3]) or 'everything'}"
                             f"; each shape has {', '.join(REACHABLE_FIELDS)})")
        out = {s: {f: (str(z[f"{s}/{f}"]) if f == "fidelity" else z[f"{s}/{f}"]) for f in REACHABLE_FIELDS}
               for s in shapes}
        for s, v in out.items():
            problem = _reachable_problem(v)
            if problem:
                raise ValueError(f"{path}: shape {s!r}: {problem}: not a reachable target `sculptbot targets "
                                 "reachable` wrote (move the file away to build it again)")
            v["settings"] = {"fidelity": v["fidelity"]}
            if f"{s}/settings" in files:
                try:
                    v["settings"] = {**json.loads(str(z[f"{s}/settings"])), "fidelity": v["fidelity"]}
                except (ValueError, TypeError) as exc:
                    raise ValueError(f"{path}: {s}/settings is not a JSON object ({exc})") from None
        return out


def _reachable_problem(shape: dict) -> str | None:
    """What makes one stored reachable target unusable, or None."""
    cloud, actions = np.asarray(shape["cloud"]), np.asarray(shape["actions"])
    if cloud.ndim != 2 or cloud.shape[1:] != (3,) or len(cloud) < MIN_POINTS or not np.issubdtype(cloud.dtype, np.floating):
        return f"its cloud is {cloud.shape} {cloud.dtype}, not (N >= {MIN_POINTS}, 3) points"
    if not np.isfinite(cloud).all():
        return "its cloud holds NaN or infinite points"
    if actions.ndim != 2 or actions.shape[1:] != (5,) or not np.isfinite(actions).all():
        return f"its actions are {actions.shape}, not finite (K, 5) grasps"
    floor = np.asarray(shape["floor_cd"], dtype=float) if np.issubdtype(np.asarray(shape["floor_cd"]).dtype, np.number) \
        else np.array([np.nan])
    if floor.ndim != 1 or not len(floor) or not np.isfinite(floor).all() or (floor < 0).any():
        return "its observation floor (floor_cd) is not finite CDs"
    return None


def save_reachable_file(path: str, targets: dict[str, dict]) -> None:
    """Rewritten atomically (sculptbot/runtime/files.py), so an interrupted build keeps every shape finished
    before. A shape's "settings" (a dict) are stored as JSON text beside its fields."""
    import json
    flat = {f"{s}/{f}": np.asarray(v[f]) for s, v in targets.items() for f in REACHABLE_FIELDS}
    flat.update({f"{s}/settings": np.asarray(json.dumps(v["settings"], sort_keys=True))
                 for s, v in targets.items() if v.get("settings")})

    def write(tmp: str) -> None:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **flat)
    atomic_write(path, write)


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


POINT_CLOUD_FILES = (".ply", ".pcd", ".xyz", ".pts")   # the point-cloud formats accepted
MESH_FILES = (".obj", ".stl", ".off", ".gltf", ".glb")  # meshes (and a .ply with faces): their surface is sampled
# A user's target sparser than the library's is measured coarser: the top-view IoU closes its wider gaps
# with a wider disc (sculptbot/interfaces/shape_metrics.py close_radius), and the CD of a full cloud to it
# grows. Random subsets of the line, X and T against the whole scored IoU 0.78-0.88 at 64 points,
# 0.94-0.95 at 256, 0.98 at 512, 0.995 at 1024: below SPARSE_POINTS distinct points, a warning.
SPARSE_POINTS = 1024
# A file of more points is checked and thinned on a random sample of this many (the fractions the checks
# measure hold for it): 5 million points took 12 s to check whole, and memory grows with them.
MAX_POINTS = 1_000_000
# A solid's volume from its top-view height map, against the clay's (which the clay keeps: it is
# incompressible). The library and reachable targets measure 0.95-1.21 x START_VOLUME this way.
VOLUME_RATIO = (0.4, 2.5)       # outside: refused, no sculpture can match it (a scale or unit mistake)
VOLUME_WARN = (0.75, 1.33)      # outside: sculpted, with a warning that the best CD is raised by the mismatch
FLOAT_SLACK = 0.01              # a base this far above the stage top is floating
MAX_TOP = STAGE_TOP + 0.15      # points above this are strays: a tower of the clay's volume 1 cm across stands 22 cm
# A solid's base (its points within BASE_BAND of its lowest ones) covers its footprint (the library's and the
# reachable targets' cover at least 0.79 of it); a mesh without its bottom faces, or a scan from above, covers only
# its outline: below BASE_COVERED, a warning (the clay's base then counts against even a perfect sculpture).
BASE_BAND = 0.003
BASE_COVERED = 0.6
PIECE_SHARE = 0.05              # a separate piece of the footprint this share of it or more: a warning
HOLE_AREA = 1e-4                # m^2: a hole through the footprint this large or more: a warning
# Thinner than this along its narrowest direction (the bulk of its points): no solid, refused (check_solid). The
# clay clamps a squeeze at 1 mm above the stage; the library's thinnest solid is 26 mm wide (the line).
MIN_THICKNESS = 0.002
MERGE_M = 1e-7                  # mesh vertices this close are one (an STL's copies of a vertex: float32 rounding)
log = logging.getLogger(__name__)


def load_target(name_or_path: str) -> np.ndarray:
    """A library target by name ("X"), a reachable one ("reachable/X"), or a user's file (robot frame,
    metres): a .npy array of (N, 3) points, a point cloud (.ply, .pcd, .xyz, .pts) or a mesh (.obj, .stl,
    .off, .gltf, .glb, or a .ply with faces; its surface is sampled). Points that are not finite (a scanner's
    holes) are left out, saying how many; a file of more than 2048 points is thinned to 2048 evenly spread
    ones, as the library's are (farthest point sampling). Refused, naming the problem, unless check_placement
    passes, at least MIN_POINTS distinct points remain (fewer than SPARSE_POINTS: a warning), and check_volume
    passes."""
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
    if os.path.isdir(path):
        raise ValueError(f"target {path}: is a folder; give a file of points or a mesh")
    try:
        check_regular_file(path)
        pts, open_edges = _read_points(path)
    except MeshFileError as exc:
        raise ValueError(f"target file {exc}") from None
    if pts.ndim == 2 and len(pts) > MAX_POINTS:
        log.warning("target file %s: %d points; a random %d of them stand for it (it is thinned to %d anyway)",
                    path, len(pts), MAX_POINTS, POINTS)
        pts = pts[np.sort(np.random.default_rng(0).choice(len(pts), MAX_POINTS, replace=False))]
    pts = np.array(pts)   # an .npy is mapped, not read (a huge one): its points in memory from here on
    if pts.ndim == 2 and pts.shape[1:] == (3,) and np.issubdtype(pts.dtype, np.number) and not np.iscomplexobj(pts):
        finite = np.isfinite(pts).all(axis=1)
        if not len(pts):
            raise ValueError(f"target file {path}: holds no points (an empty (0, 3) array)")
        if not finite.any():
            raise ValueError(f"target file {path}: none of its {len(pts)} point{'s' * (len(pts) != 1)} is finite "
                             "(all NaN or inf)")
        if not finite.all():
            log.warning("target file %s: left out %d of its %d points, which are NaN or inf", path,
                        int((~finite).sum()), len(pts))
            pts = pts[finite]
    pts = _without_strays(check_placement(pts, path), path, mesh=open_edges is not None)
    check_solid(pts, path)
    distinct = _distinct(pts)
    if distinct < MIN_POINTS:
        raise ValueError(f"target file {path}: {distinct} distinct points; at least {MIN_POINTS} needed")
    if distinct < SPARSE_POINTS:
        log.warning("target file %s: %d distinct points, fewer than %d: its CD and IoU are measured coarser (the "
                    "clay's cloud has %d; a mesh gives an even sample)", path, distinct, SPARSE_POINTS, POINTS)
    warn_shape(pts, path)
    check_volume(pts, path, open_mesh=bool(open_edges))
    return (_thinned(pts) if len(pts) > POINTS else pts).astype(np.float32)


def _distinct(pts: np.ndarray) -> int:
    """How many distinct points, exactly where it matters (below SPARSE_POINTS: a warning or a refusal). A
    sample of a huge file shows most often that there are enough: sorting millions of rows took seconds."""
    if len(pts) > _OVERSAMPLE:
        sample = pts[np.random.default_rng(0).choice(len(pts), _OVERSAMPLE, replace=False)]
        seen = len(np.unique(sample, axis=0))
        if seen >= SPARSE_POINTS:   # the whole has at least as many
            return seen
    return len(np.unique(pts, axis=0))


def _read_points(path: str) -> tuple[np.ndarray, int | None]:
    """(the file's points, or its mesh's surface sampled; how many edges of that mesh only one triangle has,
    0 for a closed one, None for a file of points)."""
    ext = os.path.splitext(path)[1].lower()
    if ext == ".npy":
        if zipfile.is_zipfile(path):
            raise ValueError(f"target file {path}: an .npz archive, not a .npy array (save one (N, 3) array "
                             "with numpy.save)")
        with open(path, "rb") as fh:
            if fh.read(6) != b"\x93NUMPY":
                raise ValueError(f"target file {path}: not a readable .npy array (no numpy header: another "
                                 "format renamed?)")
        try:   # mapped: a huge file is sampled (MAX_POINTS) before it is read whole
            return np.load(path, allow_pickle=False, mmap_mode="r"), None
        except (ValueError, OSError):   # not mappable (Python objects, cut short): read, for numpy's reason
            pass
        try:
            return np.load(path, allow_pickle=False), None
        except ValueError as exc:
            if "allow_pickle" in str(exc):
                raise ValueError(f"target file {path}: holds Python objects, not an array of numbers") from None
            raise ValueError(f"target file {path}: not a readable .npy array ({exc})") from None
        except Exception as exc:
            raise ValueError(f"target file {path}: not a readable .npy array ({exc})") from None
    if ext in (".xyz", ".pts"):
        return _read_text_points(path, ext), None
    if ext not in MESH_FILES + (".ply", ".pcd"):
        raise ValueError(f"target file {path}: expected a .npy array, a point cloud ({', '.join(POINT_CLOUD_FILES)}) "
                         f"or a mesh ({', '.join(MESH_FILES)})")
    if ext in MESH_FILES or (ext == ".ply" and declared_counts(path).get("face", 0) > 0):
        vertices, triangles = read_mesh(path)
        vertex_count = len(vertices) or _declared_vertices(path, ext)
        if not len(triangles) and vertex_count:
            raise ValueError(f"target file {path}: {vertex_count} vertices and no faces: a mesh target needs its "
                             "faces (or save the points as a point cloud: .ply, .pcd, .xyz, .npy)")
        if not len(triangles):
            raise ValueError(f"target file {path}: no triangles could be read (not a readable {ext[1:].upper()} "
                             "mesh?)")
        return _sampled_surface(vertices, triangles, path)
    pts = read_points(path)   # NaN and inf are kept here, to be counted and left out with the other formats'
    if len(pts) == 0:
        raise ValueError(f"target file {path}: no points could be read (not a point cloud {ext[1:].upper()}?)")
    return pts, None


def _declared_vertices(path: str, ext: str) -> int:
    """How many vertices a text mesh holds by its header (PLY, OFF) or its `v` lines (OBJ); 0 otherwise."""
    if ext == ".obj":
        with open(path, "rb") as fh:
            return sum(1 for line in fh if line.startswith(b"v "))
    return declared_counts(path).get("vertex", 0)


def _read_text_points(path: str, ext: str) -> np.ndarray:
    """x y z per line, any further columns (intensity, colour) ignored; a .pts may start with a count line, and
    any file with one line of column names.
    (open3d's reader returns uninitialised points for a .pts with colour columns, and skips bad lines.)
    numpy's loadtxt reads the lines after the header (0.45-1.0 s a million, 2.3 s line by line); a file
    it will not read is read line by line, which names the line that is wrong."""
    start, delimiter = _text_points_start(path, ext)
    if start is not None:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")   # loadtxt's "input contained no data"
                pts = np.loadtxt(path, dtype=np.float64, comments=("#", "//"), delimiter=delimiter, skiprows=start,
                                 usecols=(0, 1, 2), ndmin=2, encoding="utf-8")
            if len(pts):
                return pts
        except (ValueError, IndexError, UnicodeDecodeError):
            pass
    return _read_text_points_by_line(path, ext)


def _skipped_before_points(line: str, fields: list[str], ext: str, header_seen: bool) -> str | None:
    """Why a line before the first point is not a point ("blank", "count", "header"), or None."""
    if not fields or line.lstrip().startswith(("#", "//")):
        return "blank"
    if ext == ".pts" and len(fields) == 1 and fields[0].isdigit():
        return "count"
    if not header_seen and all(f.isalpha() and f.lower() not in ("nan", "inf", "infinity") for f in fields):
        return "header"   # a column header first ("x,y,z", "X Y Z intensity"), as spreadsheets write
    return None


def _text_points_start(path: str, ext: str, looked: int = 1000) -> tuple[int | None, str | None]:
    """(lines before the first point, its delimiter: "," or None for white space), or (None, None) where no
    point line is among the first `looked` lines or one is binary."""
    header_seen = False
    with open(path, errors="replace") as fh:
        for index, line in enumerate(fh):
            if index >= looked or "\x00" in line or "\ufffd" in line:
                return None, None
            fields = line.replace(",", " ").split()
            why = _skipped_before_points(line, fields, ext, header_seen)
            header_seen |= why == "header"
            if why is None:
                return index, ("," if "," in line else None)
    return None, None


def _read_text_points_by_line(path: str, ext: str) -> np.ndarray:
    rows, header_seen = [], False
    with open(path, errors="replace") as fh:
        for number, line in enumerate(fh, 1):
            if "\x00" in line or "\ufffd" in line:
                raise ValueError(f"target file {path}: line {number} is binary data, not x y z text")
            fields = line.replace(",", " ").split()
            if not fields or line.lstrip().startswith(("#", "//")):
                continue
            why = None if rows else _skipped_before_points(line, fields, ext, header_seen)
            if why is not None:
                header_seen |= why == "header"
                continue
            try:
                rows.append([float(v) for v in fields[:3]])
            except ValueError:
                rows = None
            if rows is None or len(rows[-1]) < 3:
                raise ValueError(f"target file {path}: line {number} is not x y z numbers: {line.strip()[:60]!r}")
    if not rows:
        raise ValueError(f"target file {path}: no points could be read (no x y z lines)")
    return np.array(rows)


def _sampled_surface(vertices: np.ndarray, triangles: np.ndarray, path: str) -> tuple[np.ndarray, int]:
    """(_OVERSAMPLE points uniform by area on a mesh's surface (deterministic: a fixed seed), its open edges).
    Triangles with a NaN or inf vertex are left out, saying how many, as a point file's NaN points are."""
    finite = np.isfinite(vertices).all(axis=1)
    if not finite.all():
        whole = finite[triangles].all(axis=1)
        if not whole.any():
            raise ValueError(f"target file {path}: every triangle of its mesh has a NaN or inf vertex "
                             f"({int((~finite).sum())} of its {len(vertices)} vertices are not finite)")
        log.warning("target file %s: left out %d of its %d triangles, which have a NaN or inf vertex (%d of its %d "
                    "vertices)", path, int((~whole).sum()), len(triangles), int((~finite).sum()), len(vertices))
        used, triangles = np.unique(triangles[whole], return_inverse=True)
        vertices, triangles = vertices[used], triangles.reshape(-1, 3)
    tris = vertices[triangles].astype(np.float64)
    with np.errstate(invalid="ignore", over="ignore"):   # vertices too large to square: refused just below, quietly
        area = 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)
    if not np.isfinite(area).all() or area.sum() <= 0:
        raise ValueError(f"target file {path}: its mesh has no area (degenerate or non-finite triangles)")
    open_edges = _open_edges(vertices, triangles)
    if open_edges:
        log.warning("target file %s: its mesh is not closed (%d edges belong to one triangle only: holes in its "
                    "surface); the target lacks those patches, and the clay's surface there counts against any "
                    "sculpture of it", path, open_edges)
    return _sample_triangles(tris, _OVERSAMPLE, np.random.default_rng(0)), open_edges


def _open_edges(vertices: np.ndarray, triangles: np.ndarray) -> int:
    """Edges of a mesh that only one triangle has (a closed surface has none), its vertices joined where they
    coincide to within MERGE_M first (an STL repeats each vertex in every triangle it belongs to)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree
    # Within MERGE_M of each other, chained: a grid (rounding) put two copies one float32 step apart in
    # different cells where a cell boundary fell between them, a false "not closed".
    pairs = cKDTree(vertices).query_pairs(MERGE_M, output_type="ndarray")
    n = len(vertices)
    links = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, same = connected_components(links, directed=False)
    tris = same[triangles]
    tris = tris[(tris[:, 0] != tris[:, 1]) & (tris[:, 1] != tris[:, 2]) & (tris[:, 0] != tris[:, 2])]
    edges = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1)
    _, uses = np.unique(edges, axis=0, return_counts=True)
    return int((uses == 1).sum())


def _thinned(pts: np.ndarray) -> np.ndarray:
    """POINTS evenly spread points, as the library samples its solids (a random _OVERSAMPLE first)."""
    if len(pts) > _OVERSAMPLE:
        pts = pts[np.random.default_rng(0).choice(len(pts), _OVERSAMPLE, replace=False)]
    return farthest_points(pts, POINTS)


def footprint_volume(pts: np.ndarray) -> float:
    """m^3 under the top-view height map (sculptbot/interfaces/shape_metrics.py) of a cloud."""
    footprint = silhouette(pts)
    return float((height_map(pts, footprint) - STAGE_TOP)[footprint].sum() * PIXEL ** 2)


def check_placement(pts, what: str) -> np.ndarray:
    """(N, 3) finite points (float64) of a solid standing on the stage within reach, else a clear error naming what is wrong (millimetres, the camera frame and a wrong scale are the usual
    mistakes)."""
    pts = np.asarray(pts)
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.issubdtype(pts.dtype, np.number) or np.iscomplexobj(pts):
        fix = (" (transposed? save points.T)" if pts.ndim == 2 and pts.shape[0] == 3 and pts.shape[1] > 3 else
               " (extra columns, colour or intensity? save points[:, :3])" if pts.ndim == 2 and pts.shape[1] > 3 else
               " (a batch of one cloud? save points[0])" if pts.ndim == 3 and pts.shape[0] == 1 else
               " (flattened? save points.reshape(-1, 3))" if pts.ndim == 1 and pts.size % 3 == 0 else "")
        raise ValueError(f"target {what}: expected (N, 3) real numeric points, got shape {pts.shape} dtype "
                         f"{pts.dtype}{fix}")
    if len(pts) < MIN_POINTS:
        raise ValueError(f"target {what}: {len(pts)} points; at least {MIN_POINTS} needed")
    if not np.isfinite(pts).all():
        raise ValueError(f"target {what}: contains NaN or inf")
    pts = pts.astype(np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        centre = pts.mean(axis=0)
        low, high = np.percentile(pts, 1, axis=0), np.percentile(pts, 99, axis=0)   # the bulk: strays do not count
    where = f"({STAGE_CENTRE[0]}, {STAGE_CENTRE[1]}, z >= {STAGE_TOP})"
    if (np.isfinite(centre).all() and not _on_stage(centre) and np.linalg.norm(centre[:2] - STAGE_CENTRE) <= 0.1
            and abs(low[2] - STAGE_TOP) <= FLOAT_SLACK and high[2] > MAX_TOP):
        # On the stage, in metres, but a tower: its centre's height alone would read as a wrong unit. (One whose
        # centre is low enough has its points above MAX_TOP counted by _without_strays.)
        raise ValueError(f"target {what}: it stands {(high[2] - STAGE_TOP) * 100:.0f} cm tall (its top at z = "
                         f"{high[2]:.3f}); the clay can be shaped up to {(MAX_TOP - STAGE_TOP) * 100:.0f} cm above "
                         f"the stage top ({STAGE_TOP}): make it lower and wider")
    if not np.isfinite(centre).all() or not _on_stage(centre):
        with np.errstate(over="ignore", invalid="ignore"):
            size = float((high - low).max())
        # The size tells the unit (the clay is 6 cm across: 60 in millimetres, 6 in centimetres); the centre
        # does not (a CAD part at the origin: in metres, it is about the origin still).
        scale = 1000 if 15 < size < 2000 else 100 if 1.5 < size <= 15 else None
        unit = (f" ({'millimetres' if scale == 1000 else 'centimetres'}? divide by {scale}"
                f"{'' if _on_stage(centre / scale) else _placement_hint(centre / scale, then=True)})" if scale else
                _placement_hint(centre) if size <= 0.3 else "")   # metres, the clay's size: misplaced, not scaled
        shown = np.round(centre, 4).tolist() if np.isfinite(centre).all() else "beyond any cell"
        raise ValueError(f"target {what}: centred at {shown}, not on the stage at {where}: "
                         f"robot frame, metres expected{unit}")
    below = float(np.mean(pts[:, 2] < STAGE_TOP - TARGET_SLACK))
    if below > OUTSIDE_ALLOWED:
        raise ValueError(f"target {what}: {below:.0%} of its points are below the stage top (z < "
                         f"{STAGE_TOP - TARGET_SLACK:.4f}); a target stands on the stage at {where}")
    span = float(np.ptp(pts[:, :2], axis=0).max())
    if span < MIN_SPAN:
        raise ValueError(f"target {what}: its points span {span * 1000:.1f} mm across; a shape to sculpt spans "
                         f"at least {MIN_SPAN * 1000:.0f} mm")
    base = float(np.quantile(pts[:, 2], OUTSIDE_ALLOWED))
    if base > STAGE_TOP + FLOAT_SLACK:
        raise ValueError(f"target {what}: its base is at z = {base:.4f}, {(base - STAGE_TOP) * 1000:.0f} mm above "
                         f"the stage top ({STAGE_TOP}): a target stands on the stage, and is its whole surface, "
                         "sides and base included (as fusion sees the clay): move it down, or add its sides")
    outside = float(np.mean(np.abs(pts[:, :2] - STAGE_CENTRE).max(axis=1) > REACH_HALF_WIDTH))
    if outside > OUTSIDE_ALLOWED:
        offset = float(np.abs(centre[:2] - STAGE_CENTRE).max())
        spans = np.ptp(pts[:, :2], axis=0) * 100
        hint = (f"moved {offset * 100:.1f} cm off the stage centre? centre it on ({STAGE_CENTRE[0]}, "
                f"{STAGE_CENTRE[1]})" if offset > 0.01 else
                f"it spans {spans[0]:.1f} x {spans[1]:.1f} cm: scaled wrong?")
        raise ValueError(f"target {what}: {outside:.0%} of its points lie more than {REACH_HALF_WIDTH * 100:.0f} cm "
                         f"from the stage centre in x or y, where the clay (6 cm across) cannot be shaped and the "
                         f"IoU is not measured: {hint}")
    return pts


def _on_stage(centre: np.ndarray) -> bool:
    return bool(np.linalg.norm(centre[:2] - STAGE_CENTRE) <= 0.1 and STAGE_TOP - 0.05 < centre[2] < STAGE_TOP + 0.15)


def _placement_hint(centre: np.ndarray, then: bool = False) -> str:
    """Why a shape of the right size (metres) is not on the stage, where the centre tells: exported with y up
    (Blender's OBJ and glTF default, most CAD tools), or made about the origin. `then`: the fix that follows a
    unit's ("divide by 1000, then move it by ...")."""
    if not np.isfinite(centre).all():
        return ""
    if any(_on_stage(np.array([centre[0], s * centre[2], t * centre[1]])) for s in (1, -1) for t in (1, -1)):
        why, fix = "exported with y up?", "the robot frame has z up: swap y and z"
    elif np.abs(centre).max() < 0.1:
        why, fix = "made about the origin?", (f"move it by ({STAGE_CENTRE[0]}, {STAGE_CENTRE[1]}, {STAGE_TOP}), its "
                                               "base on z = 0 first")
    else:
        return ""
    return f"; then, {why[:-1]} too, {fix}" if then else f" ({why} {fix})"


def _without_strays(pts: np.ndarray, path: str, mesh: bool = False) -> np.ndarray:
    """The points check_placement let through outside where a target can be (a scanner's strays) are left
    out, saying how many: kept, a few points a metre away weigh more in the CD than the whole shape. A mesh
    has no strays: what is cut off is a part of its surface, said so (`mesh`)."""
    stray = ((np.abs(pts[:, :2] - STAGE_CENTRE).max(axis=1) > REACH_HALF_WIDTH)
             | (pts[:, 2] < STAGE_TOP - TARGET_SLACK) | (pts[:, 2] > MAX_TOP))
    where = (f"more than {REACH_HALF_WIDTH * 100:.0f} cm from the stage centre in x or y, below the stage top or "
             f"above z = {MAX_TOP:.2f}")
    if stray.mean() > OUTSIDE_ALLOWED:   # not a few strays: the shape itself is out of reach (too tall, say)
        raise ValueError(f"target file {path}: {stray.mean():.0%} of its {'surface' if mesh else 'points'} lie"
                         f"{'s' * mesh} outside where the clay can be shaped ({where})")
    if stray.any() and mesh:
        log.warning("target file %s: left out %.1f%% of its surface, which lies outside where the clay can be "
                    "shaped (%s): the target is the rest of it", path, 100 * stray.mean(), where)
    elif stray.any():
        log.warning("target file %s: left out %d of its %d points, strays outside where the clay can be shaped "
                    "(%s)", path, int(stray.sum()), len(pts), where)
    return pts[~stray]


def check_solid(pts: np.ndarray, what: str) -> None:
    """Refused where the points have no thickness, so no solid: all in one plane (a flat sheet, a wall) or
    along one line. Said before the volume (about 0 of the clay's, whose hint would be to scale
    what no scale makes solid)."""
    sample = pts if len(pts) <= _OVERSAMPLE else pts[np.random.default_rng(0).choice(len(pts), _OVERSAMPLE, replace=False)]
    centred = sample - sample.mean(axis=0)
    axes = np.linalg.svd(centred, full_matrices=False)[2]   # principal directions, widest first
    along = centred @ axes.T
    extents = np.percentile(along, 99, axis=0) - np.percentile(along, 1, axis=0)   # the bulk's: strays do not count
    if extents[2] >= MIN_THICKNESS:
        return
    held = f"it holds about {footprint_volume(pts) / START_VOLUME:.2f} x the clay's volume"
    if extents[1] < MIN_THICKNESS:
        shape = f"its points lie along one line ({extents[0] * 1000:.0f} mm long)"
    elif abs(axes[2][2]) > 0.9:
        shape = f"it is flat: its points lie within {extents[2] * 1000:.1f} mm of z = {np.median(sample[:, 2]):.4f}"
    else:
        shape = f"its points lie within {extents[2] * 1000:.1f} mm of one plane (a wall, {extents[0] * 1000:.0f} x " \
                f"{extents[1] * 1000:.0f} mm)"
    raise ValueError(f"target {what}: {shape}, {held}: a target is a solid's whole surface, its top, sides and base "
                     "(a mesh that is closed, or a scan of every side)")


def warn_shape(pts: np.ndarray, what: str) -> None:
    """Warnings for a target the clay can be compared with, but not made into, or not as the file means:
    no base, separate pieces, a hole through it (seen from above)."""
    from scipy import ndimage
    footprint = silhouette(pts)
    area = int(footprint.sum())
    if not area:
        return
    base = pts[pts[:, 2] < np.quantile(pts[:, 2], 0.01) + BASE_BAND]   # from its own foot: fusion's may float
    covered = float((silhouette(base) & footprint).sum()) / area if len(base) else 0.0
    if covered < BASE_COVERED:
        log.warning("target %s: its base (points within %.0f mm of its lowest) covers %.0f%% of its footprint: "
                    "a target is the solid's whole surface, base included, as fusion sees the clay (a mesh without "
                    "its bottom faces, or a scan from above?); the clay's base counts against even a perfect "
                    "sculpture of it", what, BASE_BAND * 1000, 100 * covered)
    pieces, count = ndimage.label(footprint)
    sizes = np.bincount(pieces.ravel())[1:]
    if (sizes >= PIECE_SHARE * area).sum() > 1:
        log.warning("target %s: seen from above it is %d separate pieces; the clay is one, and pinches press it, "
                    "they do not cut it apart", what, int((sizes >= PIECE_SHARE * area).sum()))
    hole = float((ndimage.binary_fill_holes(footprint) & ~footprint).sum()) * PIXEL ** 2
    if hole >= HOLE_AREA:
        log.warning("target %s: it has a hole of %.1f cm^2 through it, seen from above; pinches press the clay, "
                    "they do not open a hole (the IoU counts the hole)", what, hole * 1e4)


def check_volume(pts: np.ndarray, what: str, open_mesh: bool = False) -> None:
    """Refused if no sculpture of the clay can hold this volume; a warning if the best one stays far from it.
    (After the density check: a sparse cloud's footprint, and so its volume, reads too small.) Both say how to
    scale it (_scale_hint); a mesh that is not closed (`open_mesh`) is also told to close its top's holes."""
    ratio = footprint_volume(pts) / START_VOLUME
    clay = f"the clay's volume ({START_VOLUME * 1e6:.0f} cm^3, which squeezing keeps)"
    # An open mesh's volume reads low where its top has holes (it is read under the top surface), right where
    # only its base is open (the commonest export): both are said, the scale and what to check first.
    closing = ("; its mesh is not closed: if its top has holes, its volume reads low there, so close them first"
               if open_mesh else "")
    if not VOLUME_RATIO[0] <= ratio <= VOLUME_RATIO[1]:
        raise ValueError(f"target {what}: holds about {ratio:.2f} x {clay}: no sculpture of this clay can match "
                         f"it{_scale_hint(pts, ratio)}{closing}")
    if not VOLUME_WARN[0] <= ratio <= VOLUME_WARN[1]:
        log.warning("target %s holds about %.2f x %s: the closest sculpture stays that far from it%s%s", what, ratio,
                    clay, _scale_hint(pts, ratio, " to match the clay's"), closing)


def _scale_hint(pts: np.ndarray, ratio: float, purpose: str = "") -> str:
    """How to bring a target to the clay's volume: scaled whole about its base where it then still fits the
    square the clay can be shaped in and under MAX_TOP, else its height alone; "" where neither fits (or the
    volume reads 0)."""
    if not ratio > 0:
        return ""
    k = ratio ** (-1 / 3)
    centre = pts[:, :2].mean(axis=0)
    reach = float(np.abs((pts[:, :2] - centre) * k + centre - STAGE_CENTRE).max())
    tall = float(pts[:, 2].max() - STAGE_TOP)
    if reach <= REACH_HALF_WIDTH and STAGE_TOP + tall * k <= MAX_TOP:
        return f"; scale it by {k:.2f} about its base{purpose}"
    if STAGE_TOP + tall / ratio <= MAX_TOP:
        return (f"; make it {1 / ratio:.2f} x as tall{purpose} (scaled whole by {k:.2f} it would be wider than the "
                f"{2 * REACH_HALF_WIDTH * 100:.0f} cm the clay can be shaped in)")
    return ""


if __name__ == "__main__":
    build_library()
    print(f"wrote {LIBRARY}")
