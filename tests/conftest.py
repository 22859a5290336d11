"""Shared fixtures: a Zenoh router on a free loopback port, and helpers to start `sculptbot` processes."""
from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

import pytest

from sculptbot.runtime.bus import BusConfig

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_port(port: int, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise TimeoutError(f"nothing listening on 127.0.0.1:{port} after {timeout} s")


def wait_until(predicate, timeout: float, what: str):
    """predicate()'s first true value, polled every 50 ms, or an AssertionError naming what did not happen."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def refused(capsys, match: str, argv: list[str]) -> str:
    """`sculptbot ARGV` in this process ends with exit 2 and one "sculptbot ..." line on stderr matching the
    regex `match`: a command refusing its arguments (sculptbot/apps/cli.py); warnings may come before it.
    Returns that line."""
    import re
    from sculptbot.apps.cli import main
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err
    said = [line for line in err.splitlines() if line.startswith("sculptbot")]
    assert len(said) == 1 and re.search(match, said[0]), err
    return said[0]


def sculptbot_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "sculptbot", *args]


@pytest.fixture
def router():
    """A router process; yields the BusConfig that connects to it (unique robot name per test)."""
    port = free_port()
    proc = subprocess.Popen(sculptbot_cmd("router", "-l", f"tcp/127.0.0.1:{port}"),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        wait_port(port)
        yield BusConfig(robot=f"t{os.getpid()}x{port}", connect=[f"tcp/127.0.0.1:{port}"])
    finally:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()


def start(cfg: BusConfig, *args: str, **popen) -> subprocess.Popen:
    """Start `sculptbot ARGS... <bus flags>` as its own process."""
    return subprocess.Popen(sculptbot_cmd(*args, *cfg.to_args()), **popen)


def stop(proc: subprocess.Popen, timeout: float = 10.0) -> int:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode
