"""Fusion benchmark: four rendered frames -> one published 2048-point clay cloud, and its accuracy.

    nice python -m benchmarks.bench_fusion [--rounds N]

Prints a Markdown section. Timed is the service path: the four CameraFrame payloads are decoded by the
Runner, fused, and the PointCloud encoded as the bus would. The machine is shared and noisy, so the time
is also given as a ratio against a baseline measured in the same run, round by round interleaved: the
paper's order without this implementation's shortcuts (whole images deprojected, statistical outlier
removal on every clay point before voxelising, open3d's tensor-API farthest point sampling).
"""
from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
from scipy.spatial import cKDTree

from sculptbot.runtime.messages import encode
from sculptbot.interfaces import CameraFrame
from sculptbot.runtime.service import Runner
from services.fusion import DEFAULT_CALIBRATION, calibrate
from services.fusion import pipeline as P
from services.fusion.service import FusionService
from services.world import render, scene

TARGET_MS = 150.0


def baseline(views: list[P.View], p: P.Params, tensor_fps: bool = True) -> np.ndarray:
    """The paper's pipeline order, unoptimised (the same colour box, voxel, base plane and point count)."""
    import open3d as o3d
    pts, rgb = [], []
    for v in views:
        pc, pix = P.deproject(v.depth, v.intrinsics, v.depth_scale_m)  # the whole image
        pw = P.transform(pc, v.pose_robot_camera)
        keep = P.crop_mask(pw, p.stage)
        pts.append(pw[keep])
        rgb.append(v.color.reshape(-1, 3)[pix[keep]])
    scene_pts, colors = np.concatenate(pts), np.concatenate(rgb)
    clay = scene_pts[P.lab_mask(P.rgb_to_lab(colors), p.lab_min, p.lab_max)]
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(clay))
    pcd, _ = pcd.remove_statistical_outlier(p.outlier_k, p.outlier_std)
    surface = P.voxel_mean(np.asarray(pcd.points), p.voxel)
    closed = np.concatenate([surface, P.base_plane(surface, P.clay_foot(surface, p.stage.top_z, p.base_lift),
                                                   p.base_band, p.base_spacing)])
    if not tensor_fps:
        return closed[P.fps(closed, p.n_points, p.seed)].astype(np.float32)
    t = o3d.t.geometry.PointCloud(o3d.core.Tensor(closed))
    return t.farthest_point_down_sample(p.n_points).point.positions.numpy().astype(np.float32)


def step_times(views, params) -> dict[str, float]:
    import cProfile
    import pstats
    prof = cProfile.Profile()
    prof.runcall(P.fuse, views, params)
    stats = pstats.Stats(prof).stats
    names = ["stage_roi", "deproject", "transform", "crop_mask", "rgb_to_lab", "voxel_mean", "outlier_mask",
             "clay_foot", "base_plane", "fps"]
    out = {}
    for (path, _, func), (_, _, _, cum, _) in stats.items():
        if path.endswith("pipeline.py") and func in names:
            out[func] = out.get(func, 0.0) + cum * 1000
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=20)
    ap.add_argument("--baseline-every", type=int, default=4, help="time the baseline every Nth round")
    args = ap.parse_args(argv)

    from services.world.clay import ClaySim
    sim = ClaySim("default", threads=1)
    truth = sim.surface_points(4096, seed=0)
    state = scene.SceneState(particles=sim.particles(), particle_radius=sim.cfg.spacing / 2)
    cams = scene.default_cameras()
    poses = calibrate.load(DEFAULT_CALIBRATION)
    images = {c.name: render.render(state, c, seed=i) for i, c in enumerate(cams)}

    published = []
    runner = Runner(FusionService.from_config_dict({}), lambda name, msg: published.append(encode(msg)),
                    lambda *a: None)
    runner.start(0)

    def payloads(r: int) -> list[tuple[str, bytes]]:
        out = []
        for c in cams:
            f = CameraFrame(camera=c.name, frame=r, capture_ns=r, intrinsics=c.intrinsics,
                            color=images[c.name][0], depth_mm=images[c.name][1], serial="sim")
            out.append((f"frames/{c.name}", encode(f.with_header(f.header.__class__("bench", r, r * 1000)))))
        return out

    views = [P.View(c.name, *images[c.name], c.intrinsics, 0.001, poses[c.name]) for c in cams]
    params = runner.service.params
    ours, ours_cpu, base, legacy = [], [], [], []
    for r in range(1, args.rounds + 1):
        msgs = payloads(r)
        t0, c0 = time.perf_counter(), time.process_time()
        for name, payload in msgs:
            runner.message(name, payload)
        ours.append((time.perf_counter() - t0) * 1000)
        ours_cpu.append((time.process_time() - c0) * 1000)
        if (r - 1) % args.baseline_every == 0:
            t0 = time.perf_counter()
            base_cloud = baseline(views, params)
            base.append((time.perf_counter() - t0) * 1000)
            t0 = time.perf_counter()
            baseline(views, params, tensor_fps=False)
            legacy.append((time.perf_counter() - t0) * 1000)
    assert len(published) == args.rounds and runner.errors == 0, runner.last_error
    fused = P.fuse(views, params)
    to_true = cKDTree(truth).query(fused.points)[0].mean() * 1000
    from_true = cKDTree(fused.points).query(truth)[0].mean() * 1000
    b_to = cKDTree(truth).query(base_cloud)[0].mean() * 1000
    b_from = cKDTree(base_cloud).query(truth)[0].mean() * 1000
    steps = step_times(views, params)
    med, bmed = statistics.median(ours), statistics.median(base)

    print("## Fusion (services/fusion)\n")
    print(f"Four 640x480 frames of the simulated start shape (scene.default_cameras(), poses from "
          f"{DEFAULT_CALIBRATION.split('/work/main/')[-1]}) -> one published 2048-point cloud: decode, fuse, encode. "
          f"{args.rounds} rounds, the baseline every {args.baseline_every}th, interleaved.\n")
    print("| variant | ms per cloud (median) | min | max | CPU ms (median) | target | vs baseline | "
          "fused -> true (mm) | true -> fused (mm) |")
    print("|---|---|---|---|---|---|---|---|---|")
    print(f"| service path (ROI + depth range, colour before deprojection, voxel before outlier removal, legacy "
          f"FPS) | {med:.1f} | {min(ours):.1f} | {max(ours):.1f} | {statistics.median(ours_cpu):.1f} | "
          f"<= {TARGET_MS:.0f} | {med / bmed:.3f}x | {to_true:.2f} | {from_true:.2f} |")
    print(f"| baseline: paper order, whole images, tensor FPS | {bmed:.1f} | {min(base):.1f} | {max(base):.1f} | - | "
          f"- | 1.00x | {b_to:.2f} | {b_from:.2f} |")
    lmed = statistics.median(legacy)
    print(f"| paper order, whole images, legacy FPS (this pipeline's FPS) | {lmed:.1f} | {min(legacy):.1f} | "
          f"{max(legacy):.1f} | - | - | {lmed / bmed:.3f}x | - | - |")
    print(f"\nSpeed-up over the baseline: {bmed / med:.0f}x. Load average during the run: "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (wall times stretch with it; CPU time does not).")
    print(f"\nPoints after each step (one round): {fused.counts}. Accuracy: mean nearest-neighbour distance "
          "against ClaySim.surface_points(4096) (particle centres; the rendered surface lies about one particle "
          "radius, 0.8-1.1 mm, outside them).\n")
    print("Where the time goes (one fuse() under cProfile, cumulative ms; profiling adds overhead): "
          + ", ".join(f"{k} {v:.1f}" for k, v in steps.items()) + ".\n")


if __name__ == "__main__":
    main()
