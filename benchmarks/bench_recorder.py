"""Recorder benchmark: how many MB/s `sculptbot record` writes with zero drops, against the raw mcap writer
writing the same payloads in the same run.

A publisher process sends 1.5 MB CameraFrames (640x480 RGB + 16-bit depth, the project's real camera
message) at increasing offered rates, then as fast as it can (congestion control BLOCK, as every project
publisher). This process runs the Recorder (the same class `sculptbot record` runs) with a 64 MB queue, so a
writer that cannot keep up shows as drops within a step instead of hiding in a big buffer. Four 640x480
RGB-D cameras at 30 Hz offer about 184 MB/s; the target is >= 150 MB/s.

    python -m benchmarks.bench_recorder     # prints a Markdown section
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from importlib.metadata import version

import numpy as np
from mcap.writer import CompressionType, Writer

from benchmarks import free_port, stop_child
from sculptbot.runtime.bus import Bus, BusConfig
from sculptbot.runtime.messages import Header, encode
from sculptbot.runtime.recorder import Recorder
from sculptbot.interfaces import CameraFrame, CameraIntrinsics

ROBOT = "benchrec"
TOPIC = "camera/cam0/frames"
STEP_S = 5.0
QUEUE_BYTES = 64 << 20
CAMERAS_MBPS = 4 * 30 * (640 * 480 * 3 + 640 * 480 * 2) / 1e6  # four RGB-D cameras at 30 Hz
# Offered rates in units of the camera rate; 0: as fast as the publisher can (saturates the recorder).
OFFERED_MBPS = [round(CAMERAS_MBPS * f) for f in (0.5, 1.0, 1.5, 2.0)] + [0]


def frame() -> CameraFrame:
    rng = np.random.default_rng(0)
    return CameraFrame(camera="cam0", frame=0, capture_ns=0, intrinsics=CameraIntrinsics(640, 480, 600, 600, 320, 240),
                       color=rng.integers(0, 255, (480, 640, 3), dtype=np.uint8),
                       depth_mm=rng.integers(0, 2000, (480, 640), dtype=np.uint16))


# ------------------------------------------------------------------------------------------ publisher process

def publish(endpoint: str) -> int:
    """Read "MBPS SECONDS" lines from stdin; publish for that long; answer one JSON line each."""
    bus = Bus(BusConfig(robot=ROBOT, connect=[endpoint], listen=[]))
    pub = bus.publisher(TOPIC, CameraFrame)
    msg = frame()
    size = len(encode(msg))
    print("ready", flush=True)
    for line in sys.stdin:
        mbps, seconds = map(float, line.split())
        period = size / (mbps * 1e6) if mbps > 0 else 0.0
        n, t0 = 0, time.monotonic()
        while time.monotonic() - t0 < seconds:
            pub.put(msg)  # encodes with a fresh header each time, as a camera service would
            n += 1
            if period:
                wait = t0 + n * period - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
        print(json.dumps({"published": n, "bytes": n * size, "seconds": time.monotonic() - t0}), flush=True)
    bus.close()
    return 0


# ------------------------------------------------------------------------------------------ measuring side

def raw_writer_mbps(payload: bytes, directory: str, seconds: float = 3.0) -> float:
    """The mcap library alone: same layout (chunked, uncompressed), same payloads, a flush every 0.5 s."""
    path = os.path.join(directory, "raw.mcap")
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.NONE)
        w.start()
        cid = w.register_channel(TOPIC, "msgpack", w.register_schema("sculptbot.CameraFrame", "jsonschema", b"{}"))
        n, t0 = 0, time.perf_counter()
        next_flush = t0 + 0.5
        while time.perf_counter() - t0 < seconds:
            now = time.time_ns()
            w.add_message(cid, now, payload, now, n)
            n += 1
            if time.perf_counter() >= next_flush:
                w.flush()
                next_flush += 0.5
        w.finish()
        elapsed = time.perf_counter() - t0
    os.remove(path)
    return n * len(payload) / elapsed / 1e6


def step(bus: Bus, child: subprocess.Popen, mbps: float, directory: str) -> dict:
    rec = Recorder(bus, os.path.join(directory, "rec.mcap"), topics=[TOPIC], max_queue_bytes=QUEUE_BYTES)
    rec.start()
    time.sleep(0.5)  # the subscription reaches the publisher
    child.stdin.write(f"{mbps} {STEP_S}\n")
    child.stdin.flush()
    sent = json.loads(child.stdout.readline())
    t_end = time.monotonic()
    while rec.queue.received < sent["published"] and time.monotonic() - t_end < 5:
        time.sleep(0.01)  # the last frames in flight
    while len(rec.queue) and time.monotonic() - t_end < 30:
        time.sleep(0.005)
    drain_s = time.monotonic() - t_end
    stats = rec.stop()
    os.remove(rec.path)
    return {"offered": sent["bytes"] / sent["seconds"] / 1e6, "published": sent["published"],
            "received": stats["received"], "written_frames": stats["written"], "dropped": stats["dropped"],
            "recorded": stats["bytes"] / (sent["seconds"] + drain_s) / 1e6, "drain_s": drain_s,
            "peak_queue_mb": stats["peak_queue_bytes"] / 1e6, "target": mbps}


def measure() -> str:
    directory = tempfile.mkdtemp(prefix="bench_recorder_")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bus = Bus(BusConfig(robot=ROBOT, connect=[], listen=[endpoint]))
    child = subprocess.Popen([sys.executable, "-m", "benchmarks.bench_recorder", "--publish", endpoint],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    t_start = time.monotonic()
    try:
        if child.stdout.readline().strip() != "ready":
            raise RuntimeError("the publisher process did not come up")
        time.sleep(1.0)  # declarations in both directions
        payload = encode(frame().with_header(Header("bench", 1, time.time_ns())))
        raw = raw_writer_mbps(payload, directory)
        rows = []
        for mbps in OFFERED_MBPS:
            rows.append(step(bus, child, mbps, directory))
            print(f"bench_recorder: {mbps or 'max'} MB/s step done", file=sys.stderr, flush=True)
        raw_after = raw_writer_mbps(payload, directory)
    finally:
        stop_child(child)
        bus.close()
        shutil.rmtree(directory, ignore_errors=True)
    return report(rows, (raw + raw_after) / 2, len(payload), time.monotonic() - t_start)


def report(rows: list[dict], raw: float, size: int, seconds: float) -> str:
    clean = [r for r in rows if r["dropped"] == 0 and r["received"] == r["published"]]
    best = max(clean, key=lambda r: r["recorded"]) if clean else None
    capacity = max(r["recorded"] for r in rows)  # with drops: the writer saturated
    lines = ["## Recorder: `sculptbot record` vs the raw mcap writer", "",
             f"A publisher process sends {size / 1e6:.2f} MB CameraFrames (640x480 RGB + depth) over tcp/127.0.0.1 "
             f"(zenoh {version('eclipse-zenoh')}, shared memory on, congestion control BLOCK) for {STEP_S:.0f} s per "
             f"step; this process runs the Recorder with a {QUEUE_BYTES >> 20} MB queue into a chunked, uncompressed "
             f"MCAP file (mcap {version('mcap')}) flushed every 0.5 s. Recorded MB/s counts bytes written over the "
             "publishing time plus the time to drain the queue. The raw writer writes the same payload with the mcap "
             "library alone (same layout and flushes, average of a run before and after). Files land in the page "
             f"cache: the disk itself is not measured. Load average at the end: {os.getloadavg()[0]:.1f} on "
             f"{os.cpu_count()} cores (shared). `python -m benchmarks.bench_recorder`, {seconds:.0f} s.", "",
             "| offered (MB/s) | published | recorded | dropped | peak queue (MB) | drain (s) | recorded MB/s |",
             "|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        label = f"{r['offered']:.0f}" + ("" if r["target"] else " (max)")
        lines.append(f"| {label} | {r['published']} | {r['written_frames']} | {r['dropped']} | "
                     f"{r['peak_queue_mb']:.1f} | {r['drain_s']:.2f} | {r['recorded']:.1f} |")
    lines += ["", f"Raw mcap writer, same payloads, in this process: {raw:.0f} MB/s. Highest recorded rate (the "
              f"recorder saturated, dropping): {capacity:.0f} MB/s, ratio to the raw writer **{capacity / raw:.2f}** "
              "(the recorder's process also receives every frame from zenoh and copies it out)."]
    if best:
        holds = best["offered"] >= CAMERAS_MBPS * 0.98
        lines.append(f"Sustained with zero drops: **{best['recorded']:.0f} MB/s** (the highest offered step without a "
                     f"drop); four 640x480 RGB-D cameras at 30 Hz need {CAMERAS_MBPS:.0f} MB/s: "
                     f"{'held' if holds else 'NOT held'}; the >= 150 MB/s target is "
                     f"{'met' if best['recorded'] >= 150 else 'MISSED'}.")
    else:
        lines.append("No step ran without drops: the recorder did not keep up at any offered rate (MISSES the target).")
    lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--publish", metavar="ENDPOINT", help=argparse.SUPPRESS)  # internal: the publisher process
    args = p.parse_args(argv)
    if args.publish:
        return publish(args.publish)
    print(measure())
    return 0


if __name__ == "__main__":
    sys.exit(main())
