"""Bus benchmark: the project's layer (Bus.publisher / Bus.subscribe with encode / decode) against raw
zenoh-python, in the same run, between two processes on this host.

Latency: ping-pong, one message in flight, round trip / 2. The echo process decodes and re-publishes the message
through the same layer (raw: re-puts the received bytes). Throughput: back-to-back puts (congestion control
BLOCK, as the project's publishers use), counted at the subscriber; time from the first put to the last
arrival on CLOCK_MONOTONIC, which both processes share. The raw subscriber takes the payload out as bytes (the
least a Python consumer can do); the layer's also decodes it into a message.

    python -m benchmarks.bench_bus            # prints a Markdown section
    python -m benchmarks.bench_bus --no-shm   # as between two machines
"""
from __future__ import annotations

import argparse
import json
import socket
import statistics
import subprocess
import sys
import threading
import time
from importlib.metadata import version

import numpy as np
import zenoh

from benchmarks import stop_child
from sculptbot.bus import Bus, BusConfig
from sculptbot.messages import Header, decode, encode
from sculptbot.schemas import CameraFrame, CameraIntrinsics, Numbers, PointCloud

ROBOT = "bench"
REPEATS = 3  # throughput runs per layer; the median is reported, the layers alternate
BLOCK = zenoh.CongestionControl.BLOCK


def cases() -> list[tuple[str, object, int, int]]:
    """(label, message, latency round trips, throughput messages): sized for ~1 minute in all."""
    rng = np.random.default_rng(0)
    frame = CameraFrame(camera="cam0", frame=1, capture_ns=1, intrinsics=CameraIntrinsics(640, 480, 600, 600, 320, 240),
                        color=rng.integers(0, 255, (480, 640, 3), dtype=np.uint8),
                        depth_mm=rng.integers(0, 2000, (480, 640), dtype=np.uint16))
    return [("100 B Numbers", Numbers(values=np.array([1.0])), 1000, 20000),
            ("24 KB PointCloud 2048x3 f32", PointCloud(points=rng.random((2048, 3), dtype=np.float32)), 500, 4000),
            ("1.5 MB CameraFrame 640x480 RGB+D", frame, 100, 200)]


def bus_config(args, listen: str | None = None, connect: str | None = None) -> BusConfig:
    return BusConfig(robot=ROBOT, connect=[connect] if connect else [], listen=[listen] if listen else [],
                     shared_memory=False if args.no_shm else None)


# ------------------------------------------------------------------------------------------- echo process

def echo(args) -> int:
    """Echo pings on both layers, count throughput messages, answer control queries; exit at stdin EOF."""
    bus = Bus(bus_config(args, connect=args.echo))
    counts = {"raw": [0, 0, 0], "bus": [0, 0, 0]}  # count, first arrival ns, last arrival ns
    lock = threading.Lock()

    def arrived(layer):
        now = time.monotonic_ns()
        with lock:
            c = counts[layer]
            c[0] += 1
            c[1] = c[1] or now
            c[2] = now

    raw_pong = bus.session.declare_publisher(bus.key("bench/raw/pong"), congestion_control=BLOCK)
    bus.session.declare_subscriber(bus.key("bench/raw/ping"), lambda s: raw_pong.put(s.payload))
    bus_pong = bus.publisher("bench/bus/pong")
    bus.subscribe("bench/bus/ping", bus_pong.put)
    bus.session.declare_subscriber(bus.key("bench/raw/tput"), lambda s: (s.payload.to_bytes(), arrived("raw")))
    bus.subscribe("bench/bus/tput", lambda msg: arrived("bus"))

    def control(q: zenoh.Query):
        cmd = json.loads(q.payload.to_bytes())["cmd"]
        with lock:
            if cmd == "reset":
                for c in counts.values():
                    c[:] = [0, 0, 0]
            reply = json.dumps(counts)
        q.reply(q.key_expr, reply.encode())
        q.drop()
    bus.session.declare_queryable(bus.key("bench/ctl"), control)
    sys.stdin.read()  # the parent closes our stdin when it is done (or dies)
    bus.close()
    return 0


# ------------------------------------------------------------------------------------------- measuring side

class Bench:
    def __init__(self, bus: Bus):
        self.bus = bus
        self.pong = threading.Event()
        bus.session.declare_subscriber(bus.key("bench/raw/pong"), lambda s: self.pong.set())
        bus.subscribe("bench/bus/pong", lambda msg: self.pong.set())
        self.raw_pubs = {t: bus.session.declare_publisher(bus.key(f"bench/raw/{t}"), congestion_control=BLOCK)
                         for t in ("ping", "tput")}
        self.bus_pubs = {t: bus.publisher(f"bench/bus/{t}") for t in ("ping", "tput")}

    def control(self, cmd: str, timeout: float = 5.0) -> dict | None:
        for reply in self.bus.session.get(self.bus.key("bench/ctl"), payload=json.dumps({"cmd": cmd}),
                                          timeout=timeout):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
        return None

    def send(self, layer: str, topic: str, msg, raw: bytes) -> None:
        if layer == "raw":
            self.raw_pubs[topic].put(raw)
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

    def throughput(self, layer: str, msg, raw: bytes, n: int) -> float:
        """Messages per second, first put to last arrival."""
        self.control("reset")
        t0 = time.monotonic_ns()
        for _ in range(n):
            self.send(layer, "tput", msg, raw)
        deadline = time.monotonic() + 60
        while True:
            count, _, last = self.control("stats")[layer]
            if count >= n:
                return n / ((last - t0) / 1e9)
            if time.monotonic() > deadline:
                raise RuntimeError(f"{layer}: only {count} of {n} messages arrived within 60 s")
            time.sleep(0.02)


def codec_us(msg, raw: bytes) -> tuple[float, float]:
    """Median microseconds to encode and to decode one message, in this process."""
    def per_call(fn) -> float:
        n = max(5, min(2000, int(2e7 // len(raw))))
        runs = []
        for _ in range(5):
            t = time.perf_counter()
            for _ in range(n):
                fn()
            runs.append((time.perf_counter() - t) / n * 1e6)
        return statistics.median(runs)
    return per_call(lambda: encode(msg)), per_call(lambda: decode(raw))


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def measure(args) -> str:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bus = Bus(bus_config(args, listen=endpoint))
    child = subprocess.Popen([sys.executable, "-m", "benchmarks.bench_bus", "--echo", endpoint]
                             + (["--no-shm"] if args.no_shm else []), stdin=subprocess.PIPE)
    rows, t_start = [], time.monotonic()
    try:
        bench = Bench(bus)
        deadline = time.monotonic() + 60
        while bench.control("stats", timeout=1.0) is None:
            if time.monotonic() > deadline or child.poll() is not None:
                raise RuntimeError("the echo process did not come up")
        for label, msg, n_lat, n_tput in cases():
            raw = encode(msg.with_header(Header(bus.instance, 1, time.time_ns())))
            lat = {layer: bench.latency(layer, msg, raw, n_lat) for layer in ("raw", "bus")}
            tput = {"raw": [], "bus": []}
            for rep in range(REPEATS):
                for layer in (("raw", "bus") if rep % 2 == 0 else ("bus", "raw")):
                    tput[layer].append(bench.throughput(layer, msg, raw, n_tput))
            rows.append((label, len(raw), lat, {k: statistics.median(v) for k, v in tput.items()},
                         codec_us(msg, raw)))
            print(f"bench_bus: {label} done", file=sys.stderr, flush=True)
    finally:
        stop_child(child)
        bus.close()
    return report(args, rows, time.monotonic() - t_start)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def report(args, rows, seconds: float) -> str:
    lines = ["## Bus: SculptBot layer vs raw zenoh-python", "",
             f"Two processes, peer to peer over tcp/127.0.0.1, eclipse-zenoh {version('eclipse-zenoh')}, shared memory "
             f"{'off (--no-shm)' if args.no_shm else 'on (zenoh default)'}, congestion control BLOCK. Latency: ping-pong "
             "round trip / 2, the echo side decodes and re-publishes through the same layer. Throughput: back-to-back "
             f"puts counted at the subscriber, median of {REPEATS} runs per layer, layers alternating. "
             "Ratio: layer / raw (target >= 0.8). Codec: encode / decode of one message in this process, which "
             "is what the layer adds per message. `python -m benchmarks.bench_bus"
             + (" --no-shm" if args.no_shm else "") + f"`, {seconds:.0f} s.", "",
             "| payload | wire size | latency p50 / p99 raw (ms) | latency p50 / p99 layer (ms) "
             "| msg/s raw | msg/s layer | MB/s raw | MB/s layer | throughput ratio | codec enc / dec (us) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    verdicts = []
    for label, size, lat, tput, codec in rows:
        (raw_l, raw_lost), (bus_l, bus_lost) = lat["raw"], lat["bus"]
        ratio = tput["bus"] / tput["raw"]
        lost = f" ({raw_lost}/{bus_lost} pings lost)" if raw_lost or bus_lost else ""
        lines.append(f"| {label}{lost} | {size:,} B | {pct(raw_l, 50):.3f} / {pct(raw_l, 99):.3f} "
                     f"| {pct(bus_l, 50):.3f} / {pct(bus_l, 99):.3f} | {tput['raw']:,.0f} | {tput['bus']:,.0f} "
                     f"| {tput['raw'] * size / 1e6:,.1f} | {tput['bus'] * size / 1e6:,.1f} | {ratio:.2f} "
                     f"| {codec[0]:,.0f} / {codec[1]:,.0f} |")
        verdicts.append(f"{label}: {ratio:.2f} {'meets' if ratio >= 0.8 else 'MISSES'} the 0.8 target")
    lines += ["", "Throughput ratio: " + "; ".join(verdicts) + ".", ""]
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
