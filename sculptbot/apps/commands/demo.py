"""`sculptbot demo`: the most complete pipeline that exists, on the simulated world.

It launches the simulated cell (launch/sim.yaml: router, world, arm, four cameras, fusion) and a recorder,
then observes (a capture round from four cameras, fused into a 2048-point clay cloud), squeezes the clay with
one grasp through the real franky client, and observes again. It writes a PNG of every camera and of the
fused clay before and after, reports how far the fused clouds are from the simulator's true surface,
leaves the MCAP recording of the whole conversation, and re-executes fusion against that recording
(`sculptbot replay --check fusion`) to show it reproduces the recorded clouds byte for byte.
"""
from __future__ import annotations

import os
import time

import numpy as np

from sculptbot.apps.arg_types import folder
from sculptbot.apps.cell import spawn_sculptbot, stop_process, waiting_notice
from sculptbot.apps.commands.record import out_folder, output_problem
from sculptbot.runtime.files import atomic_write
from sculptbot.apps.run_recording import RunRecording

from sculptbot.apps import REPO_ROOT as ROOT  # noqa: E402
DEMO_GRASP = [0.6, 0.0, 0.20, 30.0, 0.015]  # a full-depth squeeze across the middle, 30 degrees of yaw
CHANGE_MM = 4  # well above the simulated sensor noise (about 1 mm at 0.5 m)


def register(sub) -> None:
    p = sub.add_parser("demo", help="run the simulated cell end to end and leave a recording and a PNG")
    p.add_argument("--launch", default=os.path.join(ROOT, "launch", "sim.yaml"))
    p.add_argument("--out", type=folder, default=os.path.join(ROOT, "out", "demo"), help="folder for the PNG")
    p.add_argument("--recording", default=None, help="MCAP file (default recordings/demo-<time>.mcap)")
    p.add_argument("--grasp", type=float, nargs=5, default=DEMO_GRASP, metavar=("X", "Y", "Z", "RZ", "D"))
    p.set_defaults(func=cmd_demo)




def surface_error_mm(cloud: np.ndarray, truth: np.ndarray) -> float:
    """Mean nearest-neighbour distance, cloud to truth and back, averaged (fusion's accuracy measure)."""
    from scipy.spatial import cKDTree
    return 1000 * (cKDTree(truth).query(cloud)[0].mean() + cKDTree(cloud).query(truth)[0].mean()) / 2


def neck_width(points: np.ndarray, action) -> float:
    """Width of the clay along the closing axis, within 3 mm of the grasp line (where the fingers were)."""
    p = np.asarray(points, float)[:, :2] - np.asarray(action[:2], float)
    th = np.deg2rad(action[3])
    along, across = p @ [np.cos(th), np.sin(th)], p @ [-np.sin(th), np.cos(th)]
    band = np.abs(across) < 0.003
    return float(np.ptp(along[band])) if band.any() else float("nan")


def _changed_fraction(before: np.ndarray, after: np.ndarray) -> float:
    valid = (before > 0) & (after > 0)
    return float(np.mean(np.abs(before.astype(np.int32) - after.astype(np.int32))[valid] > CHANGE_MM))


def save_figure(before: dict, after: dict, clouds: tuple, path: str) -> None:
    """Rows: colour before/after, depth before/after per camera; last row the fused clouds (two views). One
    scale wherever before and after are compared: a camera's two depth images, and both clouds in position
    and in height colour."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    cams = sorted(before)
    fig = plt.figure(figsize=(4 * len(cams), 15))
    rows = [("before", before, "color"), ("after", after, "color"), ("before", before, "depth"),
            ("after", after, "depth")]
    seen = {cam: np.concatenate([f[cam].depth_mm[f[cam].depth_mm > 0].ravel() for f in (before, after)])
            for cam in cams}
    limits = {cam: (np.percentile(v, 1), np.percentile(v, 99)) if len(v) else (0, 1) for cam, v in seen.items()}
    for i, (label, frames, kind) in enumerate(rows):
        for j, cam in enumerate(cams):
            ax = fig.add_subplot(5, len(cams), i * len(cams) + j + 1)
            f = frames[cam]
            if kind == "color":
                ax.imshow(f.color)
                ax.set_title(f"{cam} colour, {label}", fontsize=9)
            else:
                d = f.depth_mm.astype(float)
                d[d == 0] = np.nan   # no depth there
                image = ax.imshow(d, cmap="viridis", vmin=limits[cam][0], vmax=limits[cam][1])
                fig.colorbar(image, ax=ax, label="depth, mm", shrink=0.8)
                ax.set_title(f"{cam} depth, {label}", fontsize=9)
            ax.axis("off")
    every = np.concatenate([np.asarray(c, np.float64) for c in clouds]) * 100
    low, high = every.min(axis=0) - 0.5, every.max(axis=0) + 0.5
    for k, (label, pts) in enumerate([("fused clay before", clouds[0]), ("fused clay after", clouds[1])]):
        for v, (a, b, name) in enumerate([(0, 1, "top (x, y)"), (0, 2, "side (x, z)")]):
            ax = fig.add_subplot(5, len(cams), 4 * len(cams) + 2 * k + v + 1)
            shown = pts[np.argsort(pts[:, 2], kind="stable")] if v == 0 else pts   # from above: the top drawn last
            dots = ax.scatter(shown[:, a] * 100, shown[:, b] * 100, s=1, c=shown[:, 2] * 100, cmap="viridis",
                              vmin=low[2], vmax=high[2])
            ax.set_xlim(low[a], high[a])
            ax.set_ylim(low[b], high[b])
            ax.set_aspect("equal")
            ax.set_title(f"{label}, {name}, cm", fontsize=9)
    fig.colorbar(dots, ax=ax, label="height z, cm", shrink=0.8)
    rounds = f"capture rounds {before[cams[0]].frame} and {after[cams[0]].frame}" if cams else ""
    fig.suptitle(f"make demo: one grasp, observed by {len(cams)} cameras before and after ({rounds})")
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=80))
    plt.close(fig)


def grasp_problem(grasp, launch) -> str | None:
    """Why the launched cell's arm would refuse this grasp (its workspace limits: its config in the launch
    file, or the arm service's defaults), or None."""
    from services.arm.service import ArmService, outside_workspace
    action = np.asarray(grasp, dtype=float)
    if not np.isfinite(action).all():
        return "X Y Z RZ D must be numbers, not NaN or infinity"
    arms = [s for s in launch.services if s.kind == "arm"]
    try:
        config = ArmService.check_config(arms[0].full_config() if arms else {})
    except (ValueError, TypeError):   # an arm config `up` refuses: it says so when it checks the file
        return None
    bad = outside_workspace(config, action)
    return f"outside the arm's workspace limits: {'; '.join(bad)} (m, m, m, degrees, m)" if bad else None


def cmd_demo(args) -> int:
    from sculptbot.apps.cell import Cell

    from sculptbot.runtime.launch import bus_config, load_launch
    launch = load_launch(args.launch)
    cfg = bus_config(launch, None)   # the robot and router of the cell it launches
    robot = cfg.robot
    problem = grasp_problem(args.grasp, launch)
    if problem:   # now, not minutes from now when the arm of the launched cell refuses it
        raise ValueError(f"--grasp {' '.join(f'{v:g}' for v in args.grasp)}: {problem}")
    out_folder(args.out)
    os.makedirs(os.path.join(ROOT, "recordings"), exist_ok=True)
    recording = args.recording or os.path.join(ROOT, "recordings", f"demo-{time.strftime('%Y%m%d-%H%M%S')}.mcap")
    png = os.path.join(args.out, "before_after.png")
    problem = output_problem(recording)
    if problem:
        raise ValueError(f"--recording: {problem}: give another path")

    up = recording_run = None
    try:
        with Cell(cfg) as cell:
            up = cell.launch(lambda: spawn_sculptbot("up", "--quiet", args.launch))
            print(f"demo: launched {args.launch} (robot {robot!r})", flush=True)
            cell.wait_for(["world", "arm", "fusion", *cell.cameras], timeout=600,
                          notice=waiting_notice("demo", robot, launched=True))
            recording_run = RunRecording(cell, cfg.to_args(), recording,
                                         warn=lambda text: print(f"demo: WARNING: {text}", flush=True))
            recording_run.start()
            time.sleep(1.0)  # the recorder's subscription reaches every publisher
            t0 = time.monotonic()
            cell.reset()
            cloud0, before = cell.observe()
            truth0 = cell.ground_truth(surface_points=4096).surface
            print(f"demo: round {before['cam0'].frame}: {len(before)} cameras -> {len(cloud0.points)}-point clay "
                  f"cloud, {surface_error_mm(cloud0.points, truth0):.2f} mm from the true surface", flush=True)
            result = cell.grasp(args.grasp)
            recording_run.check()
            if not result.ok:
                raise RuntimeError(f"the grasp failed: {result.error}")
            print(f"demo: grasp requested {np.round(result.requested, 4).tolist()}", flush=True)
            print(f"      executed        {np.round(result.executed, 4).tolist()} "
                  f"(measured on the simulated FR3) in {(result.timings_s or {}).get('total', 0.0):.1f} s",
                  flush=True)
            cloud1, after = cell.observe()
            truth1 = cell.ground_truth(surface_points=4096).surface
            print(f"demo: round {after['cam0'].frame}: clay cloud {surface_error_mm(cloud1.points, truth1):.2f} mm "
                  f"from the true surface; across the grasp line it went from "
                  f"{100 * neck_width(cloud0.points, result.executed):.1f} to "
                  f"{100 * neck_width(cloud1.points, result.executed):.1f} cm (d = {100 * result.executed[4]:.1f} cm)",
                  flush=True)
            changed = {c: _changed_fraction(before[c].depth_mm, after[c].depth_mm) for c in before}
            print(f"demo: pixels whose depth moved by more than {CHANGE_MM} mm: "
                  + ", ".join(f"{c} {100 * v:.1f}%" for c, v in changed.items()), flush=True)
            print(f"demo: observe-grasp-observe took {time.monotonic() - t0:.1f} s", flush=True)
            save_figure(before, after, (np.asarray(cloud0.points), np.asarray(cloud1.points)), png)
            time.sleep(1.5)  # let the recorder write the last messages
            recording_run.check()
    finally:
        if recording_run is not None:
            recording_run.stop()
        if up is not None:
            stop_process(up, timeout=60)
    print("demo: re-executing fusion against the recording (sculptbot replay --check fusion):", flush=True)
    rc = recording_run.replay_check("fusion")
    print(f"demo: PNG       {png}\ndemo: recording {', '.join(recording_run.written)}", flush=True)
    print(viewer_hint(recording, "demo"), flush=True)
    if recording_run.gap:
        print("demo: the run's record has a gap (the recorder was restarted): exit status 1", flush=True)
        rc = 1
    return rc


def viewer_hint(recording: str, who: str) -> str:
    """How to look at a viewable recording (`record --viewable`: Foxglove's channels beside the exact ones)."""
    return (f"{who}: see it in Foxglove (Open local file: the recording; Layouts -> Import: "
            f"services/viewer/layout.json) or Rerun (`rerun {recording}`); live: `sculptbot view --robot ROBOT`.\n"
            f"{who}: inspect it with `sculptbot recordings info|cat`, replay it with `sculptbot replay`")
