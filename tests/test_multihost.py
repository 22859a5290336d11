"""Two "hosts" on one machine: Linux network namespaces joined by a veth pair, Zenoh shared memory off (the
namespaces share /dev/shm). One launch file; `sculptbot up --machine a` in one namespace (router + adder),
`--machine b` in the other (ticker). A query from b reaches the adder in a, ticks from b reach a subscriber in
a, and `sculptbot status` in b sees both services: all through the router, over the veth link."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap

import pytest

from tests.conftest import ROOT, stop

NS_A, NS_B = f"sbA{os.getpid()}", f"sbB{os.getpid()}"
VETH_A, VETH_B = f"sbva{os.getpid()}", f"sbvb{os.getpid()}"
ADDR_A, ADDR_B = "10.231.0.1", "10.231.0.2"
ROUTER = f"tcp/{ADDR_A}:7447"  # a fresh namespace: the default port is free


def ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], check=True, capture_output=True, text=True, timeout=30)


def kill_namespace_processes(ns: str) -> None:
    out = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True, timeout=30).stdout
    for pid in out.split():
        try:
            os.kill(int(pid), signal.SIGKILL)
        except ProcessLookupError:
            pass


@pytest.fixture
def two_hosts():
    try:
        ip("netns", "add", NS_A)
    except FileNotFoundError:
        pytest.skip("iproute2 (`ip`) is not installed")
    except subprocess.CalledProcessError as exc:
        pytest.skip(f"cannot create a network namespace (needs root / CAP_SYS_ADMIN): {exc.stderr.strip()}")
    created = [NS_A]
    try:
        ip("netns", "add", NS_B)
        created.append(NS_B)
        ip("link", "add", VETH_A, "type", "veth", "peer", "name", VETH_B)
        ip("link", "set", VETH_A, "netns", NS_A)
        ip("link", "set", VETH_B, "netns", NS_B)
        for ns, dev, addr in ((NS_A, VETH_A, ADDR_A), (NS_B, VETH_B, ADDR_B)):
            ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
            ip("-n", ns, "link", "set", dev, "up")
            ip("-n", ns, "link", "set", "lo", "up")
        yield
    finally:
        for ns in created:
            kill_namespace_processes(ns)
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)  # removes the veth too
        subprocess.run(["ip", "link", "del", VETH_A], capture_output=True, timeout=30)  # if never moved


def in_ns(ns: str, *args: str) -> list[str]:
    return ["ip", "netns", "exec", ns, sys.executable, *args]


# Probes: plain bus clients in one namespace, retrying until the other namespace's service answers.
QUERY_PROBE = """
import sys, time, numpy as np
from sculptbot.runtime.bus import Bus, BusConfig, QueryError
from sculptbot.interfaces import Numbers, Total
robot, router, listen = sys.argv[1:4]
with Bus(BusConfig(robot=robot, connect=[router], listen=[listen], shared_memory=False)) as bus:
    deadline = time.monotonic() + 90
    while True:
        try:
            print(bus.query("demo/sum", Numbers(values=np.array([2.0, 3.5])), Total, timeout=3).total, flush=True)
            break
        except QueryError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)
"""

SUBSCRIBE_PROBE = """
import sys, threading
from sculptbot.runtime.bus import Bus, BusConfig
from sculptbot.interfaces import Tick
robot, router, listen = sys.argv[1:4]
got, done = [], threading.Event()
def on_tick(msg):
    got.append(msg.count)
    if len(got) >= 5:
        done.set()
with Bus(BusConfig(robot=robot, connect=[router], listen=[listen], shared_memory=False)) as bus:
    bus.subscribe("demo/ticks", on_tick, Tick)
    assert done.wait(90), f"only {len(got)} ticks"
    print("ticks", got[:5], flush=True)
"""


@pytest.mark.slow
def test_services_talk_across_network_namespaces(two_hosts, tmp_path):
    robot = f"mh{os.getpid()}"
    launch = tmp_path / "two-hosts.yaml"
    launch.write_text(textwrap.dedent(f"""
        robot: {robot}
        router: {{listen: [{ROUTER}], machine: a}}
        bus: {{no_shm: true}}
        machines:
          a: {{listen: [tcp/{ADDR_A}:0]}}
          b: {{connect: [{ROUTER}], listen: [tcp/{ADDR_B}:0]}}
        services:
          - {{name: adder, kind: adder, machine: a}}
          - {{name: ticker, kind: ticker, machine: b, config: {{period_s: 0.1}}}}
    """))
    logs = [open(tmp_path / f"up-{m}.log", "w+") for m in "ab"]  # files: a full pipe would stall `up`
    ups = [subprocess.Popen(in_ns(ns, "-m", "sculptbot", "up", str(launch), "--machine", m), cwd=ROOT,
                            stdout=log, stderr=subprocess.STDOUT, text=True)
           for ns, m, log in ((NS_A, "a", logs[0]), (NS_B, "b", logs[1]))]
    try:
        query = subprocess.run(in_ns(NS_B, "-c", QUERY_PROBE, robot, ROUTER, f"tcp/{ADDR_B}:0"), cwd=ROOT,
                               capture_output=True, text=True, timeout=150)
        assert query.returncode == 0, query.stderr
        assert query.stdout.split() == ["5.5"]

        ticks = subprocess.run(in_ns(NS_A, "-c", SUBSCRIBE_PROBE, robot, ROUTER, f"tcp/{ADDR_A}:0"), cwd=ROOT,
                               capture_output=True, text=True, timeout=150)
        assert ticks.returncode == 0, ticks.stderr
        assert ticks.stdout.startswith("ticks [")

        status = subprocess.run(in_ns(NS_B, "-m", "sculptbot", "status", "--robot", robot, "--connect", ROUTER,
                                      "--listen", f"tcp/{ADDR_B}:0", "--no-shm"),
                                cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert status.returncode == 0, status.stdout + status.stderr
        services = {line.split()[0] for line in status.stdout.splitlines()[1:] if line.strip()}
        assert services == {"adder", "ticker", "custodian"}, status.stdout  # the custodian runs beside the router
    finally:
        for up in ups:
            if up.poll() is None:
                up.send_signal(signal.SIGTERM)  # (the launcher test stops with SIGINT)
        codes = [up.wait(60) if up.poll() is None else up.returncode for up in ups]
        for up in ups:
            stop(up)
        outputs = []
        for log in logs:
            log.seek(0)
            outputs.append(log.read())
            log.close()
    assert codes == [0, 0], outputs
    prefixes = [{line.split(" | ")[0].strip() for line in out.splitlines() if " | " in line} for out in outputs]
    assert prefixes == [{"up", "router", "custodian", "adder"}, {"up", "ticker"}], outputs
