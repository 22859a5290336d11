"""Clay simulator benchmark: seconds per grasp, start-up with a cold and a warm kernel cache, realism numbers.

    nice python -m benchmarks.bench_clay [--grasps N]

Prints a Markdown section. The machine is shared and noisy, so every speed is also given as a ratio
against a baseline measured in the same run, grasp by grasp interleaved: the parallel-atomics
particle-to-grid variant (docs/NOTES.md §3's alternative to the serialised loop) at the default fidelity.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TARGETS = {"default": 3.0, "fast": 1.5}  # seconds per grasp on the 2-core machine (the targets)
LOW = np.array([0.55, -0.035, 0.19, -90.0, 0.005])
HIGH = np.array([0.63, 0.035, 0.25, 90.0, 0.05])

START_CHILD = """
import json, sys, time
t0 = time.perf_counter()
from services.world.clay import ClaySim
out = {}
for fid in ("fast", "default"):
    t = time.perf_counter()
    sim = ClaySim(fid, cache_dir=sys.argv[1])
    sim.squeeze(0.6, 0.0, 0.23, 0.0, 0.02)
    t1 = time.perf_counter()
    sim.squeeze(0.6, 0.0, 0.23, 90.0, 0.02)
    out[fid] = {"first_grasp_s": t1 - t, "second_grasp_s": time.perf_counter() - t1}
out["process_s"] = time.perf_counter() - t0
print("RESULT " + json.dumps(out))
"""


def start_times(cache_dir: str) -> dict:
    """A fresh process: make each sim and run two grasps, with the given Taichi offline cache folder."""
    r = subprocess.run([sys.executable, "-c", START_CHILD, cache_dir], cwd=ROOT, capture_output=True,
                       text=True, timeout=900)
    if r.returncode != 0:
        raise RuntimeError(r.stderr[-2000:])
    return json.loads([ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")][0][7:])


def digest(sim) -> str:
    st = sim.get_state()
    return hashlib.sha256(b"".join(st[k].tobytes() for k in sorted(st))).hexdigest()[:12]


def grasp_times(actions: np.ndarray) -> dict:
    """Interleaved per-grasp wall times and realism numbers for each variant, all from the start shape."""
    from services.world.clay import ClaySim, neck_extent, neck_width

    sims = {"default": ClaySim("default"), "fast": ClaySim("fast"), "default/atomic": ClaySim("default", p2g="atomic")}
    for s in sims.values():  # compile outside the timed loop
        s.squeeze(0.6, 0.0, 0.23, 0.0, 0.02)
        s.reset()
    res = {k: {"s": [], "vol": [], "neck_err": []} for k in sims}
    v0 = {k: s.volume() for k, s in sims.items()}
    for a in actions:
        for k, s in sims.items():
            sp, half = s.cfg.spacing, a[4] / 2
            before = neck_width(s.particles(), *a[:4], sp)
            closed = {}
            t = time.perf_counter()
            s.squeeze(*a, on_closed=lambda p: closed.setdefault("p", p))
            res[k]["s"].append(time.perf_counter() - t)
            res[k]["vol"].append(s.volume() / v0[k] - 1)
            reach = half + 0.005  # between the closed fingers (half a finger thickness), not behind them
            lo, hi = neck_extent(closed["p"], *a[:4], sp, reach)
            if before > 2 * half + 0.005 and lo <= -half + sp and hi >= half - sp:
                # squeezed: clay wider than d before, touching both faces when the fingers reached d
                res[k]["neck_err"].append(neck_width(s.particles(), *a[:4], sp, reach) - a[4])
    # reproducibility: the same grasp from the same state, twice per variant
    for k, s in sims.items():
        st = s.get_state()
        hashes = []
        for _ in range(2):
            s.set_state(st)
            s.squeeze(*actions[0])
            hashes.append(digest(s))
        res[k]["repeatable"] = hashes[0] == hashes[1]
        res[k]["particles"] = s.n
    return res


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grasps", type=int, default=4, help="random grasps per variant (seeded)")
    args = ap.parse_args(argv)
    actions = np.random.default_rng(2024).uniform(LOW, HIGH, size=(args.grasps, 5))

    with tempfile.TemporaryDirectory() as tmp:
        cold = start_times(tmp)
        warm = start_times(tmp)
    load0 = os.getloadavg()[0]
    res = grasp_times(actions)
    load1 = os.getloadavg()[0]
    med = {k: statistics.median(v["s"]) for k, v in res.items()}
    base = med["default/atomic"]

    print("## Clay simulation (services/world/clay.py)\n")
    print(f"{args.grasps} seeded random grasps from the start shape (paper ranges), interleaved; threads = Taichi "
          f"default (all cores); baseline = parallel-atomics P2G at the default fidelity, same run. "
          f"Machine load (1-min average) {load0:.1f} before, {load1:.1f} after, on {os.cpu_count()} CPUs.\n")
    print("| variant | particles | s/grasp (median) | target | vs baseline | max abs volume drift | "
          "neck error (mean abs / max abs, n) | same result twice |")
    print("|---|---|---|---|---|---|---|---|")
    for k, v in res.items():
        tgt = TARGETS.get(k)
        ne = v["neck_err"]
        neck = f"{1e3 * np.mean(np.abs(ne)):.1f} / {1e3 * np.max(np.abs(ne)):.1f} mm ({len(ne)})" if ne else "-"
        print(f"| {k} | {v['particles']} | {med[k]:.2f} | {f'<= {tgt}' if tgt else '-'} | {med[k] / base:.2f}x | "
              f"{100 * max(abs(x) for x in v['vol']):.2f} % | {neck} | {'yes' if v['repeatable'] else 'NO'} |")
    print("\nStart-up in a fresh process (Taichi import + sim + first grasp, per fidelity; the second grasp is the "
          "steady-state reference):\n")
    print("| kernel cache | fast: first grasp s | fast: second grasp s | default: first grasp s | "
          "default: second grasp s | whole process s |")
    print("|---|---|---|---|---|---|")
    for name, r in (("cold (empty temp folder)", cold), ("warm (same folder again)", warm)):
        print(f"| {name} | {r['fast']['first_grasp_s']:.1f} | {r['fast']['second_grasp_s']:.2f} | "
              f"{r['default']['first_grasp_s']:.1f} | {r['default']['second_grasp_s']:.2f} | {r['process_s']:.1f} |")
    print(f"\nCold/warm first-grasp ratio: fast {cold['fast']['first_grasp_s'] / warm['fast']['first_grasp_s']:.1f}x, "
          f"default {cold['default']['first_grasp_s'] / warm['default']['first_grasp_s']:.1f}x.")


if __name__ == "__main__":
    main()
