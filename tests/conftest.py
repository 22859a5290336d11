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
