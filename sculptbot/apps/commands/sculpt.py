"""`sculptbot sculpt --target NAME`: the closed loop on a running cell (or one it launches).

Observe (a capture round fused into the clay cloud), plan (the planner service proposes grasps, the model
service scores them, one-step MPC), grasp; repeat until the planner says stop (the best predicted CD is no
better than the current one) or after --max-grasps. Each step logs the chosen action, the CD the model
predicted for it and the CD then observed. It ends with a PNG of target vs result and the CD curve, a JSON
log of the steps, and the MCAP recording of the run; then it re-executes fusion, model and planner against
that recording (`sculptbot replay --check`), which must reproduce their outputs byte for byte.

CDs printed here: chamfer_l2 in the paper's variant as reported by its code (pytorch3d: squared
nearest-neighbour distances, mean each way, summed) in the scaled frame (p - [0.6, 0, 0.24]) * 10. The
observed CD uses every point of both clouds; the predicted one is the model service's (at the planner's
scoring resolution).
"""
from __future__ import annotations

import json
import os
import sys
import time

import numpy as np

from sculptbot.runtime.session import add_bus_args, config_from_args
from sculptbot.apps.cell import spawn_sculptbot, stop_process, waiting_notice
from sculptbot.apps.run_recording import RunRecording
from sculptbot.apps.commands.record import out_folder, output_problem
from sculptbot.apps.arg_types import folder, grasp_budget, planning_seed
from sculptbot.apps.episode import add_episode_args, check_episode_args
from sculptbot.apps.progress import add_progress_arg, bar, wanted

from sculptbot.interfaces.chamfer import CD_NAME
from sculptbot.runtime.files import atomic_write

from sculptbot.apps import REPO_ROOT as ROOT  # noqa: E402
SERVICES = ["world", "arm", "fusion", "model", "planner", "cam0", "cam1", "cam2", "cam3"]


def register(sub) -> None:
    p = sub.add_parser("sculpt", help="observe, plan, grasp until the clay matches a target")
    p.add_argument("--target", required=True, help="a library target (X, T, square, line, cylinder, triangle, "
                                                   "cone, pyramid), a reachable one (reachable/X, ...), a "
                                                   ".npy/.ply/.pcd/.xyz/.pts file of points or a mesh "
                                                   "(.obj/.stl/.off/.gltf/.glb, or a .ply with faces), metres, "
                                                   "robot frame")
    p.add_argument("--launch", default=None, help="start the cell from this launch file first (e.g. launch/sim.yaml)")
    p.add_argument("--planner", default=None, help="switch the planner service to this planner first")
    p.add_argument("--planner-option", action="append", default=[], metavar="KEY=VALUE", dest="planner_option",
                   help="an option for --planner (repeatable, e.g. widths=300; `sculptbot planner list` shows each "
                        "planner's options and defaults)")
    add_progress_arg(p)
    p.add_argument("--max-grasps", type=grasp_budget, default=16, help="the grasp budget (1..1000; default 16)")
    p.add_argument("--seed", type=planning_seed, default=0,
                   help="planning seed, 0..2^32-1 (each step's candidates come from it)")
    add_episode_args(p)
    p.add_argument("--no-reset", action="store_true",
                   help="do not reset the simulated clay first: go on from it as it is (after an interrupted sculpt)")
    p.add_argument("--out", type=folder, default=os.path.join(ROOT, "out", "sculpt"), help="folder for the PNG and the log")
    p.add_argument("--recording", default=None, help="MCAP file (default recordings/sculpt-<target>-<time>.mcap)")
    p.add_argument("--no-check", action="store_true",
                   help="skip re-executing fusion, model and planner against the recording at the end")
    add_bus_args(p)
    p.set_defaults(func=cmd_sculpt)


def run_name(target: str) -> str:
    """The name of a run's PNG, log and recording: the target's. A file keeps its extension in it (L.obj and
    L.npy, or a user's X.npy and the library's X, write different files)."""
    return os.path.basename(target).replace(".", "-") if os.path.exists(target) else target.replace("/", "_")


def save_figure(target: np.ndarray, start: np.ndarray, result: np.ndarray, steps: list[dict], path: str,
                title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(2, 4, figsize=(18, 8))
    # One scale for the three clouds, in position and in colour (height), so that sizes and heights compare
    # by eye: the same limits on every top view and every side view, and the same colour for the same height.
    clouds = [("start", start), ("result", result), ("target", target)]
    every = np.concatenate([np.asarray(p, np.float64).reshape(-1, 3) for _, p in clouds]) * 100
    low, high = every.min(axis=0) - 0.5, every.max(axis=0) + 0.5
    for col, (name, pts) in enumerate(clouds):
        for row, (a, b, view) in enumerate([(0, 1, "top (x, y)"), (0, 2, "side (x, z)")]):
            ax = axes[row, col]
            if row == 0:   # seen from above: the highest points drawn last, so the colour is the top's height
                pts = pts[np.argsort(pts[:, 2], kind="stable")]
            dots = ax.scatter(pts[:, a] * 100, pts[:, b] * 100, s=1, c=pts[:, 2] * 100, cmap="viridis",
                              vmin=low[2], vmax=high[2])
            ax.set_xlim(low[a], high[a])
            ax.set_ylim(low[b], high[b])
            ax.set_aspect("equal")
            ax.set_title(f"{name}, {view}, cm", fontsize=9)
    fig.colorbar(dots, ax=axes[0, 2], label="height z, cm", shrink=0.8)
    ax = axes[0, 3]
    grasps = [s["step"] for s in steps]
    ax.plot([0] + [g + 1 for g in grasps if steps[g]["observed_cd_after"] is not None],
            [steps[0]["observed_cd"]] + [s["observed_cd_after"] for s in steps if s["observed_cd_after"] is not None],
            "o-", label="observed")
    pred = [(s["step"] + 1, s["predicted_cd"]) for s in steps if s["executed"] and s["predicted_cd"] is not None]
    if pred:
        ax.plot(*zip(*pred), "x--", label="predicted by the model")
    ax.set_xlabel("grasps")
    ax.set_ylabel("CD to target (dm^2)")
    ax.set_title(CD_NAME, fontsize=8)
    ax.legend(fontsize=8)
    _silhouettes(axes[1, 3], result, target)
    fig.suptitle(title)
    fig.tight_layout()
    # Whole or not at all: a full disk must not leave a cut PNG beside an older run's log.
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=80))
    plt.close(fig)


def _silhouettes(ax, result: np.ndarray, target: np.ndarray) -> None:
    """Top view of both footprints (sculptbot/interfaces/shape_metrics.py): where they agree and where they do not."""
    from sculptbot.interfaces.shape_metrics import HALF_WINDOW, STAGE_XY, shape_scores, silhouette
    r, t = silhouette(result), silhouette(target)
    img = np.zeros(r.shape + (3,))
    img[r & t] = (0.2, 0.6, 0.2)          # both: green
    img[r & ~t] = (0.85, 0.3, 0.2)        # clay where the target has none: red
    img[~r & t] = (0.6, 0.75, 0.95)       # target not reached: light blue
    ext = [(STAGE_XY[0] - HALF_WINDOW) * 100, (STAGE_XY[0] + HALF_WINDOW) * 100,
           (STAGE_XY[1] - HALF_WINDOW) * 100, (STAGE_XY[1] + HALF_WINDOW) * 100]
    ax.imshow(img.transpose(1, 0, 2), origin="lower", extent=ext)
    score = shape_scores(result, target)
    ax.set_title(f"top view: green both, red extra clay, blue missing\nIoU {score['iou']:.2f}, "
                 f"height error {score['height_error_mm']:.1f} mm", fontsize=9)


def write_json(path: str, doc: dict) -> None:
    def write(tmp: str) -> None:
        with open(tmp, "w") as fh:
            json.dump(doc, fh, indent=1)
    atomic_write(path, write)


def _planner_options(args) -> dict:
    """--planner and its --planner-option values, checked before a cell is launched or a recording started.
    A cell elsewhere may have planner plugins this machine lacks: then only a note, and its service decides."""
    from sculptbot.apps.commands.planner import parse_options
    from services.planner.planners import installed_planners, load_planner
    options = parse_options(args.planner_option, flag="sculpt: --planner-option")
    if options and not args.planner:
        raise ValueError("--planner-option needs --planner NAME (the options are that planner's)")
    if args.planner is None:
        return options
    if args.planner in installed_planners():
        load_planner(args.planner).resolve_options(options)   # a bad option: refused now, naming it
        return options
    known = ", ".join(sorted(installed_planners()))
    if args.launch:
        raise ValueError(f"--planner {args.planner!r}: no such planner (installed: {known})")
    print(f"sculpt: --planner {args.planner!r} is not installed here ({known}); the planner service will say "
          f"whether it has it", flush=True)
    return options


def _world_live(cell) -> bool:
    try:
        return "world" in {s for s, _ in cell.bus.live_services(timeout=0.5)}
    except Exception:   # the session itself is going: no one to ask
        return False


def _keep_interrupted(args, name: str, target, episode: dict, png: str, log_path: str, world_live: bool) -> None:
    """An episode that did not end by itself: its PNG and log as far as it went, and how to go on from the
    clay it left (a running cell keeps it; one that --launch started stops with this command; a cell that
    went away took it with it)."""
    steps = episode["steps"]
    grasps = f"{episode['grasps']} grasp{'s' if episode['grasps'] != 1 else ''}"
    under_way = episode.get("grasp_under_way")
    # The log first: it is written in a moment, the PNG takes seconds, in which a second Ctrl-C may come.
    write_json(log_path, {"target": args.target, "cd": CD_NAME, "patience": args.patience,
                          "keep_going": args.keep_going, "steps": steps, "stop": episode["stop"],
                          **({"error": episode["error"]} if episode.get("error") else {}),
                          **({"grasp_under_way": under_way} if under_way is not None else {}),
                          "failed_grasps": episode.get("failed_grasps", [])})
    picture = f"PNG {png}"
    try:
        save_figure(target, episode["start"], episode["result"], steps, png,
                    f"sculpt {name}: {episode['stop']} after {grasps}, CD {episode['initial_cd']:.4f} "
                    f"-> {episode['final_cd']:.4f}")
    except KeyboardInterrupt:   # a second Ctrl-C (or SIGTERM) while drawing: the stop goes on without the PNG
        _remove_stale(png)
        picture = "no PNG (interrupted again while drawing it)"
    why = f": {episode['error']}" if episode.get("error") else ""
    print(f"sculpt: {episode['stop']} after {grasps}{why} (CD {episode['initial_cd']:.4f} -> "
          f"{episode['final_cd']:.4f}); {picture}, log {log_path}", file=sys.stderr, flush=True)
    if under_way is not None:
        print(f"sculpt: the grasp {np.round(under_way, 4).tolist()} was under way: the clay may have been squeezed "
              "by it after the last observation (the result shown)", file=sys.stderr, flush=True)
    if not args.launch and world_live:
        print(f"sculpt: the cell keeps the clay as it is; `sculptbot sculpt --target {args.target} --no-reset` "
              "(with this command's other flags) goes on from it", file=sys.stderr, flush=True)


def _remove_stale(png: str) -> None:
    """An older run's PNG of the same name would stand beside this run's log as if it were this run's."""
    try:
        os.remove(png)
    except OSError:
        pass


def cmd_sculpt(args) -> int:
    from sculptbot.apps.cell import Cell
    from sculptbot.apps.episode import run_episode, stop_hint
    from sculptbot.interfaces.shape_metrics import shape_scores
    from services.planner.targets import load_target

    check_episode_args(args, "sculpt")
    target = np.asarray(load_target(args.target), dtype=np.float32)
    options = _planner_options(args)
    name = run_name(args.target)
    cfg = config_from_args(args)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    recording = args.recording or os.path.join(ROOT, "recordings", f"sculpt-{name}-{stamp}.mcap")
    os.makedirs(os.path.join(ROOT, "recordings"), exist_ok=True)
    problem = output_problem(recording)
    if problem:
        raise ValueError(f"--recording: {problem}: give another path")
    out_folder(args.out)
    up = None
    if args.launch:
        from sculptbot.runtime.launch import bus_config, load_launch
        cfg = bus_config(load_launch(args.launch), None)  # the robot and router of the cell it launches
        given = [f for f, v in (("--robot", args.robot if args.robot not in ("default", cfg.robot) else None),
                                ("--connect", args.connect if args.connect not in (None, cfg.connect) else None))
                 if v is not None]
        if given:
            raise ValueError(f"{' and '.join(given)} would not apply: --launch {args.launch} starts its cell on robot "
                             f"{cfg.robot!r}, router {', '.join(cfg.connect) or 'its own'}; leave them out, or leave "
                             "out --launch to sculpt on a running cell")
    png = os.path.join(args.out, f"sculpt-{name}.png")
    log_path = os.path.join(args.out, f"sculpt-{name}.json")
    recording_run = None
    try:
        with Cell(cfg) as cell:
            if args.launch:
                up = cell.launch(lambda: spawn_sculptbot("up", "--quiet", args.launch))
                print(f"sculpt: launched {args.launch} (robot {cfg.robot!r})", flush=True)
            cell.wait_for(SERVICES if args.launch else ["fusion", "planner", "model", "arm", *cell.cameras], timeout=900,
                          notice=waiting_notice("sculpt", cfg.robot, launched=bool(args.launch)))
            recording_run = RunRecording(cell, cfg.to_args(), recording,
                                         warn=lambda text: print(f"sculpt: WARNING: {text}", flush=True))
            recording_run.start()
            time.sleep(1.0)
            cell.points = args.points
            if args.planner:
                cell.use_planner(args.planner, options or None)
            if not args.no_reset:
                cell.reset()
            try:
                with bar(args.max_grasps, "sculpt", wanted(args), unit="grasp") as progress:
                    episode = run_episode(cell, target, args.max_grasps, args.seed,
                                          log=lambda line: (progress.write("sculpt: " + line), recording_run.check()),
                                          on_grasp=lambda *_: (progress.update(), recording_run.check()),
                                          patience=args.patience,
                                          keep_going=args.keep_going)
            except BaseException as exc:   # Ctrl-C, SIGTERM, a failure: keep what was done, say how to go on
                if getattr(exc, "episode_so_far", None) is not None:
                    try:
                        _keep_interrupted(args, name, target, exc.episode_so_far, png, log_path, _world_live(cell))
                    except BaseException as keeping:   # never in place of what stopped the episode
                        why = ("interrupted again" if isinstance(keeping, KeyboardInterrupt) else
                               f"{type(keeping).__name__}: {keeping}")
                        print(f"sculpt: WARNING: the episode so far could not be kept ({why})", file=sys.stderr,
                              flush=True)
                raise
            steps, grasps, final = episode["steps"], episode["grasps"], episode["final_cd"]
            before, after = shape_scores(episode["start"], target), shape_scores(episode["result"], target)
            print(f"sculpt: {grasps} grasps in {episode['seconds']:.0f} s ({episode['stop']}); CD to {name}: "
                  f"{episode['initial_cd']:.4f} -> {final:.4f} [{CD_NAME}]; silhouette IoU {before['iou']:.2f} -> "
                  f"{after['iou']:.2f}; height error {before['height_error_mm']:.1f} -> "
                  f"{after['height_error_mm']:.1f} mm", flush=True)
            hint = stop_hint(episode["stop"], args.keep_going)
            if hint:
                print(f"sculpt: {hint}", flush=True)
            for lost in cell.state_lost:   # said once mid-run, minutes ago: the line above may not be the run's clay
                print(f"sculpt: WARNING: during the run {lost}", flush=True)
            # The log before the PNG (seconds to draw): a Ctrl-C now still leaves the grasps made.
            write_json(log_path, {"target": args.target, "cd": CD_NAME, "patience": args.patience,
                                  "keep_going": args.keep_going, "steps": steps, "iou": after["iou"],
                                  "state_lost": cell.state_lost, "failed_grasps": episode.get("failed_grasps", []),
                                  "height_error_mm": after["height_error_mm"]})
            try:
                save_figure(target, episode["start"], episode["result"], steps, png,
                            f"sculpt {name}: {grasps} grasps, CD {episode['initial_cd']:.4f} -> {final:.4f}, "
                            f"IoU {before['iou']:.2f} -> {after['iou']:.2f}")
            except KeyboardInterrupt:
                _remove_stale(png)
                print(f"sculpt: interrupted while drawing the PNG: the log {log_path} holds the episode's "
                      f"{grasps} grasp{'s' if grasps != 1 else ''}", file=sys.stderr, flush=True)
                raise
            time.sleep(1.5)
    finally:
        if recording_run is not None:
            recording_run.stop()
        if up is not None:
            stop_process(up, timeout=60)
    print(f"sculpt: PNG       {png}\nsculpt: log       {log_path}\n"
          f"sculpt: recording {', '.join(recording_run.written) or 'NONE'}"
          + (f" ({len(recording_run.segments)} segments: the recorder was restarted)"
             if len(recording_run.segments) > 1 else ""), flush=True)
    missed = recording_run.missed()
    if missed:   # the record is not the run: what it lacks cannot be replayed, whatever the checks below say
        print(f"sculpt: WARNING: the recording misses {sum(m for m, _ in missed.values())} messages the services "
              "published while the recorder could not hear them (a router restart, a link down): "
              + ", ".join(f"{t} {m} of {n}" for t, (m, n) in missed.items()) + " (`sculptbot recordings info` "
              "lists the gaps)", flush=True)
    rc = 0
    if not args.no_check:
        print("sculpt: re-executing fusion, model and planner against the recording "
              "(sculptbot replay --check fusion model planner):", flush=True)
        rc = recording_run.replay_check("fusion", "model", "planner")
    if recording_run.gap:
        print("sculpt: the run's record has a gap (the recorder was restarted): exit status 1", flush=True)
        rc = 1
    from sculptbot.apps.commands.demo import viewer_hint
    print(viewer_hint(recording, "sculpt"), flush=True)
    return rc
