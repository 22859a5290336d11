"""`sculptbot up` and `sculptbot status` over real processes: restart after a kill, clean Ctrl-C, machine
selection, and a stopped (hung) service reported as STALE."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import psutil
import pytest

from sculptbot.runtime.bus import Bus, BusConfig
from sculptbot.runtime.launch import BACKOFF_START_S, LaunchError, load_launch, plan, validate
from sculptbot.interfaces import Heartbeat, Numbers, Total
from sculptbot.runtime.status import LiveTokens, status_rows
from tests.conftest import ROOT, free_port, sculptbot_cmd, stop, wait_port


def wait_for(predicate, timeout: float, what: str, every: float = 0.2):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(every)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def service_pids(up: psutil.Process) -> dict[str, int]:
    """name -> pid of `up`'s children (`run KIND --name NAME` or `router`)."""
    out = {}
    for p in up.children():
        try:
            cmd = p.cmdline()
        except psutil.NoSuchProcess:
            continue
        if "--name" in cmd:
            out[cmd[cmd.index("--name") + 1]] = p.pid
        elif "router" in cmd:
            out["router"] = p.pid
    return out


MULTI = textwrap.dedent("""
    robot: sel
    router: {listen: tcp/0.0.0.0:7999, machine: a}
    bus: {no_shm: true}
    machines:
      a: {listen: [tcp/10.0.0.1:0]}
      b: {connect: [tcp/10.0.0.1:7999]}
    services:
      - {name: adder, kind: adder, machine: a}
      - {name: ticker, kind: ticker, machine: b, backend: fake, config: {period_s: 0.2}, restart: false}
      - {name: everywhere, kind: doubler, machine: "*"}
      - {name: both, kind: doubler, machine: [a, b]}
      - {name: unlabelled, kind: adder}
""")


def test_machine_selection(tmp_path):
    path = tmp_path / "multi.yaml"
    path.write_text(MULTI)
    doc = load_launch(str(path))
    names = lambda m: [e.name for e in plan(doc, m)]
    # The custodian (retained state across restarts) runs beside the router.
    assert names(None) == ["router", "custodian", "adder", "ticker", "everywhere", "both", "unlabelled"]
    assert names("a") == ["router", "custodian", "adder", "everywhere", "both"]
    assert names("b") == ["ticker", "everywhere", "both"]
    with pytest.raises(LaunchError, match="not in the launch file"):
        plan(doc, "c")

    by_name = {e.name: e for e in plan(doc, "b")}
    ticker = by_name["ticker"].cmd
    assert ticker[ticker.index("--config-json") + 1] == '{"backend": "fake", "period_s": 0.2}'
    assert ticker[ticker.index("--connect") + 1] == "tcp/10.0.0.1:7999" and "--no-shm" in ticker
    assert not by_name["ticker"].restart and by_name["both"].restart
    router = plan(doc, "a")[0]
    assert router.is_router and router.ready == ("127.0.0.1", 7999)
    adder = plan(doc, "a")[2].cmd  # default connect: the file's router, wildcard -> loopback
    assert adder[adder.index("--connect") + 1] == "tcp/127.0.0.1:7999"
    assert adder[adder.index("--listen") + 1] == "tcp/10.0.0.1:0"
    one_host = plan(doc, None)[2].cmd  # one-host mode ignores `machines`
    assert one_host[one_host.index("--listen") + 1] == "tcp/127.0.0.1:0"

    out = subprocess.run(sculptbot_cmd("up", str(path), "--machine", "b", "--dry-run"), cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    # A dry run validates fully: a ticker has no backend (the command line above would fail at start).
    assert out.returncode == 2 and "unknown config keys ['backend']" in out.stderr, out.stderr
    path.write_text(MULTI.replace(" backend: fake,", ""))
    out = subprocess.run(sculptbot_cmd("up", str(path), "--machine", "b", "--dry-run"), cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert len(lines) == 3 and all(" run " in line for line in lines)
    assert "--name ticker" in lines[0]

    example = load_launch(os.path.join(ROOT, "launch", "example.yaml"))  # the shipped example stays valid
    assert [e.name for e in plan(example)] == ["router", "custodian", "ticker", "doubler", "adder"]
    assert [e.name for e in plan(example, "lab-pc")] == ["router", "custodian", "doubler", "adder"]
    assert [e.name for e in plan(example, "arm-pc")] == ["ticker"]

    with pytest.raises(LaunchError, match="bad name"):
        validate({"services": [{"kind": "adder", "name": "a/b"}]})
    bad = tmp_path / "bad.yaml"
    bad.write_text("services:\n  - {kind: adder, restrat: false}\n")
    out = subprocess.run(sculptbot_cmd("up", str(bad)), cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "restrat" in out.stderr


@pytest.mark.parametrize("text, message", [
    ("services:\n  - {kind: adder}\n  - kind: planner\n    restrat: false\n",
     r"bad.yaml:4: services\[1\] \(planner\)?.*unknown keys \['restrat'\]"),
    ("services:\n  - kind: adder\n    kind: planner\n", r"bad.yaml:3: key 'kind' given twice \(first on line 2\)"),
    ("services:\n  - {kind: adder}\n  - {kind: adder}\n",
     r"bad.yaml:3: services\[1\] \(adder\): two services named 'adder' \(the other at .*bad.yaml:2\)"),
    ("robot: cell1\nbus:\n  mode: peer\n  no_shm: yes please\n", r"bad.yaml:4: bus.no_shm: expected true or false"),
    ("machines:\n  a:\n    listen: [tcp/10.0.0.1:0]\n  b:\n    conect: [tcp/x:1]\n",
     r"bad.yaml:5: machines.b: unknown keys \['conect'\]"),
    ("services:\n  - {kind: adder\n", r"bad.yaml:3: not valid YAML"),
    ("services:\n  - name: a/b\n    kind: adder\n", r"bad.yaml:2: services\[0\] \(a/b\).name: bad name 'a/b'"),
    ("services:\n  - {name: x, kind: camera, config: [1, 2]}\n", r"bad.yaml:2: services\[0\] \(x\).config: config must be a mapping"),
])
def test_a_bad_launch_file_is_refused_naming_its_line(tmp_path, text, message):
    """The launch file is parsed into dataclasses (sculptbot/runtime/launch_file.py); every mistake names the
    file, the line and the entry."""
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(LaunchError, match=message):
        load_launch(str(path))


def test_a_launch_file_parses_into_dataclasses(tmp_path):
    from sculptbot.runtime.launch_file import BusSettings, LaunchFile, RouterSpec, ServiceSpec
    path = tmp_path / "multi.yaml"
    path.write_text(MULTI)
    doc = load_launch(str(path))
    assert isinstance(doc, LaunchFile) and doc.robot == "sel"
    assert doc.router == RouterSpec(listen=("tcp/0.0.0.0:7999",), machines=("a",))
    assert doc.machines["b"] == BusSettings(connect=("tcp/10.0.0.1:7999",))
    assert doc.machines["b"].over(doc.bus) == BusSettings(connect=("tcp/10.0.0.1:7999",), no_shm=True)
    ticker = doc.services[1]
    assert isinstance(ticker, ServiceSpec) and (ticker.name, ticker.kind, ticker.backend) == ("ticker", "ticker", "fake")
    assert ticker.full_config() == {"period_s": 0.2, "backend": "fake"} and not ticker.restart
    assert ticker.where == f"{path}:10" and doc.services[3].machines == ("a", "b")
    # A service's config keys are checked against its class (a camera's: its own and its backend's).
    from sculptbot.runtime.launch import check_services
    cams = validate({"services": [{"kind": "camera", "backend": "realsense", "config": {"serial": "1", "fps": 15}},
                                  {"kind": "camera", "name": "c2", "config": {"serial": "1"}}]})
    problems = check_services(cams)
    assert len(problems) == 1 and "'c2'" in problems[0] and "unknown config keys ['serial']" in problems[0], problems


def test_status_rows_flags_stale_and_tokenless():
    hb = lambda s, state="running", period=1.0: Heartbeat(service=s, instance="i", kind="k", state=state,
                                                          period_s=period, handled=3, errors=1, last_error="x")
    rows = status_rows(
        tokens=[("ok", "i"), ("hung", "i"), ("silent", "i"), ("slow", "i")],
        heartbeats={("ok", "i"): (hb("ok"), 0.4), ("hung", "i"): (hb("hung"), 3.5),
                    ("slow", "i"): (hb("slow", period=5.0), 3.5), ("leaving", "i"): (hb("leaving", "stopping"), 0.1),
                    ("sick", "i"): (Heartbeat(service="sick", instance="i", kind="k", state="degraded",
                                              details={"camera": "no frames for 2.1 s"}), 0.2)},
        listened_s=3.0)
    flags = {r.service: r.flag for r in rows}
    assert flags == {"ok": "", "hung": "STALE", "silent": "STALE", "slow": "", "leaving": "NO TOKEN",
                     "sick": "NO TOKEN"}
    assert next(r for r in rows if r.service == "sick").last_error == "camera: no frames for 2.1 s"
    ok = next(r for r in rows if r.service == "ok")
    assert (ok.state, ok.handled, ok.errors, ok.live) == ("running", 3, 1, True)
    assert "no heartbeat in 3.0 s" in next(r for r in rows if r.service == "silent").last_error


@pytest.mark.slow
def test_up_restarts_killed_service_and_stops_cleanly(tmp_path):
    port = free_port()
    robot = f"up{os.getpid()}x{port}"
    launch = tmp_path / "launch.yaml"
    launch.write_text(textwrap.dedent(f"""
        robot: {robot}
        router: {{listen: [tcp/127.0.0.1:{port}]}}
        services:
          - {{name: ticker, kind: ticker, config: {{period_s: 0.2}}}}
          - {{name: adder, kind: adder}}
          - {{name: crasher, kind: adder, config: {{no_such_key: 1}}}}  # exits at once, every time
    """))
    log = open(tmp_path / "up.log", "w+b")
    up = subprocess.Popen(sculptbot_cmd("up", str(launch)), cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
    bus = None
    try:
        wait_port(port, 30)
        bus = Bus(BusConfig(robot=robot, connect=[f"tcp/127.0.0.1:{port}"]))
        tokens = LiveTokens(bus)
        live = lambda: {s: i for s, i in tokens.current()}
        first = wait_for(lambda: (lambda l: l if {"ticker", "adder"} <= set(l) else None)(live()), 60,
                         "ticker and adder liveliness")
        proc = psutil.Process(up.pid)
        pids = wait_for(lambda: (lambda p: p if {"router", "ticker", "adder"} <= set(p) else None)(
            service_pids(proc)), 30, "three children")
        all_pids = set(pids.values())

        os.kill(pids["ticker"], signal.SIGKILL)
        new = wait_for(lambda: (lambda l: l if l.get("ticker") not in (None, first["ticker"]) else None)(live()),
                       30 + BACKOFF_START_S, "a new ticker instance")
        assert new["adder"] == first["adder"]  # the others were left alone
        new_pid = service_pids(proc)["ticker"]
        assert new_pid != pids["ticker"]
        all_pids |= set(service_pids(proc).values())
        total = bus.query("demo/sum", Numbers(values=np.array([1.0, 2.5])), Total, timeout=10)
        assert total.total == 3.5

        log_text = lambda: (log.flush(), open(log.name, errors="replace").read())[1]
        wait_for(lambda: log_text().count("crasher exited") >= 3, 90, "three crasher exits")
        up.send_signal(signal.SIGINT)
        assert up.wait(60) == 0
        gone = lambda: not any(psutil.pid_exists(p) and psutil.Process(p).status() != psutil.STATUS_ZOMBIE
                               for p in all_pids)
        wait_for(gone, 10, "every child to exit")
        wait_for(lambda: not tokens.current(), 10, "liveliness tokens to vanish")
    finally:
        if bus is not None:
            bus.close()
        stop(up)
        log.seek(0)
        output = log.read().decode(errors="replace")
        log.close()
    assert "ticker exited with code -9" in output
    delays = [line.rsplit("restarting in ", 1)[1] for line in output.splitlines()
              if line.split(" | ")[0].strip() == "up" and "crasher exited" in line]
    assert delays[:3] == ["0.5 s", "1 s", "2 s"], output  # exponential backoff for a crash loop
    by_child = [line.split(" | ", 1) for line in output.splitlines() if " | " in line]
    assert any(name.strip() == "ticker" and "serving as" in text for name, text in by_child)  # prefixed lines
    assert {name.strip() for name, _ in by_child} == {"up", "router", "custodian", "ticker", "adder", "crasher"}


def test_children_die_with_a_killed_launcher(tmp_path):
    """Even SIGKILL of `up` (no chance to clean up) leaves no orphans: children get a parent-death signal."""
    launch = tmp_path / "launch.yaml"
    launch.write_text(f"robot: orphan{os.getpid()}\nrouter: tcp/127.0.0.1:{free_port()}\nservices: [{{kind: adder}}]\n")
    up = subprocess.Popen(sculptbot_cmd("up", str(launch)), cwd=ROOT, stdout=subprocess.DEVNULL,
                          stderr=subprocess.DEVNULL)
    try:
        pids = wait_for(lambda: (lambda p: p if len(p) == 2 else None)(service_pids(psutil.Process(up.pid))), 60,
                        "router and adder")
        up.kill()
        up.wait(10)
        alive = lambda: [p for p in pids.values() if psutil.pid_exists(p)
                         and psutil.Process(p).status() != psutil.STATUS_ZOMBIE]
        wait_for(lambda: not alive(), 30, "the children of a killed `up` to exit")
    finally:
        stop(up)



@pytest.mark.parametrize("how", ["SIGTERM", "SIGKILL"])
def test_a_stopped_sculpt_leaves_no_cell_running(tmp_path, how):
    """`sculpt --launch` stopped while it waits for the cell it launched: SIGTERM (`timeout`, `kill`) runs its
    cleanup as Ctrl-C does (exit 143, the cell stopped in order); SIGKILL leaves it no cleanup, and the cell
    still goes (parent-death signal). Before, both left `up` and its services running with no parent."""
    launch = tmp_path / "launch.yaml"
    launch.write_text(f"robot: stopped{how}{os.getpid()}\nrouter: tcp/127.0.0.1:{free_port()}\n"
                      "services: [{kind: adder}]\n")
    sculpt = subprocess.Popen(sculptbot_cmd("sculpt", "--target", "line", "--launch", str(launch), "--no-check",
                                            "--out", str(tmp_path)),
                              cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        def launched():
            return next((p for p in psutil.Process(sculpt.pid).children() if "up" in p.cmdline()), None)
        up = wait_for(launched, 60, "the `up` that sculpt launched")
        cell = wait_for(lambda: (lambda p: p if len(p) == 2 else None)(service_pids(up)), 60, "router and adder")
        pids = [up.pid, *cell.values()]
        sculpt.send_signal(getattr(signal, how))
        rc = sculpt.wait(90)
        alive = lambda: [p for p in pids if psutil.pid_exists(p)   # noqa: E731
                         and psutil.Process(p).status() != psutil.STATUS_ZOMBIE]
        wait_for(lambda: not alive(), 60, f"the cell of a sculpt stopped by {how} to exit")
        if how == "SIGTERM":
            assert rc == 143 and "sculptbot sculpt: terminated (SIGTERM)" in sculpt.stderr.read()
        else:
            assert rc == -signal.SIGKILL
    finally:
        stop(sculpt)

# A ticker whose tick handler hangs while HANG exists (a handler stuck in a long call). Its zenoh threads keep
# running, so its liveliness token stays while its heartbeats stop. (SIGSTOP is no model of a hang here: a
# stopped process answers no liveliness query, so zenoh 1.10 reports its token as gone.)
HANGING_TICKER = """
import os, sys, time
from sculptbot.runtime.bus import BusConfig
from sculptbot.runtime.example_services import Ticker
from sculptbot.runtime.service import run_live
hang, robot, endpoint = sys.argv[1:4]
class Hanging(Ticker):
    def on_tick(self, ctx):
        while os.path.exists(hang):
            time.sleep(0.01)
        super().on_tick(ctx)
sys.exit(run_live(Hanging(Ticker.Config(period_s=0.2), name="frozen"), BusConfig(robot=robot, connect=[endpoint])))
"""


def test_status_reports_a_hung_service_as_stale(router, tmp_path):
    hang = tmp_path / "hang"
    ticker = subprocess.Popen([sys.executable, "-c", HANGING_TICKER, str(hang), router.robot, router.connect[0]],
                              cwd=ROOT)
    status = lambda: subprocess.run(sculptbot_cmd("status", "--timeout", "1.5", *router.to_args()), cwd=ROOT,
                                    capture_output=True, text=True, timeout=60)
    try:
        with Bus(router) as bus:
            wait_for(LiveTokens(bus).current, 60, "the ticker's liveliness token")
        ok = status()
        assert ok.returncode == 0, ok.stdout + ok.stderr
        assert "frozen" in ok.stdout and "running" in ok.stdout and "STALE" not in ok.stdout

        hang.touch()
        stale = status()
        assert stale.returncode == 1, stale.stdout + stale.stderr
        row = next(line for line in stale.stdout.splitlines() if line.startswith("frozen"))
        assert "STALE" in row and "no heartbeat" in row

        hang.unlink()
        again = wait_for(lambda: (lambda r: r if r.returncode == 0 else None)(status()), 60,
                         "status to be clean once the loop runs again")
        assert "frozen" in again.stdout and "STALE" not in again.stdout
    finally:
        hang.unlink(missing_ok=True)
        stop(ticker)


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))
