"""Render benchmark: one 640x480 colour + depth frame of the simulated cell (about 15k clay particles on the
stage, D415 noise) per camera, against baselines measured in the same run:

- the obvious implementation: every pixel ray cast against all meshes (table included), the clay splatted
  with a Python loop over particles;
- the clay as a mesh instead of splats: open3d alpha shape of the particles, ray cast with the rest
  (the mesh build is paid every frame, since the clay changes after every grasp).

    python -m benchmarks.bench_render      # prints a Markdown section
"""
from __future__ import annotations

import statistics
import time

import numpy as np

from services.world import render as rd
from services.world import scene as sc

REPEATS = 5  # renders per camera for the median


def timed(fn, repeats):
    """Median wall ms; the CPU ms of this process go to CPU_MS (on a shared 2-core host the wall time
    includes waiting for a core, the CPU time does not)."""
    times, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
    CPU_MS.append(statistics.median(cpu))
    return statistics.median(times)


CPU_MS: list[float] = []


def naive_render(state, cam):
    """Whole-image ray cast with the table as a mesh, clay splatted one particle at a time in Python."""
    import open3d as o3d
    K, pose = cam.intrinsics, cam.pose_world_camera
    meshes = [(m, rgb, rd.TABLE) for m, rgb in sc.static_meshes()]
    scene = rd._build_scene(meshes)[0]
    dirs, _ = rd._world_rays(K, pose)
    rays = np.concatenate([np.broadcast_to(pose[:3, 3].astype(np.float32), dirs.shape), dirs], -1)
    z = scene.cast_rays(o3d.core.Tensor(rays.reshape(-1, 6)))["t_hit"].numpy().reshape(K.height, K.width).copy()
    r = rd.SPHERE_SCALE * state.particle_radius
    pc = (state.particles - pose[:3, 3]) @ pose[:3, :3]
    for x, y, zc in pc:
        u, v, rp = K.fx * x / zc + K.cx, K.fy * y / zc + K.cy, K.fx * r / zc
        for py in range(int(np.ceil(v - rp)), int(np.floor(v + rp)) + 1):
            for px in range(int(np.ceil(u - rp)), int(np.floor(u + rp)) + 1):
                q = ((px - u) ** 2 + (py - v) ** 2) / rp ** 2
                if q < 1 and 0 <= px < K.width and 0 <= py < K.height:
                    z[py, px] = min(z[py, px], zc - r * np.sqrt(1 - q))
    return z


def alpha_mesh_render(state, cam):
    import open3d as o3d
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(state.particles))
    mesh = o3d.geometry.TriangleMesh.create_from_point_cloud_alpha_shape(cloud, 4 * state.particle_radius)
    mesh.compute_triangle_normals()
    return rd.render(sc.SceneState(extra_meshes=((mesh, sc.CLAY_RGB),)), cam, seed=0)


def main() -> None:
    particles, spacing = sc.cylinder_particles(15300)
    state = sc.SceneState(particles=particles, particle_radius=spacing / 2)
    cams = sc.default_cameras()
    rd.render(state, cams[0], seed=0)  # warm-up: open3d import, scene build

    def cold(cam):  # the first frame of a camera: static scene ray cast and shaded, then cached
        rd._cached_static_layers.cache_clear()
        rd.render(state, cam, seed=1)

    def over_cameras(fn):  # (wall, cpu) medians over the cameras
        CPU_MS.clear()
        wall = statistics.median(timed(lambda c=c: fn(c), REPEATS) for c in cams)
        return wall, statistics.median(CPU_MS)

    ours, ours_cpu = over_cameras(lambda c: rd.render(state, c, seed=1))
    ideal, ideal_cpu = over_cameras(lambda c: rd.render(state, c, seed=1, noise=None))
    first, first_cpu = over_cameras(cold)
    cam = cams[0]
    K, pose = cam.intrinsics, cam.pose_world_camera
    t_static = timed(lambda: rd._static_layers(sc.SceneState(), K, pose), REPEATS)
    t_splat = timed(lambda: rd._splat_spheres(particles, rd.SPHERE_SCALE * spacing / 2, K, pose), REPEATS)
    t_layers = timed(lambda: rd.render_layers(state, K, pose), REPEATS)
    layers = rd.render_layers(state, K, pose)
    t_sensor = timed(lambda: (rd._color(layers, np.random.default_rng(0), rd.DEFAULT_NOISE),
                              rd._depth_mm(layers, np.random.default_rng(0), rd.DEFAULT_NOISE)), REPEATS)
    CPU_MS.clear()
    t_naive = timed(lambda: naive_render(state, cam), 1)
    t_alpha = timed(lambda: alpha_mesh_render(state, cam), 1)
    naive_cpu, alpha_cpu = CPU_MS

    print("## Simulated camera render (services/world/render.py)\n")
    print(f"One 640x480 colour + uint16 depth frame, {len(particles)} clay particles, the four default cameras; "
          f"median of {REPEATS} renders per camera, then over cameras. Baselines in the same run, camera cam0.\n")
    print("| path | wall ms / camera | CPU ms / camera | wall vs ours |")
    print("|---|---:|---:|---:|")
    for name, ms, cpu in (("**ours**, per frame: static scene cached per camera, clay splatted (numpy z-buffer), "
                           "D415 noise", ours, ours_cpu),
                          ("ours, noise-free", ideal, ideal_cpu),
                          ("ours, first frame of a camera (table analytic, meshes ray cast in their image box, "
                           "shading; then cached)", first, first_cpu),
                          ("naive: whole-image ray cast incl. table mesh, Python loop per particle, no noise",
                           t_naive, naive_cpu),
                          ("clay as open3d alpha-shape mesh (built per frame) + ray cast, noise", t_alpha, alpha_cpu)):
        print(f"| {name} | {ms:.1f} | {cpu:.1f} | {ms / ours:.1f}x |")
    print(f"\nBreakdown (cam0): static scene build {t_static:.1f} ms (once per camera), clay splat {t_splat:.1f} ms, "
          f"layers with clay {t_layers:.1f} ms, colour + depth noise {t_sensor:.1f} ms (wall). Target: <= 100 ms per "
          f"camera. CPU time counts every thread of the process (open3d ray casting uses several).")


if __name__ == "__main__":
    main()
