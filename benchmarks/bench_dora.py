"""The bus against a real peer: SculptBot's layer, raw zenoh-python and dora-rs, in the same run.

    python -m benchmarks.bench_dora      # prints a Markdown section (needs dora-rs and dora-rs-cli: make bench)

The three payloads of benchmarks/bench_bus.py (100 B, a 2048-point cloud, a 640x480 RGB-D frame), publisher to
subscriber between two processes on this host. SculptBot and raw zenoh: bench_bus's echo process and
measurements (the layer encodes, decodes and validates typed messages; raw puts and takes bytes). dora-rs:
two Python nodes in a dataflow run by `dora run` (benchmarks/dora/nodes.py), moving the same payload bytes
(dora's transport only: the nodes do not decode them, as raw zenoh's do not). Latency: ping-pong round trip
/ 2, p50 / p99. Throughput: back-to-back sends counted at the receiver, first send to last arrival, median of
3 rounds; dora drops inputs beyond a node's queue (it has no back-pressure), so its receiver's count is
reported beside the rate.
"""
from __future__ import annotations

import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
from importlib.metadata import version

from benchmarks.bench_bus import cases, codec_us, echo_bench, pct
from sculptbot.runtime.messages import Header, encode

HERE = os.path.dirname(os.path.abspath(__file__))
ROUNDS = 3


def zenoh_side() -> dict:
    """{label: {"raw"|"bus": (latencies ms, msg/s)}} with bench_bus's echo process, shared memory on."""
    out = {}
    with echo_bench(type("Args", (), {"no_shm": False})()) as bench:
        for label, msg, n_lat, n_tput in cases():
            raw = encode(msg.with_header(Header(bench.bus.instance, 1, time.time_ns())))
            out[label] = {layer: (bench.latency(layer, msg, raw, n_lat)[0],
                                  statistics.median(bench.throughput(layer, msg, raw, n_tput)[0] for _ in range(ROUNDS)))
                          for layer in ("raw", "bus")}
    return out


def dora_side() -> list[dict]:
    dora = shutil.which("dora", path=os.path.dirname(sys.executable)) or shutil.which("dora")
    if dora is None:
        raise SystemExit("dora-rs-cli is not installed (make bench installs it: pip install -e '.[bench]')")
    queue = max(n for *_, n in cases()) + 10   # every back-to-back message fits the receiver's queue
    with tempfile.TemporaryDirectory() as tmp:
        flow = os.path.join(tmp, "dataflow.yml")
        out = os.path.join(tmp, "results.json")
        with open(flow, "w") as f:
            f.write(textwrap.dedent(f"""\
                nodes:
                  - id: ping
                    path: {sys.executable}
                    args: {os.path.join(HERE, 'dora', 'nodes.py')} ping
                    inputs: {{pong: pong/pong, stats: pong/stats}}
                    outputs: [ping, tput, end]
                    env: {{BENCH_DORA_OUT: {out}, PYTHONPATH: {os.path.dirname(HERE)}}}
                  - id: pong
                    path: {sys.executable}
                    args: {os.path.join(HERE, 'dora', 'nodes.py')} pong
                    inputs:
                      ping: ping/ping
                      tput: {{source: ping/tput, queue_size: {queue}}}
                      end: ping/end
                    outputs: [pong, stats]
                """))
        run = subprocess.run([dora, "run", flow], cwd=tmp, capture_output=True, text=True, timeout=900)
        if run.returncode != 0 or not os.path.exists(out):
            raise RuntimeError(f"dora run failed ({run.returncode}): {(run.stdout + run.stderr)[-2000:]}")
        with open(out) as f:
            return json.load(f)


def main() -> None:
    t0 = time.monotonic()
    load0 = os.getloadavg()[0]
    zen = zenoh_side()
    dora = {r["label"]: r for r in dora_side()}
    rows, verdicts = [], []
    for label, msg, _, _ in cases():
        (raw_l, raw_r), (bus_l, bus_r) = zen[label]["raw"], zen[label]["bus"]
        d = dora[label]
        dora_r = statistics.median(r["count"] / r["seconds"] for r in d["rounds"])
        got = min(r["count"] for r in d["rounds"]), d["rounds"][0]["sent"]
        dl = d["latency_ms"]
        rows.append(f"| {label} | {d['size']:,} B | {pct(bus_l, 50):.3f} / {pct(bus_l, 99):.3f} "
                    f"| {pct(raw_l, 50):.3f} / {pct(raw_l, 99):.3f} | {pct(dl, 50):.3f} / {pct(dl, 99):.3f} "
                    f"| {bus_r:,.0f} | {raw_r:,.0f} | {dora_r:,.0f} ({got[0]:,} of {got[1]:,} arrived) "
                    f"| {bus_r / dora_r:.2f} | {bus_r / raw_r:.2f} | {pct(dl, 50) / pct(bus_l, 50):.2f} |")
        meets = bus_r >= dora_r and pct(bus_l, 50) <= pct(dl, 50)
        verdict = (f"{label}: {'meets' if meets else 'MISSES'} (throughput x{bus_r / dora_r:.2f} dora's, "
                   f"p50 latency x{pct(bus_l, 50) / pct(dl, 50):.2f} dora's)")
        if not meets:
            enc, dec = codec_us(msg, encode(msg))
            verdict += (f": its p50 latency is {1e3 * (pct(bus_l, 50) - pct(raw_l, 50)):,.0f} us above raw "
                        "zenoh's, which moves the same bytes undecoded, as dora does; of that the layer's own "
                        f"encode + decode take {enc:,.0f} + {dec:,.0f} us (measured here), the rest is not "
                        "measured separately (bench_bus, below, breaks the layer's CPU cost down)")
        verdicts.append(verdict)
    lines = ["## Bus against dora-rs", "",
             f"`python -m benchmarks bench_dora`, {time.monotonic() - t0:.0f} s, load average {load0:.1f} before, "
             f"{os.getloadavg()[0]:.1f} after, {os.cpu_count()} CPUs; eclipse-zenoh {version('eclipse-zenoh')} (shared "
             f"memory on), dora-rs {version('dora-rs')} (`dora run`, its shared memory for large messages). "
             "Layer: SculptBot typed messages (encode, decode, validate); raw zenoh and dora move the same bytes "
             "without decoding them.", "",
             "| payload | size | latency p50 / p99 ms, SculptBot | raw zenoh | dora | msg/s SculptBot | raw zenoh "
             "| dora | SculptBot / dora throughput | SculptBot / raw zenoh | dora / SculptBot p50 latency |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|", *rows, "",
             "Target (issue 15): at least dora's Python throughput and at most its latency on every payload. "
             + "; ".join(verdicts) + ".", ""]
    print("\n".join(lines))


if __name__ == "__main__":
    main()
