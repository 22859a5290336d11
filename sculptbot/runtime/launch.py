"""`sculptbot up`: start a robot's services from a YAML launch file, one OS process each, and keep them up.

Launch file (see launch/example.yaml):

    robot: cell1                       # namespace: keys are sculptbot/cell1/...
    router:                            # started first; `router: false` when one runs elsewhere
      listen: [tcp/127.0.0.1:7447]     # default; a string is shorthand for one endpoint
      machine: lab-pc                  # optional: only `up --machine lab-pc` starts it
    bus: {no_shm: false}               # bus settings for every process (one-host mode uses only these)
    machines:                          # per-machine bus settings, merged over `bus` by `up --machine NAME`
      lab-pc: {listen: [tcp/10.0.0.2:0]}
      arm-pc: {connect: [tcp/10.0.0.2:7447], listen: [tcp/10.0.0.3:0], no_shm: true}
    services:
      - name: ticker                   # unique; also the service's name on the bus (default: the kind)
        kind: ticker                   # see `sculptbot run --list`
        backend: sim                   # optional: passed as config key "backend"
        config: {period_s: 0.1}        # optional: passed as --config-json
        machine: arm-pc                # optional: a label, a list of labels, or "*" (every machine)
        restart: true                  # default: restart whenever it exits (any code), with backoff
        args: [--listen, tcp/0.0.0.0:0]  # optional extra flags for `sculptbot run`

Bus settings (in `bus`, `machines.NAME`): mode, connect, listen, config (a zenoh JSON5 file), no_shm,
multicast_scouting. When no connect is given, processes connect to the router of this file (a wildcard
listen address becomes 127.0.0.1), or to tcp/127.0.0.1:7447 with `router: false`.

With the router `up` starts the custodian (custodian.py), which keeps the services' retained state (the
planner's choice, the world's clay) so that a restarted service carries on where it was.

Restarts: 0.5 s after the first exit, doubling to 30 s while it keeps failing; back to 0.5 s once it has run
30 s. Ctrl-C / SIGTERM stops services (SIGTERM, then SIGKILL after --stop-timeout), then the router; exit 0.
Children get SIGTERM if `up` itself dies (Linux parent-death signal), so nothing is orphaned.

Machine selection:
- `sculptbot up FILE` (no --machine): one-host mode. Every entry and the router start here, with the
  top-level `bus` settings only (`machines` is ignored): a whole deployment on one PC, e.g. in simulation.
- `sculptbot up FILE --machine NAME`: only entries labelled NAME (or "*"), and the router if its machine is
  NAME, with `bus` + `machines.NAME` settings. Entries without a label are NOT started: a service started
  twice (two arm drivers, two answers to one query) is a silent bug, a missing one is loud (`sculptbot
  status`, query timeouts). Label every entry of a multi-machine file.
"""
from __future__ import annotations

import ctypes
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field

import yaml

from sculptbot.runtime.bus import DEFAULT_ROUTER, BusConfig

SERVICE_KEYS = {"name", "kind", "backend", "config", "machine", "restart", "args"}
ROUTER_KEYS = {"listen", "connect", "machine", "restart", "config"}
BUS_KEYS = {"mode", "connect", "listen", "config", "no_shm", "multicast_scouting"}
TOP_KEYS = {"robot", "router", "bus", "machines", "services"}

NAME = re.compile(r"[A-Za-z0-9_.-]+")
RESERVED = {"router", "up", "custodian"}  # the names `up` prefixes its own, the router's and the custodian's lines with

BACKOFF_START_S, BACKOFF_MAX_S, BACKOFF_RESET_AFTER_S = 0.5, 30.0, 30.0


class LaunchError(ValueError):
    """A launch file that cannot be started as written."""


@dataclass
class Entry:
    """One process to run."""
    name: str
    cmd: list[str]
    restart: bool = True
    is_router: bool = False
    ready: tuple[str, int] | None = None  # (host, port) to wait for before starting the others
    kind: str = ""


# ----------------------------------------------------------------------------------------- launch file

def _as_list(value, what: str) -> list[str]:
    if value is None:
        return []
    if isinstance(value, str):
        return [value]
    if isinstance(value, list) and all(isinstance(v, str) for v in value):
        return value
    raise LaunchError(f"{what}: expected a string or a list of strings, got {value!r}")


def _check_keys(d, allowed: set, what: str) -> dict:
    if not isinstance(d, dict):
        raise LaunchError(f"{what}: expected a mapping, got {type(d).__name__}")
    unknown = set(d) - allowed
    if unknown:
        raise LaunchError(f"{what}: unknown keys {sorted(unknown)} (known: {sorted(allowed)})")
    return d


def load_launch(path: str) -> dict:
    with open(path) as f:
        doc = yaml.safe_load(f) or {}
    return validate(doc, where=path)


def validate(doc: dict, where: str = "launch file") -> dict:
    _check_keys(doc, TOP_KEYS, where)
    router = doc.get("router", {})
    if router is None or router is True:
        router = {}
    if isinstance(router, str):
        router = {"listen": [router]}
    if router is not False:
        _check_keys(router, ROUTER_KEYS, f"{where}: router")
    _check_keys(doc.get("bus") or {}, BUS_KEYS, f"{where}: bus")
    machines = doc.get("machines") or {}
    if not isinstance(machines, dict):
        raise LaunchError(f"{where}: machines must be a mapping of machine name -> bus settings")
    for name, m in machines.items():
        _check_keys(m or {}, BUS_KEYS, f"{where}: machines.{name}")
    services = doc.get("services") or []
    if not isinstance(services, list):
        raise LaunchError(f"{where}: services must be a list")
    seen = set()
    for i, s in enumerate(services):
        _check_keys(s, SERVICE_KEYS, f"{where}: services[{i}]")
        if "kind" not in s:
            raise LaunchError(f"{where}: services[{i}] has no kind")
        name = s.setdefault("name", s["kind"])
        if not isinstance(name, str) or not NAME.fullmatch(name) or name in RESERVED:
            raise LaunchError(f"{where}: services[{i}]: bad name {name!r} (letters, digits, _ . -; not "
                              f"{' or '.join(sorted(RESERVED))}); it is part of the service's keys")
        if name in seen:
            raise LaunchError(f"{where}: two services named {name!r}")
        seen.add(name)
        if not isinstance(s.get("config") or {}, dict):
            raise LaunchError(f"{where}: services[{i}] ({name}): config must be a mapping")
    return {"robot": str(doc.get("robot", "default")), "router": router, "bus": doc.get("bus") or {},
            "machines": machines, "services": services}


def _runs_on(label, machine: str | None) -> bool:
    if machine is None:
        return True
    return machine in _as_list(label, "machine") or "*" in _as_list(label, "machine")


def _connectable(endpoint: str) -> str:
    """A router listening on a wildcard address is reached on loopback from its own machine."""
    return endpoint.replace("/0.0.0.0:", "/127.0.0.1:").replace("/[::]:", "/[::1]:")


def tcp_address(endpoint: str) -> tuple[str, int] | None:
    """("10.0.0.2", 7447) for "tcp/10.0.0.2:7447" (metadata after ? or # ignored); None for other protocols."""
    proto, _, addr = _connectable(endpoint).partition("/")
    if proto != "tcp":
        return None
    addr = addr.split("?")[0].split("#")[0]
    host, _, port = addr.rpartition(":")
    try:
        return host.strip("[]"), int(port)
    except ValueError:
        return None


def bus_config(doc: dict, machine: str | None) -> BusConfig:
    settings = dict(doc["bus"])
    if machine is not None:
        settings.update(doc["machines"].get(machine) or {})
    router = doc["router"]
    default_connect = ([_connectable(e) for e in _as_list(router.get("listen"), "router.listen") or [DEFAULT_ROUTER]]
                       if router is not False else [DEFAULT_ROUTER])
    cfg = BusConfig(robot=doc["robot"], mode=settings.get("mode", "peer"),
                    connect=_as_list(settings.get("connect"), "connect") or default_connect,
                    config_file=settings.get("config"),
                    multicast_scouting=bool(settings.get("multicast_scouting", False)),
                    shared_memory=False if settings.get("no_shm") else None)
    if settings.get("listen") is not None:
        cfg.listen = _as_list(settings["listen"], "listen")
    return cfg


def plan(doc: dict, machine: str | None = None, python: str = sys.executable) -> list[Entry]:
    """The processes `up` starts for `machine` (None: everything, one-host mode), router first."""
    if machine is not None:
        known = set(doc["machines"]) | {m for s in doc["services"] for m in _as_list(s.get("machine"), "machine")}
        if doc["router"] is not False:
            known |= set(_as_list(doc["router"].get("machine"), "router.machine"))
        known.discard("*")
        if machine not in known:
            raise LaunchError(f"machine {machine!r} is not in the launch file (known: {sorted(known)})")
    cfg = bus_config(doc, machine)
    base = [python, "-m", "sculptbot"]
    entries = []
    router = doc["router"]
    if router is not False and _runs_on(router.get("machine"), machine):
        listen = _as_list(router.get("listen"), "router.listen") or [DEFAULT_ROUTER]
        cmd = base + ["router"]
        for e in listen:
            cmd += ["--listen", e]
        for e in _as_list(router.get("connect"), "router.connect"):
            cmd += ["--connect", e]
        if router.get("config"):
            cmd += ["--config", router["config"]]
        if cfg.shared_memory is False:
            cmd.append("--no-shm")
        entries.append(Entry("router", cmd, bool(router.get("restart", True)), is_router=True,
                             ready=next(filter(None, map(tcp_address, listen)), None), kind="router"))
    if (router is not False and _runs_on(router.get("machine"), machine)) or (router is False and machine is None):
        # Keeps the services' retained state across their restarts (custodian.py): beside the router.
        entries.append(Entry("custodian", base + ["custodian"] + cfg.to_args(), True, kind="custodian"))
    for s in doc["services"]:
        if not _runs_on(s.get("machine"), machine):
            continue  # with --machine, unlabelled entries are skipped too (see the module docstring)
        config = dict(s.get("config") or {})
        if s.get("backend") is not None:
            config["backend"] = s["backend"]
        cmd = base + ["run", s["kind"], "--name", s["name"]]
        if config:
            cmd += ["--config-json", json.dumps(config, sort_keys=True)]
        cmd += cfg.to_args() + [str(a) for a in _as_list(s.get("args"), f"{s['name']}.args")]
        entries.append(Entry(s["name"], cmd, bool(s.get("restart", True)), kind=s["kind"]))
    return entries


# ----------------------------------------------------------------------------------------- supervisor

def _die_with_parent():
    """Runs in the child between fork and exec: SIGTERM it if `up` dies, even by SIGKILL (no orphans)."""
    _prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


try:
    _prctl = ctypes.CDLL(None, use_errno=True).prctl  # resolved here: nothing may be loaded after fork
except (OSError, AttributeError):  # not Linux: no parent-death signal, shutdown still stops children
    _prctl = None


class Output:
    """Writes children's lines, prefixed with their name, without interleaving within a line."""

    def __init__(self, width: int, out=None, err=None):
        self.width, self.lock = width, threading.Lock()
        self.out, self.err = out or sys.stdout, err or sys.stderr

    def line(self, name: str, text: str, stream=None) -> None:
        with self.lock:
            stream = stream or self.out
            stream.write(f"{name:<{self.width}} | {text}\n")
            stream.flush()

    def pump(self, name: str, pipe, stream) -> threading.Thread:
        def run():
            with pipe:
                for raw in iter(pipe.readline, b""):
                    self.line(name, raw.decode(errors="replace").rstrip("\r\n"), stream)
        t = threading.Thread(target=run, name=f"pipe-{name}", daemon=True)
        t.start()
        return t


@dataclass
class Child:
    entry: Entry
    proc: subprocess.Popen | None = None
    started_at: float = 0.0
    next_start: float = 0.0
    backoff: float = BACKOFF_START_S
    starts: int = 0
    done: bool = False  # exited and will not be restarted
    returncode: int | None = None
    threads: list = field(default_factory=list)


class Supervisor:
    """Starts the entries (router first, waiting until it listens), restarts the ones that exit, and on
    stop() terminates services, then the router: SIGTERM, wait, SIGKILL."""

    def __init__(self, entries: list[Entry], stop_timeout: float = 5.0, out=None, err=None):
        self.children = [Child(e) for e in entries]
        self.stop_timeout = stop_timeout
        self.io = Output(max([len(e.name) for e in entries] + [2]), out, err)
        self.stop_event = threading.Event()

    def say(self, text: str) -> None:
        self.io.line("up", text, self.io.err)

    def _spawn(self, c: Child) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1")  # children's lines reach us as they are written
        c.starts += 1
        c.started_at = time.monotonic()
        try:
            # Own process group: a terminal's Ctrl-C reaches `up` only, which stops children in order.
            c.proc = subprocess.Popen(c.entry.cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                      stderr=subprocess.PIPE, env=env, process_group=0,
                                      preexec_fn=_die_with_parent if _prctl else None)
        except OSError as exc:
            self.say(f"cannot start {c.entry.name}: {exc}")
            c.proc = None
            self._exited(c, 127)
            return
        c.threads = [self.io.pump(c.entry.name, c.proc.stdout, self.io.out),
                     self.io.pump(c.entry.name, c.proc.stderr, self.io.err)]
        self.say(f"started {c.entry.name} (pid {c.proc.pid})" + (f", restart {c.starts - 1}" if c.starts > 1 else ""))

    def _wait_ready(self, c: Child, timeout: float = 15.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not self.stop_event.is_set():
            if c.proc is None or c.proc.poll() is not None:
                return  # the main loop reports and restarts it
            with socket.socket() as s:
                s.settimeout(0.5)
                if s.connect_ex(c.entry.ready) == 0:
                    return
            time.sleep(0.05)
        if not self.stop_event.is_set():
            self.say(f"{c.entry.name} is not listening on {c.entry.ready[0]}:{c.entry.ready[1]} after {timeout} s")

    def _exited(self, c: Child, code: int) -> None:
        ran = time.monotonic() - c.started_at
        c.returncode = code
        if not c.entry.restart:
            c.done = True
            self.say(f"{c.entry.name} exited with code {code} after {ran:.1f} s (restart: false)")
            return
        if ran >= BACKOFF_RESET_AFTER_S:
            c.backoff = BACKOFF_START_S  # it had been healthy: this is a new failure, not a crash loop
        c.next_start = time.monotonic() + c.backoff
        self.say(f"{c.entry.name} exited with code {code} after {ran:.1f} s; restarting in {c.backoff:g} s")
        c.backoff = min(c.backoff * 2, BACKOFF_MAX_S)

    def run(self) -> int:
        """Until stop() (or every child has exited for good). 0 after a stop, else 1 if any child failed."""
        try:
            for c in self.children:
                if self.stop_event.is_set():
                    break
                self._spawn(c)
                if c.entry.ready and c.proc is not None:
                    self._wait_ready(c)
            while not self.stop_event.wait(0.1):
                now = time.monotonic()
                for c in self.children:
                    if c.done:
                        continue
                    if c.proc is not None and c.proc.poll() is not None:
                        code = c.proc.returncode
                        c.proc = None
                        self._exited(c, code)
                    elif c.proc is None and now >= c.next_start:
                        self._spawn(c)
                if all(c.done for c in self.children):
                    self.say("every process has exited and none restarts")
                    return 0 if all(c.returncode == 0 for c in self.children) else 1
            return 0
        finally:
            self._shutdown()

    def stop(self) -> None:
        self.stop_event.set()

    def _shutdown(self) -> None:
        services = [c for c in self.children if not c.entry.is_router]
        routers = [c for c in self.children if c.entry.is_router]
        for group in (services, routers):  # the router last: services say goodbye through it
            running = [c for c in group if c.proc is not None and c.proc.poll() is None]
            for c in running:
                self._signal(c, signal.SIGTERM)
            deadline = time.monotonic() + self.stop_timeout
            for c in running:
                try:
                    c.proc.wait(max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    self.say(f"{c.entry.name} did not stop within {self.stop_timeout} s: SIGKILL")
                    self._signal(c, signal.SIGKILL)
                    c.proc.wait()
        for c in self.children:
            for t in c.threads:
                t.join(2.0)
        self.say("stopped")

    @staticmethod
    def _signal(c: Child, sig: int) -> None:
        try:
            os.killpg(c.proc.pid, sig)  # the whole group: a service's own helpers go too
        except ProcessLookupError:
            pass


# ----------------------------------------------------------------------------------------- command



def check_services(doc: dict, names: set[str] | None = None, configs: bool = True) -> list[str]:
    """What `validate` cannot see from the file alone: every kind installed, every config key one its
    service's Config has (the service classes are imported; their SDKs load only when they start).
    names: only these services (those this machine starts)."""
    import dataclasses

    from sculptbot.runtime.service import service_kinds
    kinds, problems = service_kinds(), []
    for s in doc["services"]:
        if names is not None and s["name"] not in names:
            continue
        if s["kind"] not in kinds:
            problems.append(f"service {s['name']!r}: unknown kind {s['kind']!r}; installed: {sorted(kinds)}")
            continue
        if not configs:
            continue
        cls = kinds[s["kind"]].load()
        config_cls = getattr(cls, "Config", None)
        if config_cls is None or not dataclasses.is_dataclass(config_cls):
            continue
        known = {f.name for f in dataclasses.fields(config_cls)}
        config = dict(s.get("config") or {})
        if s.get("backend") is not None:
            config["backend"] = s["backend"]
        unknown = sorted(set(config) - known)
        if unknown:
            problems.append(f"service {s['name']!r} ({s['kind']}): unknown config keys {unknown}; "
                            f"{s['kind']} takes {sorted(known)}")
    return problems
