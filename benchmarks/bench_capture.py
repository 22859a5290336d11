"""A whole capture round across two hosts: trigger, then the cameras' frames, then the fused cloud.

    python -m benchmarks.bench_capture       # prints a Markdown section; needs root (network namespaces)

Two Linux network namespaces joined by a veth pair (as tests/test_multihost.py), zenoh shared memory off: host
a runs the router, the simulated world (fast clay, no robot) and N sim cameras; host b runs fusion and the
client, so every frame crosses the link. The client publishes a Tick on camera/trigger and waits for the
fused cloud of that round: the round's latency, p50 / p99 over ROUNDS rounds after WARMUP, for N = 4 and 8
(cameras 4-7 look from cam0-3's poses, with their own noise). The world renders the frames one after another
on this 2-core machine, which is most of a round; the breakdown column says how much.
"""
from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NS_A, NS_B = f"cbA{os.getpid()}", f"cbB{os.getpid()}"
VETH_A, VETH_B = f"cbva{os.getpid()}", f"cbvb{os.getpid()}"
ADDR_A, ADDR_B = "10.232.0.1", "10.232.0.2"
ROUTER = f"tcp/{ADDR_A}:7447"
WARMUP, ROUNDS = 3, 20

CLIENT = """
import json, sys, threading, time
from sculptbot.runtime.bus import Bus, BusConfig
from sculptbot.interfaces import PointCloud, Tick
robot, router, listen, warmup, rounds, cams = sys.argv[1], sys.argv[2], sys.argv[3], *map(int, sys.argv[4:7])
got, ev = {}, threading.Event()
def on_cloud(c):
    r = next(iter(c.source_frames.values()), None) if c.source_frames else None
    got[r] = (time.perf_counter(), c.status, len(c.source_frames))
    ev.set()
with Bus(BusConfig(robot=robot, connect=[router], listen=[listen], shared_memory=False)) as bus:
    bus.subscribe("fusion/clay_cloud", on_cloud, PointCloud)
    trig = bus.publisher("camera/trigger", Tick)
    deadline = time.monotonic() + 180
    wanted = {f"cam{i}" for i in range(cams)} | {"fusion", "world"}
    while not wanted <= {s for s, _ in bus.live_services()}:
        if time.monotonic() > deadline:
            raise SystemExit(f"services did not come up: {bus.live_services()}")
        time.sleep(0.5)
    time.sleep(2.0)
    out, r, warm = [], 0, 0
    while len(out) < rounds:
        r += 1
        ev.clear()
        t = time.perf_counter()
        trig.put(Tick(count=r, value=0.0))
        while r not in got:
            if not ev.wait(30):
                break
            ev.clear()
        if r not in got or got[r][1] != "ok" or got[r][2] != cams:
            if warm < warmup or r > 10 * (warmup + rounds):   # the world may still be starting up
                continue
            raise SystemExit(f"round {r}: {got.get(r, 'no cloud within 30 s')}")
        done, status, n = got[r]
        if warm < warmup:
            warm += 1
            continue
        out.append({"ms": (done - t) * 1e3, "status": status, "cameras": n})
    print(json.dumps(out), flush=True)
"""


def ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True, timeout=30)


def namespaces() -> None:
    ip("netns", "add", NS_A)
    ip("netns", "add", NS_B)
    ip("link", "add", VETH_A, "type", "veth", "peer", "name", VETH_B)
    ip("link", "set", VETH_A, "netns", NS_A)
    ip("link", "set", VETH_B, "netns", NS_B)
    for ns, dev, addr in ((NS_A, VETH_A, ADDR_A), (NS_B, VETH_B, ADDR_B)):
        ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
        ip("-n", ns, "link", "set", dev, "up")
        ip("-n", ns, "link", "set", "lo", "up")


def remove_namespaces() -> None:
    for ns in (NS_A, NS_B):
        pids = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True).stdout.split()
        for pid in pids:
            try:
                os.kill(int(pid), signal.SIGKILL)
            except ProcessLookupError:
                pass
        subprocess.run(["ip", "netns", "del", ns], capture_output=True)
    subprocess.run(["ip", "link", "del", VETH_A], capture_output=True)


def launch_file(robot: str, cams: int) -> str:
    from sculptbot.interfaces.cell import default_camera
    from services.fusion import DEFAULT_CALIBRATION, calibrate
    poses = calibrate.load(DEFAULT_CALIBRATION)
    lines = [f"robot: {robot}", f"router: {{listen: [{ROUTER}], machine: a}}", "bus: {no_shm: true}",
             "machines:", f"  a: {{listen: [tcp/{ADDR_A}:0]}}", f"  b: {{connect: [{ROUTER}], listen: [tcp/{ADDR_B}:0]}}",
             "services:", "  - {name: world, kind: world, machine: a, config: {fidelity: fast, simulate_robot: false}}"]
    fusion_poses = {}
    for i in range(cams):
        base = f"cam{i % 4}"
        pose = default_camera(base).pose_world_camera.tolist()
        lines.append(f"  - {{name: cam{i}, kind: camera, backend: sim, machine: a, config: {{name: cam{i}, "
                     f"trigger: true, seed: {i}, pose_world_camera: {pose}}}}}")
        fusion_poses[f"cam{i}"] = poses[base].tolist()
    lines.append(f"  - {{name: fusion, kind: fusion, machine: b, config: {{cameras: {list(fusion_poses)}, "
                 f"poses: {fusion_poses}, round_timeout_s: 20.0}}}}")
    return "\n".join(lines) + "\n"


def measure(cams: int, tmp: str) -> list[dict]:
    robot = f"cap{cams}"
    path = os.path.join(tmp, f"capture-{cams}.yaml")
    with open(path, "w") as f:
        f.write(launch_file(robot, cams))
    logs = [open(os.path.join(tmp, f"up-{m}-{cams}.log"), "w+") for m in "ab"]
    ups = [subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m", "sculptbot", "up", path, "--machine", m,
                             "--quiet"], cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
           for ns, m, log in ((NS_A, "a", logs[0]), (NS_B, "b", logs[1]))]
    try:
        run = subprocess.run(["ip", "netns", "exec", NS_B, sys.executable, "-c", CLIENT, robot, ROUTER,
                              f"tcp/{ADDR_B}:0", str(WARMUP), str(ROUNDS), str(cams)], cwd=ROOT,
                             capture_output=True, text=True, timeout=600)
        if run.returncode != 0:
            logs[0].seek(0)
            raise RuntimeError(f"{cams} cameras: {run.stdout[-1000:]}{run.stderr[-2000:]}\n{logs[0].read()[-2000:]}")
        import json
        return json.loads(run.stdout.strip().splitlines()[-1])
    finally:
        for up in ups:
            up.send_signal(signal.SIGTERM)
        for up in ups:
            try:
                up.wait(60)
            except subprocess.TimeoutExpired:
                up.kill()
        for log in logs:
            log.close()


def render_ms() -> float:
    """One sim render of a 640x480 frame in this process (the world's share of a round, per camera)."""
    from benchmarks import best_time
    from services.world import render, scene
    from services.world.clay import ClaySim
    sim = ClaySim("fast", threads=1)
    state = scene.SceneState(particles=sim.particles(), particle_radius=sim.cfg.spacing / 2)
    cam = scene.default_cameras()[0]
    render.render(state, cam, seed=0)
    return best_time(lambda: render.render(state, cam, seed=1), 5) * 1e3


def main() -> None:
    if os.geteuid() != 0:
        print("## Capture round across two hosts\n\nSkipped: network namespaces need root.\n")
        return
    t0, load0 = time.monotonic(), os.getloadavg()[0]
    rows = []
    namespaces()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for cams in (4, 8):
                res = measure(cams, tmp)
                ms = [r["ms"] for r in res]
                ok = sum(1 for r in res if r["status"] == "ok" and r["cameras"] == cams)
                rows.append((cams, np.percentile(ms, 50), np.percentile(ms, 99), ok, len(res)))
    finally:
        remove_namespaces()
    with contextlib.redirect_stdout(sys.stderr):   # Taichi's banner is not part of the section
        per_render = render_ms()
    base = rows[0][1]
    lines = ["## Capture round across two hosts (trigger -> frames -> fused cloud)", "",
             f"`python -m benchmarks bench_capture`, {time.monotonic() - t0:.0f} s, load average {load0:.1f} before, "
             f"{os.getloadavg()[0]:.1f} after, {os.cpu_count()} CPUs. Two network namespaces over a veth pair, "
             "shared memory off; cameras and the world on one side, fusion and the triggering client on the "
             f"other: every 1.5 MB frame crosses the link. {ROUNDS} rounds after {WARMUP} warm-up ones.", "",
             "| cameras | round p50 ms | round p99 ms | x the 4-camera p50 | complete rounds | "
             "of which rendering (cameras x one render) |", "|---:|---:|---:|---:|---:|---:|"]
    for cams, p50, p99, ok, n in rows:
        lines.append(f"| {cams} | {p50:.0f} | {p99:.0f} | x{p50 / base:.2f} | {ok} of {n} | "
                     f"{cams * per_render:.0f} ms ({cams * per_render / p50:.0%}) |")
    lines += ["", f"One render of a 640x480 frame: {per_render:.0f} ms here (best of 5); the world renders the "
              "cameras of a round one after another, so a round grows with the cameras by about that much each, "
              "plus their frames' transfer and fusion.", ""]
    print("\n".join(lines))


if __name__ == "__main__":
    main()
