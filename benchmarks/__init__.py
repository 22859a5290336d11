"""Benchmarks, one `bench_*.py` module each (run them all with `python -m benchmarks`), and the
helpers several of them share."""
from __future__ import annotations

import socket
import subprocess
import time


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def best_time(fn, repeats: int) -> float:
    """Fastest of `repeats` calls, in seconds: on a shared machine the minimum is the least noisy."""
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def stop_child(child: subprocess.Popen, timeout: float = 10.0) -> None:
    """End a benchmark's peer process that reads commands on stdin: close its stdin, wait, then kill."""
    child.stdin.close()
    try:
        child.wait(timeout)
    except subprocess.TimeoutExpired:
        child.kill()
