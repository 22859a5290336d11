"""Taichi MLS-MPM engine for the clay: fields and kernels, in the simulation's local frame (metres).

One `Engine` per grid resolution per process holds the Taichi fields; simulator instances keep their own
state as numpy arrays and load it into the engine when they run (see clay.py). Choices follow
docs/NOTES.md section 3:

- particle-to-grid is a *serialised* range loop: on CPU parallel float atomics are CAS loops, slower and
  not reproducible with 2 threads; the serial loop is fast and bitwise identical for any thread count;
- the elastic left Cauchy-Green tensor b = Fe Fe^T is stored instead of F, so the J2 (von Mises) return
  mapping needs no SVD (stress of an isotropic material depends on b only);
- each particle's J is relaxed toward the J implied by the grid density, which stops the ~3 %/grasp
  compaction of plain MLS-MPM;
- the finger boundary is applied after the stage's, fingers are one-sided (everything in the finger's
  footprint behind its inner face is pushed out of the face), and particles are clamped inside the grid;
- every material value lives in a field, so Taichi's offline-cache key does not change with them.
"""
# No `from __future__ import annotations`: Taichi reads kernel argument annotations as objects.
import logging

import taichi as ti

_TI_THREADS = []  # the thread count Taichi was initialised with in this process


def ensure_taichi(threads: int | None = None, cache_dir: str | None = None) -> None:
    """Initialise Taichi's CPU backend once per process.

    threads=None uses Taichi's default (all cores). Re-initialising would invalidate every field, so a
    later call asking for another thread count keeps the first one, with a warning: results do not depend
    on the thread count (the particle-to-grid loop is serial), only the speed does.
    """
    if _TI_THREADS:
        if threads is not None and _TI_THREADS[0] != threads:
            logging.getLogger("sculptbot.world.clay").warning(
                "taichi already runs with cpu_max_num_threads=%s in this process; keeping it (asked: %s)",
                _TI_THREADS[0], threads)
        return
    kw = dict(arch=ti.cpu, default_fp=ti.f32, random_seed=0, offline_cache=True, log_level=ti.WARN)
    if threads is not None:
        kw["cpu_max_num_threads"] = int(threads)
    if cache_dir is not None:
        kw["offline_cache_file_path"] = cache_dir
    ti.init(**kw)
    _TI_THREADS.append(threads)


@ti.data_oriented
class Engine:
    """Fields and kernels for `n_max` particles on an `n_grid`^3 grid of spacing `dx` (local frame)."""

    def __init__(self, n_grid: int, dx: float, n_max: int, serial_p2g: bool = True):
        # serial_p2g=False is the parallel-atomics variant, kept only as a benchmark baseline
        self.n_grid, self.dx, self.n_max, self.serial_p2g = n_grid, dx, n_max, serial_p2g
        self.x = ti.Vector.field(3, ti.f32, n_max)
        self.v = ti.Vector.field(3, ti.f32, n_max)
        self.C = ti.Matrix.field(3, 3, ti.f32, n_max)
        self.b = ti.Matrix.field(3, 3, ti.f32, n_max)  # elastic left Cauchy-Green tensor
        self.S = ti.Matrix.field(3, 3, ti.f32, n_max)  # stress momentum term for the next substep
        self.jg = ti.field(ti.f32, n_max)  # J implied by the grid density (for the volume fix)
        self.gv = ti.Vector.field(3, ti.f32, (n_grid,) * 3)
        self.gm = ti.field(ti.f32, (n_grid,) * 3)
        self.n = ti.field(ti.i32, ())
        self.vmax = ti.field(ti.f32, ())
        self.nmoved = ti.field(ti.i32, ())  # particles pushed out of a finger (contact indicator)
        # scalar parameters, set from Python (fields, not constants: stable kernel-cache keys)
        names = ("dt dx inv_dx p_vol p_mass mu kappa tau_y g mu_finger mu_stage alpha_j rho_ref "
                 "stage_x stage_y stage_z stage_r anchor_r "
                 "f_cx f_cy f_nx f_ny f_zb f_zt f_hw f_thick f_margin").split()
        self.p = {k: ti.field(ti.f32, ()) for k in names}
        for k, f in self.p.items():
            setattr(self, "p_" + k, f)

    def set_params(self, **values: float) -> None:
        for k, val in values.items():
            self.p[k][None] = float(val)

    # ------------------------------------------------------------------ one substep
    @ti.kernel
    def substep(self, h: ti.f32, hv: ti.f32, damp: ti.f32, fingers: ti.i32):
        """Advance dt. Fingers' inner faces at half-separation h, moving at dh/dt = hv; damp scales grid v."""
        dt = self.p_dt[None]
        dx = self.p_dx[None]
        inv_dx = self.p_inv_dx[None]
        n = self.n[None]
        for I in ti.grouped(self.gm):
            self.gm[I] = 0.0
            self.gv[I] = ti.Vector.zero(ti.f32, 3)
        # particle-to-grid, serialised (docs/NOTES.md §3: fast and bitwise deterministic on CPU)
        ti.loop_config(serialize=self.serial_p2g)
        for p in range(n):
            Xp = self.x[p] * inv_dx
            base = ti.cast(Xp - 0.5, ti.i32)
            fx = Xp - base
            w = [0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1.0) ** 2, 0.5 * (fx - 0.5) ** 2]
            mv = self.p_p_mass[None] * self.v[p]
            affine = self.S[p] + self.p_p_mass[None] * self.C[p]
            for i, j, k in ti.static(ti.ndrange(3, 3, 3)):
                off = ti.Vector([i, j, k])
                dpos = (off - fx) * dx
                wt = w[i][0] * w[j][1] * w[k][2]
                self.gv[base + off] += wt * (mv + affine @ dpos)
                self.gm[base + off] += wt * self.p_p_mass[None]
        for I in ti.grouped(self.gm):
            if self.gm[I] > 0.0:
                vel = self.gv[I] / self.gm[I]
                vel[2] -= dt * self.p_g[None]
                vel = self._boundaries(I, vel, dx, h, hv, fingers)
                self.gv[I] = vel * damp
        h_new = h + dt * hv
        for p in range(n):
            self._g2p(p, dt, dx, inv_dx, h_new, hv, fingers)
        # the next substep's stress, from the new C: state is then (x, v, C, b), S derives from b. A loop
        # of its own: fused into the G2P loop above, the pair ran 2x slower (measured).
        for p in range(n):
            b = self._update_b(self.b[p], self.C[p], self.jg[p], dt)
            self.b[p] = b
            self.S[p] = self._stress_term(b, dt, inv_dx)

    @ti.func
    def _update_b(self, b, C, jg, dt):
        """Advance b with the new velocity gradient, fix volume, return-map; returns the new b."""
        L = ti.Matrix.identity(ti.f32, 3) + dt * C
        b = L @ b @ L.transpose()
        J = ti.sqrt(ti.max(b.determinant(), 1e-6))
        # volume fix: relax J toward the grid-density J; only compaction is corrected (jg > 1 also happens
        # at free surfaces, where the grid density is low because the kernel reaches into empty space)
        Jt = J + self.p_alpha_j[None] * (ti.min(jg, 1.0) - J)
        Jt = ti.min(ti.max(Jt, 0.5), 1.5)
        b *= ti.pow(Jt / J, 2.0 / 3.0)
        j23 = ti.pow(Jt, 2.0 / 3.0)
        tr3 = b.trace() / (3.0 * j23)
        s = self.p_mu[None] * (b / j23 - tr3 * ti.Matrix.identity(ti.f32, 3))
        ns = s.norm()
        if ns > self.p_tau_y[None]:
            # J2 return mapping on b (radial return of the deviatoric Kirchhoff stress, trace kept)
            s *= self.p_tau_y[None] / ns
            b = (s / self.p_mu[None] + tr3 * ti.Matrix.identity(ti.f32, 3)) * j23
        return b

    @ti.func
    def _stress_term(self, b, dt, inv_dx):
        """MLS-MPM momentum term of the Kirchhoff stress of b (compressible neo-Hookean on b)."""
        J = ti.sqrt(ti.max(b.determinant(), 1e-6))
        bbar = b / ti.pow(J, 2.0 / 3.0)
        tau = self.p_mu[None] * (bbar - bbar.trace() / 3.0 * ti.Matrix.identity(ti.f32, 3))
        tau += 0.5 * self.p_kappa[None] * (J * J - 1.0) * ti.Matrix.identity(ti.f32, 3)
        return -dt * self.p_p_vol[None] * 4.0 * inv_dx * inv_dx * tau

    @ti.func
    def _contact(self, vel, vwall, nrm, mu):
        """Frictional one-sided contact: no motion into the wall, Coulomb friction on the rest."""
        vr = vel - vwall
        vn = vr.dot(nrm)
        out = vel
        if vn < 0.0:
            vt = vr - vn * nrm
            lt = vt.norm()
            scale = 0.0
            if lt > 1e-12:
                scale = ti.max(0.0, 1.0 + mu * vn / lt)
            out = vwall + scale * vt
        return out

    @ti.func
    def _in_finger(self, pos, s, h, margin):
        """Coordinates of pos relative to finger s (+1/-1); inside = in its one-sided region: the finger
        (inner face at h, back face at h + thickness) plus `margin` in front of the face."""
        rx = pos[0] - self.p_f_cx[None]
        ry = pos[1] - self.p_f_cy[None]
        a = s * (rx * self.p_f_nx[None] + ry * self.p_f_ny[None])  # along the closing axis, outward
        lat = -rx * self.p_f_ny[None] + ry * self.p_f_nx[None]
        inside = (a >= h - margin and a <= h + self.p_f_thick[None] and ti.abs(lat) <= self.p_f_hw[None]
                  and pos[2] >= self.p_f_zb[None] and pos[2] <= self.p_f_zt[None])
        return inside, a

    @ti.func
    def _boundaries(self, I, vel, dx, h, hv, fingers):
        pos = I * dx
        ng = self.gm.shape[0]
        for d in ti.static(range(3)):  # domain walls (the floor stands in for the table)
            if I[d] < 3 and vel[d] < 0.0:
                vel[d] = 0.0
            if I[d] > ng - 3 and vel[d] > 0.0:
                vel[d] = 0.0
        rx = pos[0] - self.p_stage_x[None]
        ry = pos[1] - self.p_stage_y[None]
        r = ti.sqrt(rx * rx + ry * ry)
        if pos[2] <= self.p_stage_z[None] and r <= self.p_stage_r[None]:
            nrm = ti.Vector([0.0, 0.0, 1.0])
            if self.p_stage_z[None] - pos[2] > self.p_stage_r[None] - r:  # nearer the side wall
                nrm = ti.Vector([rx / r, ry / r, 0.0])
            vel = self._contact(vel, ti.Vector.zero(ti.f32, 3), nrm, self.p_mu_stage[None])
            if r <= self.p_anchor_r[None]:  # the screw holding the clay at the stage centre
                vel = ti.Vector.zero(ti.f32, 3)
        if fingers != 0:  # after the stage (docs/NOTES.md §3: otherwise thin fingers leak)
            for si in ti.static(range(2)):
                s = 1.0 - 2.0 * si
                inside, a = self._in_finger(pos, s, h, 0.0)
                if inside:
                    nrm = ti.Vector([-s * self.p_f_nx[None], -s * self.p_f_ny[None], 0.0])
                    vel = self._contact(vel, -hv * nrm, nrm, self.p_mu_finger[None])
        return vel

    @ti.func
    def _g2p(self, p, dt, dx, inv_dx, h_new, hv, fingers):
        # particle centres stay half a lattice spacing off the face: a particle stands for a cube of clay
        margin = self.p_f_margin[None]
        Xp = self.x[p] * inv_dx
        base = ti.cast(Xp - 0.5, ti.i32)
        fx = Xp - base
        w = [0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1.0) ** 2, 0.5 * (fx - 0.5) ** 2]
        nv = ti.Vector.zero(ti.f32, 3)
        nC = ti.Matrix.zero(ti.f32, 3, 3)
        rho = 0.0
        for i, j, k in ti.static(ti.ndrange(3, 3, 3)):
            off = ti.Vector([i, j, k])
            dpos = off - fx
            wt = w[i][0] * w[j][1] * w[k][2]
            gvel = self.gv[base + off]
            nv += wt * gvel
            nC += 4.0 * inv_dx * wt * gvel.outer_product(dpos)
            rho += wt * self.gm[base + off]
        self.jg[p] = self.p_rho_ref[None] * dx * dx * dx / ti.max(rho, 1e-12)
        pos = self.x[p] + dt * nv
        # particle-level guards: nothing enters the stage or a finger, nothing leaves the grid
        rx = pos[0] - self.p_stage_x[None]
        ry = pos[1] - self.p_stage_y[None]
        if pos[2] < self.p_stage_z[None] and rx * rx + ry * ry <= self.p_stage_r[None] ** 2:
            pos[2] = self.p_stage_z[None]
            nv[2] = ti.max(nv[2], 0.0)
        if fingers != 0:
            for si in ti.static(range(2)):
                s = 1.0 - 2.0 * si
                inside, a = self._in_finger(pos, s, h_new, margin)
                if inside:
                    nx = s * self.p_f_nx[None]
                    ny = s * self.p_f_ny[None]
                    pos[0] -= (a - (h_new - margin)) * nx
                    pos[1] -= (a - (h_new - margin)) * ny
                    vn = nv[0] * nx + nv[1] * ny  # outward speed; the face moves outward at hv
                    if vn > hv:
                        nv[0] -= (vn - hv) * nx
                        nv[1] -= (vn - hv) * ny
                    ti.atomic_add(self.nmoved[None], 1)
        lo = 2.0 * dx
        hi = (self.gm.shape[0] - 2) * dx
        for d in ti.static(range(3)):
            pos[d] = ti.min(ti.max(pos[d], lo), hi)
        sp = nv.norm()
        if sp > self.vmax[None]:
            ti.atomic_max(self.vmax[None], sp)
        self.v[p] = nv
        self.C[p] = nC
        self.x[p] = pos

    # ------------------------------------------------------------------ helpers
    @ti.kernel
    def refresh_stress(self):
        """Stress terms from the stored b (after loading a state)."""
        for p in range(self.n[None]):
            self.S[p] = self._stress_term(self.b[p], self.p_dt[None], self.p_inv_dx[None])

    @ti.kernel
    def zero_velocity(self):
        for p in range(self.n[None]):
            self.v[p] = ti.Vector.zero(ti.f32, 3)
            self.C[p] = ti.Matrix.zero(ti.f32, 3, 3)

