"""Simulated clay on the stage: the API the world service calls (robot base frame, metres, degrees).

    sim = ClaySim(fidelity="default")        # or "fast" (data collection), threads=None|1|2
    sim.reset()                              # the 6 cm x 2.5 cm cylinder on the stage
    info = sim.squeeze(x, y, z, rz_deg, d)   # one grasp with the *executed* values, returns a summary
    pts = sim.particles()                    # (N, 3) float32, robot frame
    cloud = sim.surface_points(2048, seed=0) # deterministic surface sample, without replacement
    st = sim.get_state(); other.set_state(st)  # save/restore; a fork is a state loaded elsewhere
    clouds = sim.try_actions(actions)        # (B, 2048, 3) what each grasp would leave; sim unchanged

Geometry is DEVELOPERS.md "Cell geometry"; the physics choices are docs/NOTES.md section 3 (see mpm_kernels.py).
The simulation runs in a 12 cm cube around the stage; coordinates are converted only at this API.
Every ClaySim of one fidelity shares one Taichi engine per process and keeps its own state in numpy, so
forks cost a copy, not a kernel compile. Importing this module does not import taichi; making a ClaySim does.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

# The cell's geometry and fingers (DEVELOPERS.md "Cell geometry").
from sculptbot.interfaces.cell import (CLAY_HEIGHT, CLAY_RADIUS, FINGER_HEIGHT, FINGER_THICK,  # noqa: F401
                                       FINGER_WIDTH, OPEN_WIDTH, STAGE_CENTER, STAGE_RADIUS, STAGE_TOP)

STAGE_XY = tuple(float(v) for v in STAGE_CENTER)
MIN_CLEARANCE = 0.001  # the arm never puts fingertips lower than stage top + 1 mm
DOMAIN = 0.12  # edge of the simulated cube
STAGE_Z_LOCAL = 0.015  # stage top above the cube's floor (the floor stands in for the table)

# Material that behaved like modelling clay at this scale (docs/NOTES.md §3), held in Taichi fields, except the
# yield stress: E is far below real clay's (so the explicit time step stays affordable), which with docs/NOTES.md's
# 2e4 Pa makes the elastic strain at yield ~13 % and the squeezed neck springs back 2-5 mm on release.
# 8e3 Pa keeps the springback (measured) within ~2 mm; gravity stresses (~0.6 kPa) stay far below yield.
MATERIAL = dict(density=1500.0, E=4.0e5, nu=0.3, yield_stress=8.0e3, finger_friction=0.5, stage_friction=1.0)


@dataclass(frozen=True)
class Fidelity:
    n_grid: int
    spacing: float  # particle lattice spacing at reset, metres
    cfl: float = 0.7  # docs/NOTES.md §3: stable, close to CFL 0.4 results
    finger_speed: float = 0.8  # m/s per finger: a grasp is a few hundred substeps (docs/NOTES.md §3)
    settle_s: float = 0.004  # damped settle after closing and after opening
    settle_tau_s: float = 0.002  # damping time constant during the settle
    alpha_j: float = 0.02  # per-substep relaxation of J toward the grid density


FIDELITIES = {
    "default": Fidelity(n_grid=48, spacing=0.0016),
    "fast": Fidelity(n_grid=32, spacing=0.001875),
}

_ENGINES: dict = {}  # one per fidelity and P2G variant per process, shared by instances


def _wave_speed(m: dict) -> float:
    """P-wave speed, the fastest signal the explicit step has to resolve (sets the CFL time step)."""
    E, nu, rho = m["E"], m["nu"], m["density"]
    return math.sqrt(E * (1 - nu) / ((1 + nu) * (1 - 2 * nu) * rho))


def _cylinder_lattice(spacing: float) -> np.ndarray:
    """Particle centres filling the start cylinder on a regular lattice (local frame relative to the base centre)."""
    nz = max(1, round(CLAY_HEIGHT / spacing))
    sz = CLAY_HEIGHT / nz
    m = int(math.ceil(CLAY_RADIUS / spacing))
    g = (np.arange(-m, m) + 0.5) * spacing
    gx, gy = np.meshgrid(g, g, indexing="ij")
    keep = gx**2 + gy**2 <= CLAY_RADIUS**2
    xy = np.stack([gx[keep], gy[keep]], 1)
    z = (np.arange(nz) + 0.5) * sz
    pts = np.concatenate([np.column_stack([xy, np.full(len(xy), zi)]) for zi in z])
    return pts.astype(np.float64)


class ClaySim:
    """Elastoplastic (J2) MLS-MPM clay on Taichi's CPU backend. See the module docstring for the API."""

    def __init__(self, fidelity: str = "default", threads: int | None = None, cache_dir: str | None = None,
                 p2g: str = "serial"):
        """fidelity: "default" (48^3 grid, ~17.7k particles) or "fast" (32^3, ~10.6k).
        threads: Taichi CPU threads (None: all cores); fixed for the process at the first ClaySim.
        cache_dir: Taichi offline kernel cache folder (None: Taichi's default), also per process.
        p2g: "serial" (deterministic, fast) or "atomic" (parallel atomics: a benchmark baseline only).
        """
        if fidelity not in FIDELITIES:
            raise ValueError(f"fidelity must be one of {sorted(FIDELITIES)}, got {fidelity!r}")
        if p2g not in ("serial", "atomic"):
            raise ValueError(f"p2g must be 'serial' or 'atomic', got {p2g!r}")
        from services.world import mpm_kernels as mk  # taichi is imported only when a sim is made

        mk.ensure_taichi(threads, cache_dir)
        self.fidelity = fidelity
        self.cfg = FIDELITIES[fidelity]
        self.dx = DOMAIN / self.cfg.n_grid
        # The cube's origin in the robot frame; the stage top sits on a grid plane.
        zl = round(STAGE_Z_LOCAL / self.dx) * self.dx
        self.origin = np.array([STAGE_XY[0] - DOMAIN / 2, STAGE_XY[1] - DOMAIN / 2, STAGE_TOP - zl])
        self._stage_local = np.array([DOMAIN / 2, DOMAIN / 2, zl])
        self._x0 = (_cylinder_lattice(self.cfg.spacing) + self._stage_local).astype(np.float32)
        self.n = len(self._x0)
        self.material = dict(MATERIAL)
        self.dt = self.cfg.cfl * self.dx / _wave_speed(self.material)
        key = f"{fidelity}/{p2g}"
        self._engine = _ENGINES.get(key)
        if self._engine is None:
            self._engine = _ENGINES[key] = mk.Engine(self.cfg.n_grid, self.dx, self.n, p2g == "serial")
        self._token = object()  # which instance's state the shared engine currently holds
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Back to the start cylinder, at rest."""
        eye = np.broadcast_to(np.eye(3, dtype=np.float32), (self.n, 3, 3))
        self._state = {
            "x": self._x0.copy(),
            "v": np.zeros((self.n, 3), np.float32),
            "C": np.zeros((self.n, 3, 3), np.float32),
            "b": eye.copy(),
            "grasps": np.array(0, np.int64),
        }
        self._dirty = True

    def get_state(self) -> dict[str, np.ndarray]:
        """A deep copy of the full simulation state: opaque numpy arrays (simulation frame), for set_state."""
        return {k: v.copy() for k, v in self._state.items()}

    def set_state(self, state: dict[str, np.ndarray]) -> None:
        """Load a state from get_state() of any ClaySim of the same fidelity."""
        for k, ref in self._state.items():
            if k not in state:
                raise ValueError(f"state lacks {k!r}")
            a = np.asarray(state[k])
            if a.shape != ref.shape:
                raise ValueError(f"state[{k!r}] has shape {a.shape}, this {self.fidelity} sim needs {ref.shape}")
        self._state = {k: np.array(state[k], dtype=ref.dtype, copy=True) for k, ref in self._state.items()}
        self._dirty = True

    def fork(self) -> "ClaySim":
        """A new instance of the same fidelity holding a copy of this state."""
        other = ClaySim.__new__(ClaySim)
        other.__dict__.update({k: v for k, v in self.__dict__.items() if k not in ("_state", "_token")})
        other.material = dict(self.material)
        other._token = object()
        other._state = self.get_state()
        other._dirty = True
        return other

    # ------------------------------------------------------------------ observation
    def particles(self) -> np.ndarray:
        """(N, 3) float32 particle centres in the robot frame."""
        return (self._state["x"].astype(np.float64) + self.origin).astype(np.float32)

    def volume(self) -> float:
        """Clay volume (m^3) from a density grid: sum over cells of min(fill, 1) x cell volume.

        Fill is the particles' rest volume per cell, spread with the simulation's quadratic B-spline on
        its grid and then averaged over 3x3x3 cells (a disordered particle cloud at rest density has
        per-cell fill noise of several %, which clipping would count as lost volume). Compaction (fill
        above 1 inside the clay) lowers the estimate; expansion or voids leave cells under-filled.
        """
        fill = ndimage.uniform_filter(self._fill_grid(), size=3, mode="constant")
        return float(np.minimum(fill, 1.0).sum() * self.dx**3)

    def surface_points(self, n: int = 2048, seed: int = 0) -> np.ndarray:
        """n distinct surface particles (robot frame, float32), drawn without replacement with `seed`.

        A particle is on the surface when its interpolated fill is below 0.75: its kernel reaches empty
        space. That includes the bottom face on the stage. If fewer than n qualify, the next least-filled
        particles are added, so the sample is always n distinct particles.
        """
        if not 0 < n <= self.n:
            raise ValueError(f"n must be in 1..{self.n}")
        fill = self._fill_grid()
        f_p = self._interp(fill)
        order = np.argsort(f_p, kind="stable")
        k = max(n, int(np.count_nonzero(f_p < 0.75)))
        cand = np.sort(order[:k])
        pick = np.random.default_rng(seed).choice(len(cand), size=n, replace=False)
        return self.particles()[cand[np.sort(pick)]]

    def _weights(self):
        X = self._state["x"].astype(np.float64) / self.dx
        base = np.floor(X - 0.5).astype(np.int64)
        fx = X - base
        w = np.stack([0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1.0) ** 2, 0.5 * (fx - 0.5) ** 2], 1)  # (N,3,3)
        return base, w

    def _fill_grid(self) -> np.ndarray:
        ng = self.cfg.n_grid
        base, w = self._weights()
        pvol = math.pi * CLAY_RADIUS**2 * CLAY_HEIGHT / self.n
        fill = np.zeros(ng**3)
        for i in range(3):
            for j in range(3):
                for k in range(3):
                    idx = np.ravel_multi_index((base[:, 0] + i, base[:, 1] + j, base[:, 2] + k), (ng,) * 3)
                    fill += np.bincount(idx, w[:, i, 0] * w[:, j, 1] * w[:, k, 2], minlength=ng**3)
        return (fill * pvol / self.dx**3).reshape((ng,) * 3)

    def _interp(self, grid: np.ndarray) -> np.ndarray:
        base, w = self._weights()
        out = np.zeros(self.n)
        for i in range(3):
            for j in range(3):
                for k in range(3):
                    out += w[:, i, 0] * w[:, j, 1] * w[:, k, 2] * grid[base[:, 0] + i, base[:, 1] + j, base[:, 2] + k]
        return out

    # ------------------------------------------------------------------ grasp
    def squeeze(self, x: float, y: float, z: float, rz_deg: float, d: float,
                open_width: float = OPEN_WIDTH, on_closed=None) -> dict:
        """One grasp with the executed values; returns a summary dict.

        The fingers stand open at `open_width` (fingertip separation) centred at (x, y), yaw rz_deg
        (0: closing along robot x; wrapped to [-90, 90)), fingertip bottoms at z (raised to stage top + 1 mm
        if lower). They close at finger_speed to separation d; the clay's velocities are zeroed and it
        settles (damped) in the closed fingers; the fingers open and retreat (removed); the clay settles
        again and is left at rest. Clay lying in a finger's footprint when the grasp starts is pushed out
        of the finger's face on the first substep, standing in for the descent onto it. Not thread-safe:
        call a process's sims from one thread at a time.

        on_closed: optional callable given particles() (robot frame) when the fingers reach d, before the
        clay is stopped (for checks and rendering of the closed grasp).

        Summary keys: executed (x, y, z, rz, d as simulated), substeps, sim_time_s, contact_pushes
        (particle pushes out of a finger face: 0 means the fingers never touched the clay), max_speed
        (m/s, the fastest particle during the grasp), finite (no NaN/inf in the particles).
        """
        vals = np.array([x, y, z, rz_deg, d, open_width], np.float64)
        if not np.all(np.isfinite(vals)):
            raise ValueError("squeeze got a non-finite value")
        if not 0.0 <= d <= open_width <= OPEN_WIDTH + 1e-9:
            raise ValueError(f"need 0 <= d <= open_width <= {OPEN_WIDTH}, got d={d}, open_width={open_width}")
        z = max(float(z), STAGE_TOP + MIN_CLEARANCE)
        rz = (float(rz_deg) + 90.0) % 180.0 - 90.0
        eng = self._load()
        cfg = self.cfg
        th = math.radians(rz)
        c = np.array([x, y, z]) - self.origin
        zb = c[2]
        if zb - self._stage_local[2] < 1.5 * self.dx:
            zb = 0.0  # docs/NOTES.md §3: a fingertip near the stage top is extended below it, or clay leaks under it
        eng.set_params(f_cx=c[0], f_cy=c[1], f_nx=math.cos(th), f_ny=math.sin(th), f_zb=zb,
                       f_zt=c[2] + FINGER_HEIGHT, f_hw=FINGER_WIDTH / 2, f_thick=FINGER_THICK,
                       f_margin=cfg.spacing / 2)
        eng.vmax[None] = 0.0
        eng.nmoved[None] = 0
        dt = self.dt
        speed = cfg.finger_speed
        h0, h1 = open_width / 2, d / 2
        n_close = int(math.ceil((h0 - h1) / (speed * dt))) if h0 > h1 else 0
        n_settle = int(math.ceil(cfg.settle_s / dt))
        damp = math.exp(-dt / cfg.settle_tau_s)
        h = h0
        for _ in range(n_close):
            hv = -min(speed, (h - h1) / dt)
            eng.substep(h, hv, 1.0, 1)
            h += dt * hv
        contact = int(eng.nmoved[None])
        if on_closed is not None:
            on_closed((eng.x.to_numpy().astype(np.float64) + self.origin).astype(np.float32))
        eng.zero_velocity()  # docs/NOTES.md §3: fast fingers fling the clay unless stopped at d, then settled
        for _ in range(n_settle):
            eng.substep(h1, 0.0, damp, 1)
        # Release: the fingers open and retreat. They are removed at once rather than moved outward: a
        # one-sided finger sweeping outward would pull the clay lying behind it through to its face.
        for _ in range(n_settle):
            eng.substep(h1, 0.0, damp, 0)
        vmax = float(eng.vmax[None])
        eng.zero_velocity()
        self._save()
        self._state["grasps"] = np.array(int(self._state["grasps"]) + 1, np.int64)
        return {
            "executed": {"x": float(x), "y": float(y), "z": z, "rz": rz, "d": float(d)},
            "substeps": n_close + 2 * n_settle,
            "sim_time_s": (n_close + 2 * n_settle) * dt,
            "contact_pushes": contact,
            "max_speed": vmax,
            "finite": bool(np.isfinite(self._state["x"]).all()),
        }

    def grasp(self, action) -> dict:
        """squeeze() from an action vector [x, y, z, rz_deg, d] (executed values)."""
        a = np.asarray(action, np.float64).reshape(5)
        return self.squeeze(*a)

    def try_actions(self, actions, n: int = 2048, seed: int = 0, prefix=None) -> np.ndarray:
        """(B, n, 3) surface samples of what each action would leave, each simulated from a copy of the
        current state (the oracle's lookahead), after the grasps of `prefix` (simulated once, for all); this
        sim is left exactly as it was. A grasp that made the simulation unstable leaves NaN points."""
        a = np.asarray(actions, np.float64).reshape(-1, 5)
        prefix = np.asarray([] if prefix is None else prefix, np.float64).reshape(-1, 5)
        before = self.get_state()
        out = np.full((len(a), n, 3), np.nan, np.float32)
        try:
            for action in prefix:
                if not self.grasp(action)["finite"]:
                    return out
            start = self.get_state() if len(prefix) else before
            for i, action in enumerate(a):
                self.set_state(start)
                finite = self.grasp(action)["finite"]
                out[i] = self.surface_points(n, seed) if finite else np.nan
        finally:
            self.set_state(before)
        return out

    # ------------------------------------------------------------------ engine plumbing
    def _load(self):
        eng = self._engine
        if self._dirty or getattr(eng, "owner", None) is not self._token:
            m = self.material
            E, nu = m["E"], m["nu"]
            pvol = math.pi * CLAY_RADIUS**2 * CLAY_HEIGHT / self.n
            eng.set_params(dt=self.dt, dx=self.dx, inv_dx=1.0 / self.dx, p_vol=pvol, p_mass=pvol * m["density"],
                           mu=E / (2 * (1 + nu)), kappa=E / (3 * (1 - 2 * nu)), tau_y=m["yield_stress"],
                           g=9.81, mu_finger=m["finger_friction"], mu_stage=m["stage_friction"],
                           alpha_j=self.cfg.alpha_j, rho_ref=m["density"],
                           stage_x=self._stage_local[0], stage_y=self._stage_local[1],
                           stage_z=self._stage_local[2], stage_r=STAGE_RADIUS, anchor_r=0.005)
            st = self._state
            eng.n[None] = self.n
            eng.x.from_numpy(st["x"])
            eng.v.from_numpy(st["v"])
            eng.C.from_numpy(st["C"])
            eng.b.from_numpy(st["b"])
            eng.refresh_stress()
            eng.owner = self._token
            self._dirty = False
        return eng

    def _save(self) -> None:
        eng = self._engine
        for k in ("x", "v", "C", "b"):
            self._state[k] = getattr(eng, k).to_numpy()


def neck_extent(points: np.ndarray, x: float, y: float, z: float, rz_deg: float, spacing: float,
                reach: float = OPEN_WIDTH / 2, band: float = 0.004) -> tuple[float, float]:
    """(lo, hi): where the clay at a grasp line starts and ends along the closing axis (metres from the
    grasp centre; (nan, nan) if there is none).

    Uses the points within `band` of the grasp line (measured across the closing axis), above the
    fingertip bottoms + 2 mm, and within `reach` of the centre along the axis. To measure the neck a grasp
    left, pass reach = d/2 + half a finger thickness: that keeps the clay between the fingers and drops
    clay lying behind them. Each particle stands for a cube of clay: half a spacing is added at both ends.
    """
    th = math.radians(rz_deg)
    n = np.array([math.cos(th), math.sin(th)])
    r = np.asarray(points, np.float64)[:, :2] - [x, y]
    a = r @ n
    lat = r @ np.array([-n[1], n[0]])
    zb = max(z, STAGE_TOP + MIN_CLEARANCE) + 0.002
    sel = a[(np.abs(lat) < band) & (np.asarray(points)[:, 2] > zb) & (np.abs(a) < reach)]
    if len(sel) < 2:
        return float("nan"), float("nan")
    return float(sel.min() - spacing / 2), float(sel.max() + spacing / 2)


def neck_width(points: np.ndarray, x: float, y: float, z: float, rz_deg: float, spacing: float,
               reach: float = OPEN_WIDTH / 2, band: float = 0.004) -> float:
    """Clay width along a grasp's closing axis at the grasp line (see neck_extent; nan if no clay)."""
    lo, hi = neck_extent(points, x, y, z, rz_deg, spacing, reach, band)
    return hi - lo
