"""`sculptbot up` and `sculptbot status` over real processes: restart after a kill, clean Ctrl-C, machine
selection, and a stopped (hung) service reported as STALE."""
from __future__ import annotations

import os
import signal
import socket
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
    # What this machine leaves to the others is said, and what no machine starts is called out.
    assert "not here: router (a), adder (a), unlabelled (no machine: it starts nowhere)" in out.stderr, out.stderr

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
    ("robot: a\x00\n", r"bad.yaml: not valid YAML: unacceptable character #x0000"),
    ("services:\n  - name: a/b\n    kind: adder\n", r"bad.yaml:2: services\[0\] \(a/b\).name: bad name 'a/b'"),
    ("services:\n  - {name: x, kind: camera, config: [1, 2]}\n", r"bad.yaml:2: services\[0\] \(x\).config: config must be a mapping"),
    # Endpoints are checked as `sculptbot run` checks them, not by every child crash-looping on them.
    ("bus: {connect: ['127.0.0.1:7618']}\nservices: [{kind: adder}]\n",
     r"bad.yaml:1: bus.connect: '127.0.0.1:7618' is not an endpoint: PROTOCOL/ADDRESS"),
    ("services: [{kind: adder}]\nrouter:\n  listen: [foo]\n", r"bad.yaml:3: router.listen: 'foo' is not an endpoint"),
    ("services: [{kind: adder}]\nrouter:\n  listen: [tcp/127.0.0.1:0]\n",
     r"bad.yaml:3: router.listen: tcp/127.0.0.1:0: the router needs a fixed port"),
    ("services: [{kind: adder}]\nrouter: tcp/127.0.0.1:99999\n", r"bad.yaml:2: router: .*port in 1..65535"),
    ("services: [{kind: adder}]\nbus: {connect: [tcp/127.0.0.1:0]}\n", r"bad.yaml:2: bus.connect: .*nothing can be"),
    ("services: [{kind: adder}]\nrouter: 7447\n", r"bad.yaml:2: router: expected a mapping"),
    ("services: [{kind: adder}]\nrouter: foo\n", r"bad.yaml:2: router: 'foo' is not an endpoint"),
    ("services: [{kind: adder}]\nmachines:\n  a: {connect: [x:1]}\n", r"bad.yaml:3: machines.a.connect: 'x:1' is not an"),
    # Every process of a machine listens on its listen endpoints: only port 0 lets them all.
    ("services: [{kind: adder}]\nmachines:\n  a:\n    listen: [tcp/127.0.0.1:7628]\n",
     r"bad.yaml:4: machines.a.listen: tcp/127.0.0.1:7628: every process of the machine listens there, so the "
     r"port must be 0 .*not 7628"),
    ("services: [{kind: adder}]\nbus: {listen: ['tcp/[::1]:7000?iface=lo']}\n", r"bad.yaml:2: bus.listen: .*not 7000"),
    # With a `machines:` section, a misspelt label would start its entry nowhere.
    ("machines: {lab-pc: {}}\nservices:\n  - {kind: adder, machine: [lab-pc, lab-pcc]}\n",
     r"bad.yaml:3: services\[0\] \(adder\).machine: unknown machine 'lab-pcc' \(known, from `machines:`: \['lab-pc'\]"),
    ("machines: {lab-pc: {}}\nrouter: {machine: labpc}\nservices: [{kind: adder}]\n",
     r"bad.yaml:2: router.machine: unknown machine 'labpc'"),
    ("machines: {lab-pc: {}}\ncustodian: {machine: labpc}\nservices: [{kind: adder}]\n",
     r"bad.yaml:2: custodian.machine: unknown machine 'labpc'"),
    # A config travels as JSON: what JSON cannot carry is refused naming the key, not by json.dumps.
    ("services:\n  - name: x\n    kind: adder\n    config:\n      since: 2020-01-01\n",
     r"bad.yaml:5: services\[0\] \(x\).config.since: a YAML date \(datetime.date\(2020, 1, 1\)\) cannot be passed"),
    ("services:\n  - {name: x, kind: adder, config: {topic: [a, !!binary aGVsbG8=]}}\n",
     r"bad.yaml:2: services\[0\] \(x\).config.topic\[1\]: a YAML bytes"),
    ("services:\n  - {name: x, kind: adder, config: {1: a}}\n", r"bad.yaml:2: services\[0\] \(x\).config: key 1 is not"),
    # An empty (or misindented) file would start a bare router.
    ("", r"bad.yaml: services: no services to start"),
    ("robot: r\nrouter: {listen: [tcp/127.0.0.1:7447]}\n", r"bad.yaml:1: services: no services to start"),
    # A bus flag the file sets itself, given again in args, would silently win (another namespace, mode...).
    ("services:\n  - {kind: adder, args: [--robot, other]}\n", r"bad.yaml:2: services\[0\] \(adder\).args: --robot is set by"),
    ("services:\n  - {kind: adder, args: [--rob=other]}\n", r"args: --robot is set by the file"),
    ("services:\n  - {kind: adder, args: [-mclient]}\n", r"args: --mode is set by the file"),
    # The watchdog: seconds, 0 for none.
    ("services:\n  - {kind: adder, watchdog_s: -1}\n", r"bad.yaml:2: services\[0\] \(adder\).watchdog_s: expected seconds from 0"),
    ("services:\n  - {kind: adder, watchdog_s: yes}\n", r"watchdog_s: expected seconds from 0 \(no watchdog\) to 86400, got True"),
    ("services:\n  - {kind: adder, watchdog_s: .nan}\n", r"watchdog_s: expected seconds"),
    # A real repeat is refused even beside a merge key.
    ("x-d: &d {kind: adder}\nservices:\n  - {<<: *d, name: b, name: c}\n", r"bad.yaml:3: key 'name' given twice"),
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
    assert ticker.watchdog_s == 60 and [e.watchdog_s for e in plan(doc) if e.name in ("router", "ticker")] == [0, 60]
    # A service's config keys are checked against its class (a camera's: its own and its backend's).
    from sculptbot.runtime.launch import check_services
    cams = validate({"services": [{"kind": "camera", "backend": "realsense", "config": {"serial": "1", "fps": 15}},
                                  {"kind": "camera", "name": "c2", "config": {"serial": "1"}}]})
    problems = check_services(cams)
    assert len(problems) == 1 and "'c2'" in problems[0] and "unknown config keys ['serial']" in problems[0], problems
    # A backend on the entry and another in its config: the entry's won without a word.
    with pytest.raises(LaunchError, match=r"backend is given twice: 'sim' here and 'realsense' in config; keep one"):
        validate({"services": [{"kind": "camera", "backend": "sim", "config": {"backend": "realsense"}}]})
    planner = validate({"services": [{"kind": "planner", "config": {"samples": 10, "options": {"samples": 20}}},
                                     {"kind": "planner", "name": "p2", "config": {"options": {"clusters": None}}}]})
    problems = check_services(planner)
    assert "samples is given twice: 10 and options.samples 20" in problems[0], problems
    assert "options ['clusters']: null is no value" in problems[1], problems


def _file(tmp_path, text: str, name: str = "cell.yaml"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return load_launch(str(path))


def test_with_machine_every_process_is_placed_and_every_label_known(tmp_path):
    names = lambda doc, m: [e.name for e in plan(doc, m)]
    # A router without `machine:` started nowhere with --machine, the custodian with it, silently.
    unplaced = _file(tmp_path, """
        machines: {lab-pc: {}, arm-pc: {}}
        services: [{kind: adder, machine: lab-pc}]
    """)
    assert names(unplaced, None) == ["router", "custodian", "adder"]  # one-host mode needs no labels
    with pytest.raises(LaunchError, match=r"cell.yaml:2: router: give `machine:` — which machine runs the router\?"):
        plan(unplaced, "lab-pc")
    # --machine must be a machine of the file; a misspelt one started nothing and said nothing.
    with pytest.raises(LaunchError, match=r"cell.yaml: machine 'lab-pcc' is not in the launch file \(known: "
                                          r"\['arm-pc', 'lab-pc'\]\)"):
        plan(unplaced, "lab-pcc")
    # Labels "*" only: every machine runs the same; any --machine is one of them (it was "known: []").
    anywhere = _file(tmp_path, """
        router: false
        custodian: false
        services: [{kind: adder, machine: "*"}]
    """)
    assert names(anywhere, "any-pc") == ["adder"] and names(anywhere, None) == ["adder"]
    with pytest.raises(LaunchError, match=r"--machine x: no entry of the file has a `machine:` label"):
        plan(_file(tmp_path, "router: false\nservices: [{kind: adder}]\n"), "x")


def test_the_custodian_can_be_placed_and_must_be_with_no_router(tmp_path):
    names = lambda doc, m: [e.name for e in plan(doc, m)]
    text = """
        router: false
        machines: {lab-pc: {}, arm-pc: {}}
        services:
          - {kind: adder, machine: lab-pc}
          - {kind: ticker, machine: arm-pc}
    """
    # `router: false` with --machine: no custodian anywhere, so restarted services lost their state silently.
    with pytest.raises(LaunchError, match=r"cell.yaml:2: custodian: with `router: false` and --machine, say which "
                                          r"machine runs the custodian .*`custodian: \{machine: NAME\}`"):
        plan(_file(tmp_path, text), "lab-pc")
    assert names(_file(tmp_path, text), None) == ["custodian", "adder", "ticker"]  # one-host mode: here
    placed = _file(tmp_path, textwrap.dedent(text) + "custodian: {machine: lab-pc}\n")
    assert names(placed, "lab-pc") == ["custodian", "adder"] and names(placed, "arm-pc") == ["ticker"]
    custodian = next(e for e in plan(placed, "lab-pc") if e.name == "custodian")
    assert custodian.cmd[3] == "custodian" and "--robot" in custodian.cmd
    none = _file(tmp_path, textwrap.dedent(text) + "custodian: false\n")
    assert names(none, "lab-pc") == ["adder"] and names(none, None) == ["adder", "ticker"]
    # With a router, `custodian.machine` moves it off the router's machine.
    moved = _file(tmp_path, """
        router: {machine: lab-pc}
        custodian: {machine: arm-pc}
        machines: {lab-pc: {}, arm-pc: {}}
        services: [{kind: adder, machine: lab-pc}]
    """)
    assert names(moved, "lab-pc") == ["router", "adder"] and names(moved, "arm-pc") == ["custodian"]


def test_yaml_merge_keys_may_override_what_they_merge(tmp_path):
    doc = _file(tmp_path, """
        x-defaults: &d {kind: ticker, restart: true, config: {period_s: 0.5}}
        services:
          - {<<: *d, name: t1}
          - {<<: *d, name: t2, restart: false}
          - &e {kind: adder, name: a1}
          - {<<: [*e, *d], name: a2}
    """)
    got = [(s.name, s.kind, s.restart, s.config) for s in doc.services]
    assert got == [("t1", "ticker", True, {"period_s": 0.5}), ("t2", "ticker", False, {"period_s": 0.5}),
                   ("a1", "adder", True, {}), ("a2", "adder", True, {"period_s": 0.5})]  # the first listed wins
    assert doc.services[1].where.endswith("cell.yaml:5")


def test_the_hardware_cell_is_whole_and_valid():
    from sculptbot.runtime.launch import check_services
    doc = load_launch(os.path.join(ROOT, "launch", "hardware.yaml"))
    vision = [e.name for e in plan(doc, "vision-pc")]
    assert vision == ["router", "custodian", "cam0", "cam1", "cam2", "cam3", "fusion", "model", "planner"]
    assert [e.name for e in plan(doc, "arm-pc")] == ["arm"]
    assert check_services(doc) == []   # every config key and value, its backends' included


def test_up_checks_configs_before_starting_anything(tmp_path):
    """Not only a dry run: a real `up` with a misspelt config key crash-looped the service forever."""
    path = tmp_path / "crash.yaml"
    path.write_text(f"robot: crash{os.getpid()}\nrouter: {{listen: [tcp/127.0.0.1:{free_port()}]}}\n"
                    "services:\n  - {name: a, kind: adder}\n  - {name: d, kind: doubler, config: {factr: 3}}\n")
    out = subprocess.run(sculptbot_cmd("up", str(path)), cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out.stderr
    assert f"{path}:5: service 'd': doubler: unknown config keys ['factr']" in out.stderr, out.stderr
    assert "started" not in out.stderr + out.stdout


def test_up_refuses_a_router_port_another_process_listens_on(tmp_path):
    """A second `up` of a running cell's file crash-looped its router while its services joined the first."""
    import socket
    with socket.socket() as owner:
        owner.bind(("127.0.0.1", 0))
        owner.listen()
        port = owner.getsockname()[1]
        path = tmp_path / "second.yaml"
        path.write_text(f"robot: second{os.getpid()}\nrouter: {{listen: [tcp/127.0.0.1:{port}]}}\n"
                        "services:\n  - {name: a, kind: adder}\n")
        out = subprocess.run(sculptbot_cmd("up", str(path)), cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out.stderr
    assert f"the router's port 127.0.0.1:{port} is in use: another `sculptbot up`" in out.stderr
    assert "started" not in out.stderr + out.stdout


SLOW_SUM = """
import sys, time
from sculptbot.interfaces import Numbers, Total
from sculptbot.runtime.bus import BusConfig
from sculptbot.runtime.ports import Endpoint
from sculptbot.runtime.service import Queryable, Service
from sculptbot.runtime.live import run_live
robot, endpoint = sys.argv[1:3]
class SlowSum(Service):
    kind = "slow-sum"
    def __init__(self):
        super().__init__(None, "slowsum")
        self.queryables = {"sum": Queryable(Endpoint("demo/slowsum", Numbers, Total), self.add)}
    def add(self, ctx, request):
        time.sleep(40)
        return Total(total=float(request.values.sum()), count=int(request.values.size))
sys.exit(run_live(SlowSum(), BusConfig(robot=robot, connect=[endpoint])))
"""

WAITER = """
import os, sys
import numpy as np
from sculptbot.interfaces import Numbers, Total
from sculptbot.runtime.bus import BusConfig
from sculptbot.runtime.example_services import Ticker
from sculptbot.runtime.live import run_live
marker, robot, endpoint = sys.argv[1:4]
class Waiter(Ticker):
    def on_tick(self, ctx):
        if not os.path.exists(marker):
            open(marker, "w").close()
            ctx.query("demo/slowsum", Numbers(values=np.ones(2)), Total, timeout=60)   # 40 s: waiting, not hung
sys.exit(run_live(Waiter(Ticker.Config(period_s=0.5, topic="demo/waiter"), name="waiter"),
                  BusConfig(robot=robot, connect=[endpoint])))
"""


def test_a_service_waiting_on_a_query_is_spared_until_it_is_stopped(tmp_path):
    """A handler waiting 40 s on another service's answer, with watchdog_s 2: spared while it waits (its
    query says so each second), killed soon after its process is stopped mid-wait."""
    import io
    import threading
    from sculptbot.runtime.launch import Entry, Supervisor
    port = free_port()
    robot = f"wait{os.getpid()}x{port}"
    endpoint = f"tcp/127.0.0.1:{port}"
    marker = tmp_path / "waiting"
    router = next(e for e in plan(validate({"robot": robot, "router": {"listen": [endpoint]}, "custodian": False,
                                            "services": [{"kind": "adder"}]})) if e.is_router)
    entries = [router, Entry("slowsum", [sys.executable, "-c", SLOW_SUM, robot, endpoint], watchdog_s=0),
               Entry("waiter", [sys.executable, "-c", WAITER, str(marker), robot, endpoint], watchdog_s=2)]
    log = io.StringIO()
    sup = Supervisor(entries, out=log, err=log)
    runner = threading.Thread(target=sup.run)
    runner.start()
    try:
        wait_for(marker.exists, 60, "the waiter to send its query")
        time.sleep(8)   # 2 s of watchdog and 3 of grace, passed more than once
        assert "waiter (pid" not in "".join(line for line in log.getvalue().splitlines(True) if "hung" in line), \
            log.getvalue()
        waiter = next(c for c in sup.children if c.entry.name == "waiter")
        os.killpg(waiter.proc.pid, signal.SIGSTOP)
        t0 = time.monotonic()
        wait_for(lambda: "waiter exited with code -9 (the watchdog's SIGKILL)" in log.getvalue(), 30,
                 "the watchdog to kill the waiter stopped mid-query")
        assert time.monotonic() - t0 < 15, log.getvalue()   # not the query's 60 s
    finally:
        sup.stop()
        runner.join(60)


def test_two_ups_of_one_robot_started_at_once_leave_one_running(tmp_path):
    """Both passed the router-port check and split the cell between them; now the second is refused at once."""
    from sculptbot.apps.commands.up import up_lock_path
    from sculptbot.runtime.output_lock import OutputLock
    robot = f"twice{os.getpid()}"
    path = tmp_path / "cell.yaml"
    path.write_text(f"robot: {robot}\nrouter: {{listen: [tcp/127.0.0.1:{free_port()}]}}\n"
                    "services:\n  - {name: a, kind: adder}\n")
    with OutputLock(up_lock_path(load_launch(str(path)), None), "sculptbot up cell.yaml"):
        out = subprocess.run(sculptbot_cmd("up", str(path)), cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out.stderr
    assert f"robot {robot!r} is already up on this host: sculptbot up cell.yaml (pid {os.getpid()}) runs it" \
        in out.stderr, out.stderr
    assert "started" not in out.stderr + out.stdout


def test_a_process_refusing_its_input_is_not_restarted():
    """Exit 2 (usage or config refused) is the same on every start: stop, say so, do not crash-loop."""
    import io
    import threading
    from sculptbot.runtime.launch import Entry, Supervisor
    log = io.StringIO()
    sup = Supervisor([Entry("refused", [sys.executable, "-c", "import sys; sys.exit(2)"])], out=log, err=log)
    result = []
    runner = threading.Thread(target=lambda: result.append(sup.run()))
    runner.start()
    runner.join(20)
    if runner.is_alive():
        sup.stop()
        runner.join(20)
    assert result == [1], log.getvalue()   # it ended by itself: every process done, one failed
    assert log.getvalue().count("started refused") == 1, log.getvalue()
    assert "refused exited with code 2 after" in log.getvalue() and "not restarting it" in log.getvalue()


def test_up_bounds_its_stop_timeout(capsys):
    from sculptbot.apps.cli import build_parser
    with pytest.raises(SystemExit):
        build_parser("up").parse_args(["up", "--stop-timeout", "-3"])
    assert "--stop-timeout: must be a number from 0 to 3600 s, got -3" in capsys.readouterr().err
    assert build_parser("up").parse_args(["up", "--stop-timeout", "0"]).stop_timeout == 0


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
def _ticker_and_adder_live(port: int, robot: str):
    """A bus on the router at `port`, once ticker and adder hold tokens: (bus, tokens, live(), the first live())."""
    wait_port(port, 30)
    bus = Bus(BusConfig(robot=robot, connect=[f"tcp/127.0.0.1:{port}"]))
    tokens = LiveTokens(bus)
    live = lambda: {s: i for s, i in tokens.current()}
    try:
        first = wait_for(lambda: (lambda l: l if {"ticker", "adder"} <= set(l) else None)(live()), 60,
                         "ticker and adder liveliness")
    except BaseException:
        bus.close()
        raise
    return bus, tokens, live, first


def test_up_restarts_killed_service_and_stops_cleanly(tmp_path):
    port = free_port()
    robot = f"up{os.getpid()}x{port}"
    launch = tmp_path / "launch.yaml"
    taken = socket.socket()   # a port another program holds (one the file's router holds is refused at load)
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    launch.write_text(textwrap.dedent(f"""
        robot: {robot}
        router: {{listen: [tcp/127.0.0.1:{port}]}}
        services:
          - {{name: ticker, kind: ticker, config: {{period_s: 0.2}}}}
          - {{name: adder, kind: adder}}
          # exits at once with code 1, every time: its extra listen endpoint is in use
          - {{name: crasher, kind: adder, args: [--listen, "tcp/127.0.0.1:{taken.getsockname()[1]}"]}}
    """))
    log = open(tmp_path / "up.log", "w+b")
    up = subprocess.Popen(sculptbot_cmd("up", str(launch)), cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
    bus = None
    try:
        bus, tokens, live, first = _ticker_and_adder_live(port, robot)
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
        taken.close()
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


PATIENT_TICKER = """
import os, sys, time
from sculptbot.runtime.bus import BusConfig
from sculptbot.runtime.example_services import Ticker
from sculptbot.runtime.live import run_live
done, robot, endpoint = sys.argv[1:4]
class Patient(Ticker):
    def on_tick(self, ctx):
        if not os.path.exists(done):   # once: a handler that says it will be long, then is
            ctx.busy(30)
            time.sleep(4)
            open(done, "w").close()
        super().on_tick(ctx)
sys.exit(run_live(Patient(Ticker.Config(period_s=0.2, topic="demo/patient"), name="patient"), BusConfig(robot=robot, connect=[endpoint])))
"""


STUCK_TICKER = """
import os, sys, time
from sculptbot.runtime.bus import BusConfig
from sculptbot.runtime.example_services import Ticker
from sculptbot.runtime.live import run_live
stuck, robot, endpoint = sys.argv[1:4]
class Stuck(Ticker):
    def on_tick(self, ctx):
        while os.path.exists(stuck):   # a deadlocked handler: the loop stops, zenoh's threads go on
            time.sleep(0.05)
        super().on_tick(ctx)
sys.exit(run_live(Stuck(Ticker.Config(period_s=0.2, topic="demo/stuck"), name="stuck"),
                  BusConfig(robot=robot, connect=[endpoint])))
"""


def test_up_restarts_a_hung_service_and_spares_a_slow_starter(tmp_path):
    """A stopped process (SIGSTOP) and a deadlocked handler (its session and token alive, its loop stuck)
    are killed by the watchdog and restarted; a service that takes longer than watchdog_s to start is not
    judged before it serves, nor one whose handler said it would be busy (Context.busy) for longer."""
    port = free_port()
    robot = f"wd{os.getpid()}x{port}"
    launch = tmp_path / "launch.yaml"
    slow = tmp_path / "slow_adder.py"   # an adder that spends 4 s starting (like a model loading its weights)
    slow.write_text("import time, sys; time.sleep(4); from sculptbot.apps.cli import main; sys.exit(main())\n")
    launch.write_text(textwrap.dedent(f"""
        robot: {robot}
        router: {{listen: [tcp/127.0.0.1:{port}]}}
        custodian: false
        services:
          - {{name: ticker, kind: ticker, config: {{period_s: 0.2}}, watchdog_s: 2}}
          - {{name: adder, kind: adder, watchdog_s: 2}}
    """))
    doc = load_launch(str(launch))
    entries = plan(doc)
    adder = next(e for e in entries if e.name == "adder")
    adder.cmd[1:3] = [str(slow)]   # python slow_adder.py run adder ... (instead of -m sculptbot)
    from sculptbot.runtime.launch import Entry
    done = tmp_path / "patient-done"
    entries.append(Entry("patient", [sys.executable, "-c", PATIENT_TICKER, str(done), robot, f"tcp/127.0.0.1:{port}"],
                         watchdog_s=2))
    stuck = tmp_path / "stuck"
    entries.append(Entry("stuck", [sys.executable, "-c", STUCK_TICKER, str(stuck), robot, f"tcp/127.0.0.1:{port}"],
                         watchdog_s=2))
    import io
    import threading
    from sculptbot.runtime.launch import Supervisor
    log = io.StringIO()
    sup = Supervisor(entries, out=log, err=log)
    runner = threading.Thread(target=sup.run)
    runner.start()
    bus = None
    try:
        bus, _tokens, live, first = _ticker_and_adder_live(port, robot)
        wait_for(lambda: "stuck" in live(), 60, "the stuck ticker's liveliness")
        stuck_first = live()["stuck"]
        stuck.touch()   # its next tick never returns
        wait_for(lambda: any(line.startswith("up") and "stuck (pid" in line and "hung; SIGKILL" in line
                             for line in log.getvalue().splitlines()), 30, "the watchdog to kill the deadlocked ticker")
        stuck.unlink()
        wait_for(lambda: live().get("stuck") not in (None, stuck_first), 60, "a new stuck-ticker instance")
        ticker = next(c for c in sup.children if c.entry.name == "ticker")
        os.killpg(ticker.proc.pid, signal.SIGSTOP)
        new = wait_for(lambda: (lambda l: l if l.get("ticker") not in (None, first["ticker"]) else None)(live()),
                       60, "a new ticker instance after the watchdog's kill")
        assert new["adder"] == first["adder"]   # the slow starter was left alone
        total = bus.query("demo/sum", Numbers(values=np.array([1.0, 2.5])), Total, timeout=10)
        assert total.total == 3.5
        wait_for(done.exists, 60, "the patient ticker's long handler to end")
        time.sleep(1.0)
    except AssertionError as exc:
        raise AssertionError(f"{exc}\n{log.getvalue()}") from None
    finally:
        if bus is not None:
            bus.close()
        sup.stop()
        runner.join(60)
    text = log.getvalue()
    assert "patient exited" not in text and text.count("started patient") == 1, text
    assert "stuck exited with code -9 (the watchdog's SIGKILL)" in text, text
    assert "ticker (pid" in text and "has sent no heartbeat for" in text and "hung; SIGKILL" in text, text
    assert "ticker exited with code -9 (the watchdog's SIGKILL)" in text, text
    assert "adder exited" not in text and text.count("started adder") == 1, text
    assert not any("adder" in line and "no heartbeat" in line for line in text.splitlines()), text
    assert not os.path.exists(sup.watchdog_dir)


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
from sculptbot.runtime.live import run_live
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


SPAWNS_FROM_A_THREAD = """
import os, sys, threading, time
from sculptbot.runtime.launch import popen_dying_with_parent
got = []
asker = threading.Thread(target=lambda: got.append(popen_dying_with_parent(
    [sys.executable, "-c", "import time; time.sleep(120)"], start_new_session=True)))
asker.start()
asker.join()
time.sleep(1.0)
print(got[0].pid, got[0].poll(), flush=True)   # its asking thread has ended: still running
os.kill(os.getpid(), 9)                         # and the process dies with no cleanup at all
"""


def test_a_child_started_from_a_worker_thread_outlives_the_thread_and_dies_with_the_process():
    """`collect`'s recorders are started in its per-cell threads; a SIGKILLed collect left them recording
    for ever (Linux's parent-death signal follows the thread that forked, not the process)."""
    proc = subprocess.run([sys.executable, "-c", SPAWNS_FROM_A_THREAD], capture_output=True, text=True, timeout=60,
                          cwd=ROOT)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    pid, poll = proc.stdout.split()
    assert poll == "None"
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            if psutil.Process(int(pid)).status() == psutil.STATUS_ZOMBIE:
                break
        except psutil.NoSuchProcess:
            break
        time.sleep(0.1)
    else:
        os.kill(int(pid), signal.SIGKILL)
        pytest.fail("the child outlived its parent's SIGKILL")


def test_a_router_on_loopback_that_other_machines_must_reach_is_warned_about(tmp_path):
    from sculptbot.runtime.launch import unreachable_router
    path = tmp_path / "lonely.yaml"
    path.write_text(MULTI.replace("tcp/0.0.0.0:7999", "tcp/127.0.0.1:7999"))
    assert "machine 'b' connects to tcp/10.0.0.1:7999, but the router listens on tcp/127.0.0.1:7999, loopback " \
           "only" in unreachable_router(load_launch(str(path)))
    path.write_text(MULTI)
    assert unreachable_router(load_launch(str(path))) is None     # listening on every address: reachable


@pytest.mark.parametrize("text, said", [
    ("services:\n  - {kind: adder, args: [--frobnicate]}\n", "{tmp}/cell.yaml:4: service 'adder': its command line is "
                                                             "refused: sculptbot: error: unrecognized arguments: --frobnicate"),
    ("bus: {config: /nonexistent.json5}\nservices: [{kind: adder}]\n", "{tmp}/cell.yaml:4: service 'adder': its "
     "command line is refused: sculptbot run: error: argument --config/-c: /nonexistent.json5: no such"),
    ("bus: {config: BAD}\nservices: [{kind: adder}]\n", "adder: --config {tmp}/bad.json5: zenoh cannot read it"),
    ("services:\n  - {kind: model, config: {weights: nope.pt}}\n", "config model weights 'nope.pt': no such file"),
    ("services:\n  - {kind: model, config: {threads: 99999999999}}\n", "threads must be at most 256")])
def test_what_every_start_would_refuse_is_refused_before_anything_starts(tmp_path, text, said):
    """A child refused at its start used to be found only after the others had started (or, exiting 1 on a
    missing weights file, was restarted for ever)."""
    (tmp_path / "bad.json5").write_text("{mode: ")
    path = tmp_path / "cell.yaml"
    path.write_text(f"robot: refused{os.getpid()}\nrouter: tcp/127.0.0.1:{free_port()}\n"
                    + text.replace("BAD", str(tmp_path / "bad.json5")))
    out = subprocess.run(sculptbot_cmd("up", str(path), "--dry-run"), cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 2 and said.replace("{tmp}", str(tmp_path)) in out.stderr, out.stderr
    assert not out.stdout   # no command line printed: nothing would start


def test_the_watchdog_folder_of_an_up_killed_outright_is_removed_by_the_next(tmp_path, monkeypatch):
    """`kill -9` of `up` skips its shutdown, which removes its watchdog folder; one was left per kill."""
    import tempfile

    from sculptbot.runtime import launch
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    gone = subprocess.Popen(["python3", "-c", "pass"])
    gone.wait(30)
    dead = tmp_path / f"{launch.WATCHDOG_DIR_PREFIX}{gone.pid}-abc"
    alive = tmp_path / f"{launch.WATCHDOG_DIR_PREFIX}{os.getpid()}-def"
    other = tmp_path / f"{launch.WATCHDOG_DIR_PREFIX}old-layout"
    for d in (dead, alive, other):
        d.mkdir()
    launch._remove_orphaned_watchdog_dirs()
    assert not dead.exists() and alive.exists() and other.exists()


def test_dry_run_refuses_what_fusion_cameras_model_and_arm_would_fail_on_at_start(tmp_path):
    """Each of these passed `up --dry-run` and failed once started (fusion, a sim camera, the model) or at
    the first grasp (the arm's limits); one `up --dry-run` now names each, exit 2, and prints no command."""
    (tmp_path / "list.yaml").write_text("- cam0\n- cam1\n")
    (tmp_path / "garbage.pt").write_bytes(b"not a torch file")
    path = tmp_path / "cell.yaml"
    path.write_text(textwrap.dedent(f"""\
        robot: dryrun{os.getpid()}
        router: tcp/127.0.0.1:{free_port()}
        services:
          - {{name: fusion, kind: fusion, config: {{calibration: {tmp_path / "list.yaml"}}}}}
          - {{name: cam9, kind: camera, backend: sim, config: {{name: cam9, trigger: true}}}}
          - {{name: cam0, kind: camera, backend: sim, config: {{name: cam0, pose_world_camera: [[1, 2], [3, 4]]}}}}
          - {{name: model, kind: model, config: {{weights: {tmp_path / "garbage.pt"}, device: tpu}}}}
          - {{name: model2, kind: model, config: {{weights: "dynamics_rim_w128.pt+"}}}}
          - {{name: arm, kind: arm, config: {{x_range: [0.63, 0.55]}}}}
          - {{name: arm2, kind: arm, config: {{topic: arm2, x_range: [0, 5], z_range: [-1, 1]}}}}
    """))
    out = subprocess.run(sculptbot_cmd("up", str(path), "--dry-run"), cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 2 and not out.stdout, out.stderr
    for said in (f"service 'fusion': fusion: config calibration {tmp_path / 'list.yaml'} must be a mapping",
                 "service 'cam9': camera: config name 'cam9': the sim camera has no default pose",
                 "service 'cam0': camera (SimCamera): config pose_world_camera must be",
                 "service 'model': model: config device 'tpu'",
                 "service 'model2': model: config weights 'dynamics_rim_w128.pt+': an empty name",
                 "service 'arm': arm: config x_range must be [low, high] with low < high",
                 "service 'arm2': arm: config the workspace (x_range, y_range, z_range + approach_height)"):
        assert said in out.stderr, (said, out.stderr)
