"""The two dora-rs nodes of benchmarks/bench_dora.py: `ping` measures, `pong` echoes and counts.

ping: for each payload (the SculptBot encoding of the bus benchmark's messages, as bytes), N_LAT round trips
(send on "ping", wait for "pong"), then N_TPUT back-to-back sends on "tput" and one on "end"; pong answers
"end" with its count and its first and last arrival times (CLOCK_MONOTONIC, shared by both processes). Both
take each payload out of dora's arrow array as bytes (the one copy a Python consumer makes, as the bus
benchmark's raw subscriber does). ping writes the results as JSON to $BENCH_DORA_OUT and exits; pong exits
when its inputs close.
"""
import json
import os
import sys
import time

from dora import Node


def payload_bytes(value) -> bytes:
    return value.to_numpy(zero_copy_only=False).tobytes()


def wait_for(node: Node, input_id: str, timeout: float):
    """The next INPUT event on `input_id` within `timeout` s, or None; other inputs are skipped (a pong may
    come after its ping gave up)."""
    deadline = time.monotonic() + timeout
    while (left := deadline - time.monotonic()) > 0:
        event = node.next(timeout=left)
        if event is None or (event["type"] == "ERROR" and "timed out" in str(event.get("error"))):
            return None   # dora 1.1 reports a timeout as an ERROR event ("Receiver timed out")
        if event["type"] == "INPUT" and event["id"] == input_id:
            return event
    return None


def ping(node: Node) -> None:
    from benchmarks.bench_bus import cases
    from sculptbot.runtime.messages import Header, encode
    results = []
    for label, msg, n_lat, n_tput in cases():
        raw = encode(msg.with_header(Header("dora", 1, time.time_ns())))
        lat, lost = [], 0
        for i in range(n_lat + 20):
            t = time.perf_counter_ns()
            node.send_output("ping", raw)
            event = wait_for(node, "pong", 2.0)
            if event is None:
                lost += 1
                wait_for(node, "pong", 10.0)   # a late pong must not pass for the next ping's
                continue
            payload_bytes(event["value"])
            if i >= 20:
                lat.append((time.perf_counter_ns() - t) / 2e6)
        rounds = []
        for _ in range(3):
            cpu0, t0 = time.process_time_ns(), time.monotonic_ns()
            for _ in range(n_tput):
                node.send_output("tput", raw)
            node.send_output("end", b"x")
            event = wait_for(node, "stats", 120.0)
            if event is None:
                raise RuntimeError("ping: pong sent no stats within 120 s")
            stats = json.loads(payload_bytes(event["value"]).decode())
            rounds.append({"count": stats["count"], "sent": n_tput, "seconds": (stats["last"] - t0) / 1e9,
                           "pub_cpu_us": (time.process_time_ns() - cpu0) / n_tput / 1e3,
                           "sub_cpu_us": stats["cpu_ns"] / max(stats["count"], 1) / 1e3})
        results.append({"label": label, "size": len(raw), "latency_ms": lat, "lost": lost, "rounds": rounds})
    with open(os.environ["BENCH_DORA_OUT"], "w") as f:
        json.dump(results, f)


def pong(node: Node) -> None:
    count, first, last, cpu0 = 0, 0, 0, time.process_time_ns()
    for event in node:
        if event["type"] != "INPUT":
            continue
        if event["id"] == "ping":
            node.send_output("pong", payload_bytes(event["value"]))
        elif event["id"] == "tput":
            payload_bytes(event["value"])
            now = time.monotonic_ns()
            count, first, last = count + 1, first or now, now
        elif event["id"] == "end":
            stats = {"count": count, "first": first, "last": last, "cpu_ns": time.process_time_ns() - cpu0}
            node.send_output("stats", json.dumps(stats).encode())
            count, first, last, cpu0 = 0, 0, 0, time.process_time_ns()


if __name__ == "__main__":
    (ping if sys.argv[1] == "ping" else pong)(Node())
