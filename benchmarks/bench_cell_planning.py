"""Planning time in the running simulated cell: the model service on one thread against two.

    python -m benchmarks.bench_cell_planning

launch/sim.yaml gives the model service `threads: 2`: while the planner searches, the world, the arm and
the cameras wait for its reply, so the model may take both cores. bench_model times the step in harnesses
in one process; this times it where it runs, over the bus in the cell of `make demo` (fast clay, so that
the cell starts sooner; planning does not depend on it), processes and all. For each setting (the
baseline, `threads: 1`, first): `sculptbot up` on a copy of launch/sim.yaml with the model's `threads`
set, one fused observation of the start cylinder, one untimed plan (warm-up), then `ROUNDS` `planner/plan` queries of cem-rim toward
the line (the demo's target) from it, each timed from request to reply; the cell is stopped before the
next setting. Prints a Markdown section: the median and range per setting and the ratio.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np
import yaml

from benchmarks import free_port

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ROUNDS = 4
TARGET_CEM = 3.0    # issue 11: a cem step <= 3 s on 2 cores
SERVICES = ["world", "arm", "fusion", "model", "planner", "cam0", "cam1", "cam2", "cam3"]


def launch_file(folder: str, port: int, threads: int) -> str:
    with open(os.path.join(ROOT, "launch", "sim.yaml")) as fh:
        launch = yaml.safe_load(fh)
    launch["robot"] = f"benchcell{port}"
    launch["router"]["listen"] = [f"tcp/127.0.0.1:{port}"]
    robot_host = f"127.0.{port % 250 + 1}.2"
    for entry in launch["services"]:
        if entry["kind"] == "world":
            entry["config"].update(robot_host=robot_host, fidelity="fast")
        if entry["kind"] == "arm":
            entry["config"]["host"] = robot_host
        if entry["kind"] == "model":
            entry["config"]["threads"] = threads
    path = os.path.join(folder, f"sim-{threads}.yaml")
    with open(path, "w") as fh:
        yaml.safe_dump(launch, fh)
    return path


def plan_times(threads: int, port: int, folder: str) -> list[float]:
    from sculptbot.apps.cell import Cell
    from sculptbot.runtime.bus import BusConfig
    from services.planner.targets import load_target
    up = subprocess.Popen([sys.executable, "-m", "sculptbot", "up", launch_file(folder, port, threads)],
                          cwd=ROOT, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        with Cell(BusConfig(robot=f"benchcell{port}", connect=[f"tcp/127.0.0.1:{port}"])) as cell:
            cell.wait_for(SERVICES, timeout=300)
            cell.use_planner("cem-rim")
            state = cell.observe()[0].points
            target = load_target("line")
            cell.plan(state, target, step=0, seed=ROUNDS)      # warm-up: compiled relaxation, first allocations
            seconds = []
            for k in range(ROUNDS):
                t = time.perf_counter()
                cell.plan(state, target, step=0, seed=k)
                seconds.append(time.perf_counter() - t)
            return seconds
    finally:
        os.killpg(up.pid, signal.SIGINT)
        try:
            up.wait(60)
        except subprocess.TimeoutExpired:
            os.killpg(up.pid, signal.SIGKILL)
            up.wait()


def main() -> None:
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as folder:
        runs = {n: plan_times(n, free_port(), folder) for n in (1, 2)}
    med = {n: float(np.median(s)) for n, s in runs.items()}
    rows = [f"| `threads: {n}`{' (baseline)' if n == 1 else ' (launch/sim.yaml)'} | {med[n]:.2f} s | "
            f"{min(s):.2f}-{max(s):.2f} s | x{med[1] / med[n]:.2f} | {TARGET_CEM} s: "
            f"{'meets' if med[n] <= TARGET_CEM else 'MISSES'} |" for n, s in runs.items()]
    print("\n".join([
        "## Planning in the running simulated cell (`planner/plan` over the bus)", "",
        f"launch/sim.yaml's cell (fast clay), the model `dynamics_rim_w128.pt`, cem-rim toward the line from one "
        f"fused observation of the start cylinder, {ROUNDS} plan queries per setting, each timed request to "
        f"reply; the cell restarted between settings. Load average (1 min) {load0:.1f} before, "
        f"{os.getloadavg()[0]:.1f} after, {os.cpu_count()} CPUs. `python -m benchmarks.bench_cell_planning`.", "",
        "| model service | median | range | speed-up | target |", "|---|---|---|---|---|", *rows, ""]))


if __name__ == "__main__":
    main()
