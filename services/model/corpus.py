"""Procedural pretraining corpus of generic shapes (the stand-in for ShapeNet, which is not available).

Each shape is a surface with a uniform-area point sampler and an inside test, so unions can drop the
points that fall inside another part. Families: superquadrics (spheres, ellipsoids, rounded boxes,
pillows, octahedra...), boxes, cylinders, cones/frusta, tori, capsules, extruded random polygons,
extruded block letters, and unions of two or three of these. Every shape gets a random stretch along
random axes and a random rotation, then 2048 points normalised to the unit sphere (centroid, max radius).
No clay states are used: the tokenizer must stay generic (the paper's dVAE saw only ShapeNet).

Determinism: shape i of a corpus with seed s depends only on (s, i) (numpy SeedSequence spawn).
"""
from __future__ import annotations

import numpy as np

NUM_POINTS = 2048


# ---- surfaces: sample(n, rng) -> (n, 3) points; inside(p) -> bool mask (interior, boundary excluded) ----
class Surface:
    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        raise TypeError

    def inside(self, p: np.ndarray) -> np.ndarray:
        raise TypeError

    def area(self) -> float:
        raise TypeError


def _pieces_sample(areas, samplers, n, rng):
    """Split n points over pieces in proportion to their areas."""
    areas = np.asarray(areas, float)
    counts = rng.multinomial(n, areas / areas.sum())
    return np.concatenate([s(c) for s, c in zip(samplers, counts) if c > 0], axis=0)


class Box(Surface):
    def __init__(self, half):
        self.h = np.asarray(half, float)

    def area(self):
        a, b, c = self.h
        return 8 * (a * b + b * c + a * c)

    def sample(self, n, rng):
        h = self.h
        faces, areas = [], []
        for ax in range(3):
            o = [i for i in range(3) if i != ax]
            for sgn in (-1, 1):
                def f(k, ax=ax, o=o, sgn=sgn):
                    p = np.empty((k, 3))
                    p[:, ax] = sgn * h[ax]
                    p[:, o] = rng.uniform(-1, 1, (k, 2)) * h[o]
                    return p
                faces.append(f)
                areas.append(h[o[0]] * h[o[1]])
        return _pieces_sample(areas, faces, n, rng)

    def inside(self, p):
        return np.all(np.abs(p) < self.h - 1e-9, axis=1)


class Frustum(Surface):
    """Cylinder (r0 == r1) or cone frustum along z, radii r0 at -h/2 and r1 at +h/2 (r1 may be 0)."""

    def __init__(self, r0, r1, h):
        self.r0, self.r1, self.h = r0, r1, h

    def _side_area(self):
        return np.pi * (self.r0 + self.r1) * np.hypot(self.h, self.r0 - self.r1)

    def area(self):
        return self._side_area() + np.pi * (self.r0 ** 2 + self.r1 ** 2)

    def sample(self, n, rng):
        r0, r1, h = self.r0, self.r1, self.h

        def side(k):
            # Area density along the axis is proportional to the radius there: invert that CDF.
            u = rng.uniform(0, 1, k)
            if abs(r1 - r0) < 1e-9:
                t = u
            else:
                t = (np.sqrt(r0 ** 2 + u * (r1 ** 2 - r0 ** 2)) - r0) / (r1 - r0)
            r = r0 + t * (r1 - r0)
            th = rng.uniform(0, 2 * np.pi, k)
            return np.stack([r * np.cos(th), r * np.sin(th), -h / 2 + t * h], 1)

        def cap(r, z):
            def f(k):
                rr = r * np.sqrt(rng.uniform(0, 1, k))
                th = rng.uniform(0, 2 * np.pi, k)
                return np.stack([rr * np.cos(th), rr * np.sin(th), np.full(k, z)], 1)
            return f

        return _pieces_sample([self._side_area(), np.pi * r0 ** 2, np.pi * r1 ** 2],
                              [side, cap(r0, -h / 2), cap(r1, h / 2)], n, rng)

    def inside(self, p):
        t = p[:, 2] / self.h + 0.5
        r = self.r0 + np.clip(t, 0, 1) * (self.r1 - self.r0)
        return (t > 1e-9) & (t < 1 - 1e-9) & (np.hypot(p[:, 0], p[:, 1]) < r - 1e-9)


class Parametric(Surface):
    """A surface x(u, v) on [0,1]^2, sampled uniformly in area by importance resampling a dense
    parameter grid with its area element |x_u x x_v|."""

    dense = 16384

    def point(self, u, v):
        raise TypeError

    def _area_elements(self, u, v, eps=1e-4):
        pu = (self.point(np.clip(u + eps, 0, 1), v) - self.point(np.clip(u - eps, 0, 1), v)) / (2 * eps)
        pv = (self.point(u, np.clip(v + eps, 0, 1)) - self.point(u, np.clip(v - eps, 0, 1))) / (2 * eps)
        return np.linalg.norm(np.cross(pu, pv), axis=1)

    def area(self):
        rng = np.random.default_rng(0)
        u, v = rng.uniform(0, 1, (2, 4096))
        return float(self._area_elements(u, v).mean())

    def sample(self, n, rng):
        m = max(self.dense, 4 * n)
        u, v = rng.uniform(0, 1, (2, m))
        w = self._area_elements(u, v) + 1e-12
        pick = rng.choice(m, size=n, replace=True, p=w / w.sum())
        # Jitter inside a parameter cell so resampled duplicates do not coincide.
        du, dv = rng.uniform(-0.5, 0.5, (2, n)) / np.sqrt(m)
        return self.point(np.clip(u[pick] + du, 0, 1), np.clip(v[pick] + dv, 0, 1))


def _spow(x, e):
    return np.sign(x) * np.abs(x) ** e


class Superquadric(Parametric):
    def __init__(self, a, e1, e2):
        self.a, self.e1, self.e2 = np.asarray(a, float), e1, e2

    def point(self, u, v):
        eta = (u - 0.5) * np.pi
        om = (v * 2 - 1) * np.pi
        ce, se = _spow(np.cos(eta), self.e1), _spow(np.sin(eta), self.e1)
        return np.stack([self.a[0] * ce * _spow(np.cos(om), self.e2),
                         self.a[1] * ce * _spow(np.sin(om), self.e2),
                         self.a[2] * se], 1)

    def inside(self, p):
        q = np.abs(p) / self.a
        f = (q[:, 0] ** (2 / self.e2) + q[:, 1] ** (2 / self.e2)) ** (self.e2 / self.e1) + q[:, 2] ** (2 / self.e1)
        return f < 1 - 1e-6


class Torus(Parametric):
    def __init__(self, big, small):
        self.R, self.r = big, small

    def point(self, u, v):
        th, ph = u * 2 * np.pi, v * 2 * np.pi
        rr = self.R + self.r * np.cos(ph)
        return np.stack([rr * np.cos(th), rr * np.sin(th), self.r * np.sin(ph)], 1)

    def inside(self, p):
        return (np.hypot(p[:, 0], p[:, 1]) - self.R) ** 2 + p[:, 2] ** 2 < self.r ** 2 - 1e-9


class Capsule(Surface):
    """Cylinder of radius r and length l along z with hemispherical ends."""

    def __init__(self, r, length):
        self.r, self.l = r, length

    def area(self):
        return 2 * np.pi * self.r * self.l + 4 * np.pi * self.r ** 2

    def sample(self, n, rng):
        r, l = self.r, self.l

        def side(k):
            th = rng.uniform(0, 2 * np.pi, k)
            return np.stack([r * np.cos(th), r * np.sin(th), rng.uniform(-l / 2, l / 2, k)], 1)

        def caps(k):
            d = rng.normal(size=(k, 3))
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            d *= r
            d[:, 2] += np.where(d[:, 2] >= 0, l / 2, -l / 2)
            return d

        return _pieces_sample([2 * np.pi * r * l, 4 * np.pi * r ** 2], [side, caps], n, rng)

    def inside(self, p):
        z = np.clip(p[:, 2], -self.l / 2, self.l / 2)
        return np.linalg.norm(p - np.stack([0 * z, 0 * z, z], 1), axis=1) < self.r - 1e-9


def _point_in_polygon(xy: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd ray casting, vectorised over points."""
    x, y = xy[:, :1], xy[:, 1:]
    x0, y0 = poly[:, 0], poly[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    crosses = ((y0 > y) != (y1 > y)) & (x < (x1 - x0) * (y - y0) / (y1 - y0 + 1e-300) + x0)
    return crosses.sum(1) % 2 == 1


class Extrusion(Surface):
    """A simple polygon (V, 2) in the xy plane extruded to height h, centred on z = 0."""

    def __init__(self, poly, h):
        self.poly, self.h = np.asarray(poly, float), h
        e = np.roll(self.poly, -1, axis=0) - self.poly
        self.edge_len = np.linalg.norm(e, axis=1)
        x, y = self.poly.T
        self.cap_area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))

    def area(self):
        return self.edge_len.sum() * self.h + 2 * self.cap_area

    def sample(self, n, rng):
        poly, h = self.poly, self.h

        def walls(k):
            i = rng.choice(len(poly), size=k, p=self.edge_len / self.edge_len.sum())
            t = rng.uniform(0, 1, (k, 1))
            xy = poly[i] + t * (np.roll(poly, -1, axis=0)[i] - poly[i])
            return np.concatenate([xy, rng.uniform(-h / 2, h / 2, (k, 1))], 1)

        def caps(k):
            lo, hi = poly.min(0), poly.max(0)
            got = []
            while sum(len(g) for g in got) < k:
                xy = rng.uniform(lo, hi, (4 * k + 16, 2))
                got.append(xy[_point_in_polygon(xy, poly)])
            xy = np.concatenate(got)[:k]
            z = np.where(rng.uniform(size=k) < 0.5, -h / 2, h / 2)[:, None]
            return np.concatenate([xy, z], 1)

        return _pieces_sample([self.edge_len.sum() * h, 2 * self.cap_area], [walls, caps], n, rng)

    def inside(self, p):
        # Strictly inside: wall points (on an edge) are boundary, where ray casting is ambiguous.
        a, b = self.poly, np.roll(self.poly, -1, axis=0)
        ab = b - a
        t = np.clip(((p[:, None, :2] - a) * ab).sum(-1) / (ab * ab).sum(-1), 0, 1)
        edge_d = np.linalg.norm(p[:, None, :2] - (a + t[..., None] * ab), axis=-1).min(1)
        return (np.abs(p[:, 2]) < self.h / 2 - 1e-9) & (edge_d > 1e-9) & _point_in_polygon(p[:, :2], self.poly)


class Placed(Surface):
    """A surface moved by a rotation R and translation t (world = R @ local + t)."""

    def __init__(self, base: Surface, rot: np.ndarray, t: np.ndarray):
        self.base, self.rot, self.t = base, rot, np.asarray(t, float)

    def area(self):
        return self.base.area()

    def sample(self, n, rng):
        return self.base.sample(n, rng) @ self.rot.T + self.t

    def inside(self, p):
        return self.base.inside((p - self.t) @ self.rot)


class Union(Surface):
    """Boundary of a union: each part's surface points that are not inside another part."""

    def __init__(self, parts):
        self.parts = parts

    def area(self):
        return sum(p.area() for p in self.parts)

    def sample(self, n, rng):
        kept = []
        areas = np.array([p.area() for p in self.parts])
        for _ in range(6):   # oversample until the visible boundary has enough points
            m = 3 * n
            counts = rng.multinomial(m, areas / areas.sum())
            for i, (part, c) in enumerate(zip(self.parts, counts)):
                if c == 0:
                    continue
                pts = part.sample(c, rng)
                keep = np.ones(len(pts), bool)
                for j, other in enumerate(self.parts):
                    if j != i:
                        keep &= ~other.inside(pts)
                kept.append(pts[keep])
            allp = np.concatenate(kept)
            if len(allp) >= n:
                return allp[rng.choice(len(allp), n, replace=False)]
        return allp[rng.choice(len(allp), n, replace=True)]

    def inside(self, p):
        m = np.zeros(len(p), bool)
        for part in self.parts:
            m |= part.inside(p)
        return m


# ---- letters: block-letter strokes on a 2 x 3 grid, each stroke an extruded rectangle ----
LETTERS = {
    "L": [((0, 0), (0, 3)), ((0, 0), (2, 0))],
    "T": [((1, 0), (1, 3)), ((0, 3), (2, 3))],
    "X": [((0, 0), (2, 3)), ((0, 3), (2, 0))],
    "H": [((0, 0), (0, 3)), ((2, 0), (2, 3)), ((0, 1.5), (2, 1.5))],
    "E": [((0, 0), (0, 3)), ((0, 0), (2, 0)), ((0, 1.5), (1.6, 1.5)), ((0, 3), (2, 3))],
    "F": [((0, 0), (0, 3)), ((0, 1.5), (1.6, 1.5)), ((0, 3), (2, 3))],
    "I": [((1, 0), (1, 3))],
    "V": [((0, 3), (1, 0)), ((1, 0), (2, 3))],
    "Y": [((1, 0), (1, 1.5)), ((1, 1.5), (0, 3)), ((1, 1.5), (2, 3))],
    "K": [((0, 0), (0, 3)), ((0, 1.5), (2, 3)), ((0, 1.5), (2, 0))],
    "N": [((0, 0), (0, 3)), ((0, 3), (2, 0)), ((2, 0), (2, 3))],
    "Z": [((0, 3), (2, 3)), ((2, 3), (0, 0)), ((0, 0), (2, 0))],
    "A": [((0, 0), (1, 3)), ((1, 3), (2, 0)), ((0.5, 1.2), (1.5, 1.2))],
    "U": [((0, 0), (0, 3)), ((2, 0), (2, 3)), ((0, 0), (2, 0))],
    "P": [((0, 0), (0, 3)), ((0, 3), (2, 3)), ((2, 3), (2, 1.5)), ((2, 1.5), (0, 1.5))],
    "O": [((0, 0), (0, 3)), ((2, 0), (2, 3)), ((0, 0), (2, 0)), ((0, 3), (2, 3))],
    "+": [((1, 0), (1, 3)), ((0, 1.5), (2, 1.5))],
}


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def letter(ch: str, thickness: float, depth: float) -> Union:
    parts = []
    for (x0, y0), (x1, y1) in LETTERS[ch]:
        length = np.hypot(x1 - x0, y1 - y0) + thickness
        box = Box([length / 2, thickness / 2, depth / 2])
        parts.append(Placed(box, _rot_z(np.arctan2(y1 - y0, x1 - x0)), [(x0 + x1) / 2, (y0 + y1) / 2, 0]))
    return Union(parts)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def random_polygon(rng: np.random.Generator) -> np.ndarray:
    """Star-shaped polygon: sorted angles, random radii; convex-ish or spiky."""
    k = int(rng.integers(3, 13))
    ang = np.sort(rng.uniform(0, 2 * np.pi, k))
    if rng.uniform() < 0.5:   # regular-ish
        ang = np.linspace(0, 2 * np.pi, k, endpoint=False) + rng.uniform(0, 2 * np.pi)
    rad = rng.uniform(0.4, 1.0, k) if rng.uniform() < 0.6 else np.ones(k)
    return np.stack([rad * np.cos(ang), rad * np.sin(ang)], 1)


def random_primitive(rng: np.random.Generator) -> Surface:
    kind = rng.choice(["superquadric", "box", "cylinder", "cone", "torus", "capsule", "prism"],
                      p=[0.3, 0.12, 0.12, 0.12, 0.1, 0.08, 0.16])
    s = lambda lo=0.3, hi=1.0: rng.uniform(lo, hi)   # noqa: E731
    if kind == "superquadric":
        return Superquadric([s(), s(), s()], rng.uniform(0.2, 1.6), rng.uniform(0.2, 1.6))
    if kind == "box":
        return Box([s(0.1), s(0.1), s(0.1)])
    if kind == "cylinder":
        r = s(0.2)
        return Frustum(r, r, s(0.1, 1.5))
    if kind == "cone":
        return Frustum(s(0.2), s(0.0, 0.8) * (rng.uniform() < 0.7), s(0.2, 1.5))
    if kind == "torus":
        big = s(0.4)
        return Torus(big, big * rng.uniform(0.15, 0.6))
    if kind == "capsule":
        return Capsule(s(0.15, 0.5), s(0.2, 1.5))
    return Extrusion(random_polygon(rng), s(0.05, 1.2))


def random_shape(rng: np.random.Generator) -> Surface:
    r = rng.uniform()
    if r < 0.55:
        return random_primitive(rng)
    if r < 0.7:
        ch = str(rng.choice(list(LETTERS)))
        return letter(ch, rng.uniform(0.35, 0.8), rng.uniform(0.2, 1.5))
    parts = []
    for _ in range(int(rng.integers(2, 4))):
        parts.append(Placed(random_primitive(rng), random_rotation(rng), rng.uniform(-0.5, 0.5, 3)))
    return Union(parts)


def normalize(points: np.ndarray) -> np.ndarray:
    p = points - points.mean(0)
    return p / np.linalg.norm(p, axis=1).max()


def make_shape(rng: np.random.Generator, n: int = NUM_POINTS) -> np.ndarray:
    """One corpus cloud: random shape, random stretch along random axes, random rotation, unit sphere
    (so absolute scale is irrelevant: every cloud is normalised)."""
    pts = random_shape(rng).sample(n, rng)
    frame = random_rotation(rng)
    stretch = np.exp(rng.uniform(np.log(0.6), np.log(1.6), 3))
    pts = ((pts @ frame) * stretch) @ frame.T        # anisotropic scale along random axes
    pts = pts @ random_rotation(rng).T
    # Random order: Point-BERT's FPS starts at index 0, so the order must carry no structure.
    return normalize(pts[rng.permutation(n)]).astype(np.float32)


def make_corpus(count: int, seed: int, n: int = NUM_POINTS, start: int = 0) -> np.ndarray:
    """Clouds start..start+count-1 of the corpus with this seed, shape (count, n, 3) float32."""
    seqs = np.random.SeedSequence(seed).spawn(start + count)[start:]
    return np.stack([make_shape(np.random.default_rng(s), n) for s in seqs])


TRAIN_SEED, HELDOUT_SEED = 20230501, 20230502    # disjoint seeds: held-out shapes are never trained on
