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

Where the layer's latency goes, measured in the same run: "raw zenoh, copying" is raw zenoh doing in Python
what dora's nodes do (take each payload out as bytes, send bytes); bench_bus's timed hop times each step of the
layer's echo (take out, decode, stamp, encode, put); and the largest payload is also published through zenoh's
shared-memory buffers, the one alternative zenoh-python offers to Publisher.put's copies.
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

import zenoh
import zenoh.shm

from benchmarks.bench_bus import BLOCK, HOP_STEPS, cases, echo_bench, pct
from sculptbot.runtime.messages import Header, _encode, encode, encode_into

HERE = os.path.dirname(os.path.abspath(__file__))
ROUNDS = 3
COPYING_STEPS = (HOP_STEPS[0], HOP_STEPS[-1])   # the take-out and the put: "copying" does them too


def zenoh_side() -> tuple[dict, str, dict]:
    """({label: {"raw"|"bus": (latencies ms, msg/s), "copy": latencies ms, "steps": {step: us}}}, the largest
    payload's label and its publishing costs) with bench_bus's echo process, shared memory on."""
    out = {}
    with echo_bench(type("Args", (), {"no_shm": False})()) as bench:
        for label, msg, n_lat, n_tput in cases():
            raw = encode(msg.with_header(Header(bench.bus.instance, 1, time.time_ns())))
            # the latencies back to back, so that their differences are not those of a machine's load over time
            latency = {layer: bench.latency(layer, msg, raw, n_lat)[0] for layer in ("raw", "copy", "bus")}
            steps = bench.hop_steps(msg, raw, n_lat)
            out[label] = {layer: (latency[layer], statistics.median(bench.throughput(layer, msg, raw, n_tput)[0]
                                                                    for _ in range(ROUNDS))) for layer in ("raw", "bus")}
            out[label].update(copy=latency["copy"], steps=steps)
        label, msg, _, _ = cases()[-1]
        publishing = publish_costs(bench.bus.session, bench.bus.key("bench/raw/tput"), msg)
    return out, label, publishing


def publish_costs(session: zenoh.Session, key: str, msg, n: int = 60) -> dict[str, float]:
    """Median us to publish `msg` to the echo process: as Publisher.put does (encode into a reused buffer, put
    it, zenoh copies it), and through a buffer from zenoh's shared-memory provider, put without a copy. The
    provider's buffer takes bytes or a bytearray but no memoryview or numpy array, so the arrays must be copied
    into one of those first. The two alternate, one frame in flight at a time."""
    pub = session.declare_publisher(key, congestion_control=BLOCK)
    provider = zenoh.shm.ShmProvider.default_backend(16 << 20)
    buffer = [None]

    def layer():
        buffer[0] = encode_into(msg, buffer[0])
        pub.put(buffer[0])

    def shared_memory():
        pieces = _encode(msg)  # the header and field bytes, and memoryviews of the arrays (encode_into's input)
        shm = provider.alloc(sum(len(p) for p in pieces), policy=zenoh.shm.GarbageCollect())
        pos = 0
        for piece in pieces:
            shm[pos:pos + len(piece)] = piece if type(piece) is bytes else bytes(piece)
            pos += len(piece)
        pub.put(shm)

    ways = {"encode into a buffer, put (the layer)": layer, "into zenoh shared memory, put": shared_memory}
    times = {name: [] for name in ways}
    for _ in range(n):
        for name, fn in ways.items():
            t = time.perf_counter_ns()
            fn()
            times[name].append(time.perf_counter_ns() - t)
            time.sleep(0.002)  # one frame in flight, as in the latency runs
    pub.undeclare()
    return {name: statistics.median(t) / 1e3 for name, t in times.items()}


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
            text = run.stdout + run.stderr   # a panic's message comes before its long backtrace: show both ends
            why = [line for line in text.splitlines() if "panicked" in line or "Error" in line][:8]
            raise RuntimeError(f"dora run failed ({run.returncode}): " + "\n".join(why) + "\n...\n" + text[-1000:])
        with open(out) as f:
            return json.load(f)


def main() -> None:
    t0 = time.monotonic()
    load0 = os.getloadavg()[0]
    zen, largest, publishing = zenoh_side()
    dora = {r["label"]: r for r in dora_side()}
    rows, verdicts = [], []
    for label, msg, _, _ in cases():
        (raw_l, raw_r), (bus_l, bus_r), copy_l = zen[label]["raw"], zen[label]["bus"], zen[label]["copy"]
        d = dora[label]
        dora_r = statistics.median(r["count"] / r["seconds"] for r in d["rounds"])
        got = min(r["count"] for r in d["rounds"]), d["rounds"][0]["sent"]
        dl = d["latency_ms"]
        rows.append(f"| {label} | {d['size']:,} B | {pct(bus_l, 50):.3f} / {pct(bus_l, 99):.3f} "
                    f"| {pct(raw_l, 50):.3f} / {pct(raw_l, 99):.3f} | {pct(copy_l, 50):.3f} / {pct(copy_l, 99):.3f} "
                    f"| {pct(dl, 50):.3f} / {pct(dl, 99):.3f} "
                    f"| {bus_r:,.0f} | {raw_r:,.0f} | {dora_r:,.0f} ({got[0]:,} of {got[1]:,} arrived) "
                    f"| {bus_r / dora_r:.2f} | {bus_r / raw_r:.2f} | {pct(dl, 50) / pct(bus_l, 50):.2f} |")
        meets = bus_r >= dora_r and pct(bus_l, 50) <= pct(dl, 50)
        verdict = (f"{label}: {'meets' if meets else 'MISSES'} (throughput x{bus_r / dora_r:.2f} dora's, "
                   f"p50 latency x{pct(bus_l, 50) / pct(dl, 50):.2f} dora's)")
        if not meets:
            steps = zen[label]["steps"]
            extra = sum(us for name, us in steps.items() if name not in COPYING_STEPS)
            verdict += (f": its p50 latency is {1e3 * (pct(bus_l, 50) - pct(copy_l, 50)):,.0f} us above raw "
                        "zenoh's moving the same bytes with dora's copies; one hop of the layer, timed step by "
                        "step inside the echo process (median us): " + ", ".join(
                            f"{name} {us:,.0f}" for name, us in steps.items())
                        + f"; of these, the steps raw zenoh's copying does not do take {extra:,.0f}")
        verdicts.append(verdict)
    lines = ["## Bus against dora-rs", "",
             f"`python -m benchmarks bench_dora`, {time.monotonic() - t0:.0f} s, load average {load0:.1f} before, "
             f"{os.getloadavg()[0]:.1f} after, {os.cpu_count()} CPUs; eclipse-zenoh {version('eclipse-zenoh')} (shared "
             f"memory on), dora-rs {version('dora-rs')} (`dora run`, its shared memory for large messages). "
             "Layer: SculptBot typed messages (encode, decode, validate); raw zenoh and dora move the same bytes "
             "without decoding them.", "",
             "Raw zenoh, copying: raw zenoh plus what dora's nodes do in Python (take the payload out as bytes "
             "on each arrival, send bytes).", "",
             "| payload | size | latency p50 / p99 ms, SculptBot | raw zenoh | raw zenoh, copying | dora "
             "| msg/s SculptBot | raw zenoh | dora | SculptBot / dora throughput | SculptBot / raw zenoh "
             "| dora / SculptBot p50 latency |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|", *rows, "",
             "Target (issue 15): at least dora's Python throughput and at most its latency on every payload. "
             + "; ".join(verdicts) + ".", "", *publishing_lines(largest, publishing, zen[largest], pct(dora[largest]["latency_ms"], 50)), ""]
    print("\n".join(lines))


def publishing_lines(label: str, pub: dict, zen: dict, dora_p50_ms: float) -> list[str]:
    """Why the largest payload stays above dora's latency, and the shared-memory alternative, measured here."""
    raw_p50, copy_p50, bus_p50 = pct(zen["raw"][0], 50), pct(zen["copy"], 50), pct(zen["bus"][0], 50)
    (layer_name, layer_us), (shm_name, shm_us) = pub.items()
    saving = layer_us - shm_us
    if saving <= 0:
        verdict = "is no faster here: not adopted"
    elif bus_p50 - saving / 1e3 > dora_p50_ms:
        verdict = (f"would save about {saving:,.0f} us per hop, leaving the layer at about "
                   f"{bus_p50 - saving / 1e3:.2f} ms against dora's {dora_p50_ms:.2f}: not adopted, as it does not "
                   "close the gap and works only between processes on one host")
    else:
        verdict = (f"would save about {saving:,.0f} us per hop, which would bring the layer to about "
                   f"{bus_p50 - saving / 1e3:.2f} ms against dora's {dora_p50_ms:.2f}: worth adopting for "
                   "same-host links")
    return [f"The {label}: raw zenoh copying the payload out and back in, as dora's nodes do, takes "
            f"{copy_p50:.3f} ms p50 ({1e3 * (copy_p50 - raw_p50):,.0f} us above raw zenoh, against dora's "
            f"{dora_p50_ms:.3f} ms): zenoh-python hands a received payload over only by copy (`ZBytes` and `ZShm` "
            "have no buffer interface in this version), as dora's `to_numpy().tobytes()` does, while raw zenoh's "
            "echo re-puts the received payload untouched. The layer then decodes, stamps and re-encodes the "
            f"message (the steps above). Publishing the frame by {layer_name}: {layer_us:,.0f} us; by writing it "
            f"{shm_name}: {shm_us:,.0f} us (zenoh's shared-memory buffer takes bytes or a bytearray, not a "
            f"memoryview or numpy array, so the arrays are copied to bytes first). That {verdict}."]


if __name__ == "__main__":
    main()
