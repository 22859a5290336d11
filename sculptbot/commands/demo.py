"""`sculptbot demo`: the most complete pipeline that exists, on the simulated world.

It launches the simulated cell (launch/sim.yaml: router, world, arm, four cameras) and a recorder, captures
a round of frames, squeezes the clay with one grasp through the real franky client, captures again, and
writes a PNG of every camera before and after, plus the MCAP recording of the whole conversation.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np

from sculptbot.bus import BusConfig

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
DEMO_GRASP = [0.6, 0.0, 0.20, 30.0, 0.015]  # a full-depth squeeze across the middle, 30 degrees of yaw


def register(sub) -> None:
    p = sub.add_parser("demo", help="run the simulated cell end to end and leave a recording and a PNG")
    p.add_argument("--launch", default=os.path.join(ROOT, "launch", "sim.yaml"))
    p.add_argument("--out", default=os.path.join(ROOT, "out", "demo"), help="folder for the PNG")
    p.add_argument("--recording", default=None, help="MCAP file (default recordings/demo-<time>.mcap)")
    p.add_argument("--grasp", type=float, nargs=5, default=DEMO_GRASP, metavar=("X", "Y", "Z", "RZ", "D"))
    p.set_defaults(func=cmd_demo)


def _spawn(*args: str) -> subprocess.Popen:
    # Own process group: Ctrl-C reaches the demo, which then stops its children in order.
    return subprocess.Popen([sys.executable, "-m", "sculptbot", *args], start_new_session=True)


def _stop(proc: subprocess.Popen, timeout: float = 20.0) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


CHANGE_MM = 4  # well above the simulated sensor noise (about 1 mm at 0.5 m)


def _changed_fraction(before: np.ndarray, after: np.ndarray) -> float:
    valid = (before > 0) & (after > 0)
    return float(np.mean(np.abs(before.astype(np.int32) - after.astype(np.int32))[valid] > CHANGE_MM))


def save_before_after(before: dict, after: dict, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    cams = sorted(before)
    fig, axes = plt.subplots(4, len(cams), figsize=(4 * len(cams), 12))
    for j, cam in enumerate(cams):
        for i, (label, frames, kind) in enumerate([("before", before, "color"), ("after", after, "color"),
                                                   ("before", before, "depth"), ("after", after, "depth")]):
            ax = axes[i, j]
            f = frames[cam]
            if kind == "color":
                ax.imshow(f.color)
            else:
                d = f.depth_mm.astype(float)
                d[d == 0] = np.nan
                ax.imshow(d, cmap="viridis")
            ax.set_title(f"{cam} {kind} {label} (frame {f.frame})", fontsize=9)
            ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def cmd_demo(args) -> int:
    import yaml
    from sculptbot.cell import Cell

    with open(args.launch) as fh:
        robot = yaml.safe_load(fh).get("robot", "default")
    os.makedirs(args.out, exist_ok=True)
    os.makedirs(os.path.join(ROOT, "recordings"), exist_ok=True)
    recording = args.recording or os.path.join(ROOT, "recordings", f"demo-{time.strftime('%Y%m%d-%H%M%S')}.mcap")
    cfg = BusConfig(robot=robot)

    print(f"demo: launching {args.launch} (robot {robot!r})", flush=True)
    up = _spawn("up", args.launch)
    recorder = None
    try:
        with Cell(cfg) as cell:
            cell.wait_for(["world", "arm", *cell.cameras], timeout=300)
            recorder = _spawn("record", "-o", recording, *cfg.to_args())
            cell.wait_for(["recorder"], timeout=60)
            time.sleep(1.0)  # the recorder's subscription reaches every publisher
            t0 = time.monotonic()
            before = cell.capture()
            print(f"demo: captured round {before['cam0'].frame} from {len(before)} cameras", flush=True)
            result = cell.grasp(args.grasp)
            print(f"demo: grasp requested {np.round(result.requested, 4).tolist()}", flush=True)
            print(f"      executed        {np.round(result.executed, 4).tolist()} in "
                  f"{sum((result.timings_s or {}).values()):.1f} s", flush=True)
            after = cell.capture()
            changed = {c: _changed_fraction(before[c].depth_mm, after[c].depth_mm) for c in before}
            png = os.path.join(args.out, "before_after.png")
            save_before_after(before, after, png)
            print(f"demo: pixels whose depth moved by more than {CHANGE_MM} mm: "
                  + ", ".join(f"{c} {100 * v:.1f}%" for c, v in changed.items()), flush=True)
            print(f"demo: one observe-grasp-observe cycle took {time.monotonic() - t0:.1f} s", flush=True)
            time.sleep(1.5)  # let the recorder flush the last frames
    finally:
        if recorder is not None:
            _stop(recorder)
        _stop(up, timeout=30)
    subprocess.run([sys.executable, "-m", "sculptbot", "recordings", "info", recording], check=False)
    print(f"\ndemo: PNG       {png}\ndemo: recording {recording}", flush=True)
    print("demo: inspect it with `sculptbot recordings info|cat`, replay it with `sculptbot replay`.")
    return 0
