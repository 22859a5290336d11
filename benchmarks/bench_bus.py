"""Bus benchmark: the project's layer (Bus.publisher / Bus.subscribe with encode / decode) against raw
zenoh-python, in the same run, between two processes on this host.

What each side does per message, the same payload (the layer's encoding of the message) on both:
- raw publisher: `zenoh.Publisher.put(payload_bytes)`, the bytes encoded once beforehand;
  layer publisher: `Bus.publisher(...).put(msg)`: stamp a header (instance id, seq, time), encode, put.
- raw subscriber: `sample.payload.to_bytes()` (the one copy any Python consumer of the bytes makes: ZBytes has
  no buffer interface); layer subscriber: the same `to_bytes()`, then `decode()` into the typed message
  (every field validated, arrays as read-only views over the received bytes), then the user callback.
- both: the same subscriber callback bookkeeping (count, first and last arrival), congestion control BLOCK.

Latency: ping-pong, one message in flight, round trip / 2. The echo process decodes and re-publishes the message
through the same layer (raw: re-puts the received payload). Throughput: back-to-back puts counted at the
subscriber; time from the first put to the last arrival on CLOCK_MONOTONIC, which both processes share.
ROUNDS rounds, each running raw then layer (or layer then raw, alternating) back to back: the ratio is the
median of the per-round ratios, which keeps a machine shared with other jobs from biasing one side. CPU per
message: each process's CPU time (all its threads, zenoh's included) over a run, divided by the messages.

    python -m benchmarks.bench_bus            # prints a Markdown section
    python -m benchmarks.bench_bus --no-shm   # as between two machines
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import threading
import time
from importlib.metadata import version

import numpy as np
import zenoh

from benchmarks import free_port, stop_child
from sculptbot.runtime.bus import Bus, BusConfig, encoding_of, new_header
from sculptbot.runtime.messages import Header, decode, encode, encode_into
from sculptbot.interfaces import CameraFrame, CameraIntrinsics, Numbers, PointCloud

ROBOT = "bench"
ROUNDS = 7  # throughput rounds, each measuring both layers back to back, alternating which goes first
BLOCK = zenoh.CongestionControl.BLOCK


def cases() -> list[tuple[str, object, int, int]]:
    """(label, message, latency round trips, throughput messages): sized for well under a minute in all."""
    rng = np.random.default_rng(0)
    frame = CameraFrame(camera="cam0", frame=1, capture_ns=1, intrinsics=CameraIntrinsics(640, 480, 600, 600, 320, 240),
                        color=rng.integers(0, 255, (480, 640, 3), dtype=np.uint8),
                        depth_mm=rng.integers(0, 2000, (480, 640), dtype=np.uint16))
    return [("100 B Numbers", Numbers(values=np.array([1.0])), 1000, 50000),
            ("24 KB PointCloud 2048x3 f32", PointCloud(points=rng.random((2048, 3), dtype=np.float32)), 500, 10000),
            ("1.5 MB CameraFrame 640x480 RGB+D", frame, 100, 400)]


def bus_config(args, listen: str | None = None, connect: str | None = None) -> BusConfig:
    return BusConfig(robot=ROBOT, connect=[connect] if connect else [], listen=[listen] if listen else [],
                     shared_memory=False if args.no_shm else None)


# ------------------------------------------------------------------------------------------- echo process

def echo(args) -> int:
    """Echo pings on both layers, count throughput messages, answer control queries; exit at stdin EOF."""
    bus = Bus(bus_config(args, connect=args.echo))
    # count, first arrival ns, last arrival ns, process CPU ns at the reset and at the expected last arrival
    counts = {"raw": [0, 0, 0, 0, 0], "bus": [0, 0, 0, 0, 0]}
    expected = [0]
    lock = threading.Lock()

    def arrived(layer):
        now = time.monotonic_ns()
        with lock:
            c = counts[layer]
            c[0] += 1
            c[1] = c[1] or now
            c[2] = now
            if c[0] == expected[0]:
                c[4] = time.process_time_ns()

    raw_pong = bus.session.declare_publisher(bus.key("bench/raw/pong"), congestion_control=BLOCK)
    bus.session.declare_subscriber(bus.key("bench/raw/ping"), lambda s: raw_pong.put(s.payload))
    # "copy": raw, plus what dora's Python nodes do (benchmarks/dora/nodes.py): bytes out, bytes back in
    copy_pong = bus.session.declare_publisher(bus.key("bench/copy/pong"), congestion_control=BLOCK)
    bus.session.declare_subscriber(bus.key("bench/copy/ping"), lambda s: copy_pong.put(s.payload.to_bytes()))
    # "steps": the layer's hop (Bus.subscribe, then Publisher.put) written out, each step timed
    steps_pong = bus.session.declare_publisher(bus.key("bench/steps/pong"), congestion_control=BLOCK)
    step_times: list[tuple] = []
    step_count = threading.Condition()   # a hop appends its times after its put: "steps" waits for the last
    bus.session.declare_subscriber(bus.key("bench/steps/ping"), timed_hop(steps_pong, step_times, step_count))
    bus_pong = bus.publisher("bench/bus/pong")
    bus.subscribe("bench/bus/ping", bus_pong.put)
    # The same work but the decode: take the bytes out (as Bus.subscribe does first), then count.
    bus.session.declare_subscriber(bus.key("bench/raw/tput"), lambda s: (s.payload.to_bytes(), arrived("raw")))
    bus.subscribe("bench/bus/tput", lambda msg: arrived("bus"))

    def control(q: zenoh.Query):
        req = json.loads(q.payload.to_bytes())
        with lock:
            if req["cmd"] == "steps":  # median us per step of the last n hops (the hops before: warm-up)
                with step_count:
                    step_count.wait_for(lambda: len(step_times) >= req["n"], timeout=2.0)
                    last = step_times[-req["n"]:]
                    step_times.clear()
                q.reply(q.key_expr, json.dumps([statistics.median(c) / 1e3 for c in zip(*last)]).encode())
                q.drop()
                return
            if req["cmd"] == "reset":
                expected[0] = req.get("n", 0)
                cpu = time.process_time_ns()
                for c in counts.values():
                    c[:] = [0, 0, 0, cpu, 0]
            reply = json.dumps(counts)
        q.reply(q.key_expr, reply.encode())
        q.drop()
    bus.session.declare_queryable(bus.key("bench/ctl"), control)
    sys.stdin.read()  # the parent closes our stdin when it is done (or dies)
    bus.close()
    return 0


HOP_STEPS = ("take the bytes out (to_bytes)", "decode", "stamp the header", "encode (into the reused buffer)",
             "zenoh put")


def timed_hop(publisher, times: list, count: threading.Condition):
    """A subscriber callback doing what Bus.subscribe and Publisher.put do to echo a message, appending each
    step's ns (HOP_STEPS) to `times` under `count`, which it notifies."""
    buffer = [None]

    def hop(sample):
        t0 = time.perf_counter_ns()
        payload = sample.payload.to_bytes()
        t1 = time.perf_counter_ns()
        msg = decode(payload)
        t2 = time.perf_counter_ns()
        msg = msg.with_header(new_header("echo", 1, time.time_ns(), ()))
        encoding = encoding_of(msg)
        t3 = time.perf_counter_ns()
        out = encode_into(msg, buffer[0])
        buffer[0] = out if type(out) is bytearray else None
        t4 = time.perf_counter_ns()
        publisher.put(out, encoding=encoding)
        t5 = time.perf_counter_ns()
        with count:
            times.append((t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4))
            count.notify_all()
    return hop


# ------------------------------------------------------------------------------------------- measuring side

class Bench:
    def __init__(self, bus: Bus):
        self.bus = bus
        self.pong = threading.Event()
        bus.session.declare_subscriber(bus.key("bench/raw/pong"), lambda s: self.pong.set())
        bus.session.declare_subscriber(bus.key("bench/copy/pong"), lambda s: (s.payload.to_bytes(), self.pong.set()))
        bus.session.declare_subscriber(bus.key("bench/steps/pong"),
                                       lambda s: (decode(s.payload.to_bytes()), self.pong.set()))
        bus.subscribe("bench/bus/pong", lambda msg: self.pong.set())
        self.raw_pubs = {t: bus.session.declare_publisher(bus.key(f"bench/raw/{t}"), congestion_control=BLOCK)
                         for t in ("ping", "tput")}
        self.raw_pubs.update({f"{layer}/ping": bus.session.declare_publisher(bus.key(f"bench/{layer}/ping"),
                                                                             congestion_control=BLOCK)
                              for layer in ("copy", "steps")})
        self.bus_pubs = {t: bus.publisher(f"bench/bus/{t}") for t in ("ping", "tput")}

    def control(self, cmd: str, timeout: float = 5.0, **args) -> dict | None:
        for reply in self.bus.session.get(self.bus.key("bench/ctl"), payload=json.dumps({"cmd": cmd, **args}),
                                          timeout=timeout):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
        return None

    def send(self, layer: str, topic: str, msg, raw: bytes) -> None:
        """layer "raw", "copy" or "steps" (ping only): the encoded bytes; "bus": the layer's publisher."""
        if layer == "raw":
            self.raw_pubs[topic].put(raw)
        elif layer in ("copy", "steps"):
            self.raw_pubs[f"{layer}/{topic}"].put(raw)
        else:
            self.bus_pubs[topic].put(msg)

    def latency(self, layer: str, msg, raw: bytes, n: int) -> tuple[list[float], int]:
        """One-way latencies in ms (round trip / 2), and how many pings got no pong within 2 s."""
        out, lost = [], 0
        for i in range(n + 20):  # the first 20 warm up routes and buffers
            self.pong.clear()
            t = time.perf_counter_ns()
            self.send(layer, "ping", msg, raw)
            if not self.pong.wait(2.0):
                lost += 1
                continue
            if i >= 20:
                out.append((time.perf_counter_ns() - t) / 2e6)
        return out, lost

    def hop_steps(self, msg, raw: bytes, n: int) -> dict[str, float]:
        """Median us per step (HOP_STEPS) of the echo's layer hop, over n ping-pongs of `msg` (after latency()'s
        warm-up ones)."""
        self.latency("steps", msg, raw, n)
        return dict(zip(HOP_STEPS, self.control("steps", n=n)))

    def throughput(self, layer: str, msg, raw: bytes, n: int) -> tuple[float, float, float]:
        """(messages per second, first put to last arrival; publisher and subscriber process CPU us per
        message)."""
        self.control("reset", n=n)
        cpu0 = time.process_time_ns()
        t0 = time.monotonic_ns()
        for _ in range(n):
            self.send(layer, "tput", msg, raw)
        deadline = time.monotonic() + 60
        while True:
            count, _, last, sub_cpu0, sub_cpu1 = self.control("stats")[layer]
            if count >= n:
                pub_cpu = time.process_time_ns() - cpu0
                return n / ((last - t0) / 1e9), pub_cpu / n / 1e3, (sub_cpu1 - sub_cpu0) / n / 1e3
            if time.monotonic() > deadline:
                raise RuntimeError(f"{layer}: only {count} of {n} messages arrived within 60 s")
            time.sleep(0.01)


def codec_us(msg, raw: bytes) -> tuple[float, float]:
    """Microseconds to encode and to decode one message in this process, best of 5 runs (the least noisy
    on a shared machine)."""
    def per_call(fn) -> float:
        n = max(5, min(2000, int(2e7 // len(raw))))
        runs = []
        for _ in range(5):
            t = time.perf_counter()
            for _ in range(n):
                fn()
            runs.append((time.perf_counter() - t) / n * 1e6)
        return min(runs)
    return per_call(lambda: encode(msg)), per_call(lambda: decode(raw))


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


@contextlib.contextmanager
def echo_bench(args):
    """A Bench in this process with its echo process running (stopped on exit)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bus = Bus(bus_config(args, listen=endpoint))
    child = subprocess.Popen([sys.executable, "-m", "benchmarks.bench_bus", "--echo", endpoint]
                             + (["--no-shm"] if args.no_shm else []), stdin=subprocess.PIPE)
    try:
        bench = Bench(bus)
        deadline = time.monotonic() + 60
        while bench.control("stats", timeout=1.0) is None:
            if time.monotonic() > deadline or child.poll() is not None:
                raise RuntimeError("the echo process did not come up")
        yield bench
    finally:
        stop_child(child)
        bus.close()


def measure(args) -> str:
    rows, t_start, load0 = [], time.monotonic(), os.getloadavg()[0]
    with echo_bench(args) as bench:
        bus = bench.bus
        for label, msg, n_lat, n_tput in cases():
            raw = encode(msg.with_header(Header(bus.instance, 1, time.time_ns())))
            lat = {layer: bench.latency(layer, msg, raw, n_lat) for layer in ("raw", "bus")}
            runs = {"raw": [], "bus": []}  # (msg/s, publisher CPU us/msg, subscriber CPU us/msg) per round
            for rnd in range(ROUNDS):
                for layer in (("raw", "bus") if rnd % 2 == 0 else ("bus", "raw")):
                    runs[layer].append(bench.throughput(layer, msg, raw, n_tput))
            rows.append((label, len(raw), lat, runs, codec_us(msg, raw)))
            print(f"bench_bus: {label} done", file=sys.stderr, flush=True)
    return report(args, rows, time.monotonic() - t_start, (load0, os.getloadavg()[0]))


def report(args, rows, seconds: float, load: tuple[float, float]) -> str:
    cmd = "python -m benchmarks bus" + (" (bench_bus --no-shm)" if args.no_shm else "")
    lines = ["## Bus: SculptBot layer vs raw zenoh-python", "",
             f"Two processes, peer to peer over tcp/127.0.0.1, eclipse-zenoh {version('eclipse-zenoh')}, shared memory "
             f"{'off (--no-shm)' if args.no_shm else 'on (zenoh default)'}, congestion control BLOCK, the same payload "
             "bytes on both sides. Raw: `put(bytes)` of the message encoded once beforehand; the subscriber takes the "
             "payload out with `to_bytes()`. Layer: `Bus.publisher().put(msg)` (header, encode, put); the subscriber "
             "does the same `to_bytes()`, then decodes and validates the typed message (arrays as views). Latency: "
             "ping-pong round trip / 2, the echo side decodes and re-publishes through the same layer. Throughput: "
             f"back-to-back puts counted at the subscriber, {ROUNDS} rounds of raw and layer back to back (order "
             "alternating); msg/s: the median per layer; ratio: layer / raw, the median of the per-round ratios "
             "(min-max in brackets; target >= 0.8). CPU: process CPU time (all threads, zenoh's too) per message, "
             "median over the rounds, publisher / subscriber. Codec: one encode / decode in the measuring process, best of 5. "
             f"`{cmd}`, {seconds:.0f} s; load average (1 min) {load[0]:.1f} before, {load[1]:.1f} after, on "
             f"{os.cpu_count()} CPUs.", "",
             "| payload | wire size | latency p50 / p99 raw (ms) | latency p50 / p99 layer (ms) "
             "| msg/s raw | msg/s layer | MB/s layer | throughput ratio | CPU us/msg raw pub / sub "
             "| CPU us/msg layer pub / sub | codec enc / dec (us) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    verdicts, costs, why = [], [], []
    for label, size, lat, runs, codec in rows:
        (raw_l, raw_lost), (bus_l, bus_lost) = lat["raw"], lat["bus"]
        ratios = [b[0] / r[0] for r, b in zip(runs["raw"], runs["bus"])]
        ratio = statistics.median(ratios)
        med = {layer: [statistics.median(x[i] for x in runs[layer]) for i in range(3)] for layer in runs}
        (raw_rate, raw_pub, raw_sub), (bus_rate, bus_pub, bus_sub) = med["raw"], med["bus"]
        lost = f" ({raw_lost}/{bus_lost} pings lost)" if raw_lost or bus_lost else ""
        lines.append(f"| {label}{lost} | {size:,} B | {pct(raw_l, 50):.3f} / {pct(raw_l, 99):.3f} "
                     f"| {pct(bus_l, 50):.3f} / {pct(bus_l, 99):.3f} | {raw_rate:,.0f} | {bus_rate:,.0f} "
                     f"| {bus_rate * size / 1e6:,.1f} | {ratio:.2f} ({min(ratios):.2f}-{max(ratios):.2f}) "
                     f"| {raw_pub:,.1f} / {raw_sub:,.1f} | {bus_pub:,.1f} / {bus_sub:,.1f} "
                     f"| {codec[0]:,.1f} / {codec[1]:,.1f} |")
        verdicts.append(f"{label}: {ratio:.2f} {'meets' if ratio >= 0.8 else 'MISSES'} the 0.8 target")
        costs.append(f"{label}: the layer adds {bus_pub - raw_pub:,.1f} us publishing (encode {codec[0]:,.1f}) "
                     f"and {bus_sub - raw_sub:,.1f} us receiving (decode {codec[1]:,.1f}) to raw's "
                     f"{raw_pub:,.1f} + {raw_sub:,.1f} us; CPU-bound, the ratio would be "
                     f"{(raw_pub + raw_sub) / (bus_pub + bus_sub):.2f}")
        if ratio >= 0.8:
            continue
        if size < 1_000_000:
            why.append(f"{label}: raw zenoh-python spends {raw_pub + raw_sub:,.1f} us of CPU per message in all "
                       f"(it batches back-to-back puts), while the layer's Python work per message is encode "
                       f"{codec[0]:,.1f} + decode {codec[1]:,.1f} us plus header stamping and the subscriber "
                       "callback; the rest of the layer's extra is zenoh's own per-message cost, which grows "
                       "when a slower publisher lets fewer messages share a batch (not measured separately)")
        else:
            why.append(f"{label}: the layer copies the arrays into one payload (most of encode's "
                       f"{codec[0]:,.1f} us: one memcpy of {size / 1e6:.1f} MB), then zenoh-python copies that "
                       "payload again in put (it takes only bytes or bytearray: no buffer view, no scatter "
                       "list), where raw's bytes are copied by zenoh only; the subscriber's to_bytes() copy is "
                       f"on both sides, and decode (arrays left in place) adds {codec[1]:,.1f} us. That one "
                       f"extra copy alone caps the CPU-bound ratio at {(raw_pub + raw_sub) / (raw_pub + raw_sub + codec[0]):.2f}")
    lines += ["", "Throughput ratio: " + "; ".join(verdicts) + ".", "",
              "CPU per message: " + "; ".join(costs) + ".", ""]
    if why:
        lines += ["Why the target is missed: " + "; ".join(why) + ".", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--no-shm", action="store_true", help="disable zenoh shared memory (as between machines)")
    p.add_argument("--echo", metavar="ENDPOINT", help=argparse.SUPPRESS)  # internal: the echo process
    args = p.parse_args(argv)
    if args.echo:
        return echo(args)
    print(measure(args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
