"""`sculptbot up`: start a robot's services from a YAML launch file, one OS process each, and keep them up.

Launch file (see launch/example.yaml):

    robot: cell1                       # namespace: keys are sculptbot/cell1/...
    router:                            # started first; `router: false` when one runs elsewhere
      listen: [tcp/127.0.0.1:7447]     # default; a string is shorthand for one endpoint
      machine: lab-pc                  # needed with --machine: only `up --machine lab-pc` starts it
    custodian: {machine: lab-pc}       # optional: default beside the router; `custodian: false`: none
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
        restart: true                  # default: restart whenever it exits (any code but 2), with backoff
        watchdog_s: 60                 # default: killed and restarted after 60 s without a heartbeat (0: never)
        args: [--listen, tcp/0.0.0.0:0]  # optional extra flags for `sculptbot run` (not those the file sets)
    x-defaults: &d {kind: ticker}      # top-level keys starting with x- are ignored: anchors for `<<: *d`

The file is parsed into dataclasses by launch_file.py (LaunchFile, ServiceSpec, RouterSpec, BusSettings); a
mistake is refused before anything starts, naming the file, line and entry (`mycell.yaml:14: services[2] (cam0):
unknown keys ['srial']`); endpoints are checked as the command line checks them, a machine's (or `bus`'s)
listen port must be 0 (each process of the machine listens there), and with a `machines:` section every
`machine:` label is one of its keys. Before anything starts `up` also checks every service's config against
its class (check_services), a dry run or not.

Bus settings (in `bus`, `machines.NAME`): mode, connect, listen, config (a zenoh JSON5 file), no_shm,
multicast_scouting. When no connect is given, processes connect to the router of this file (a wildcard
listen address becomes 127.0.0.1), or to tcp/127.0.0.1:7447 with `router: false`.

Security (`security: {certs: DIR}`, sculptbot/runtime/security.py): the router listens on tls/ endpoints with
DIR/router.json5 (mutual TLS, access control by certificate name); every service and the custodian is a
client of the router with the certificate of its identity (by kind: arm, camera, fusion, ...; `identity:` on
an entry names another), so no process listens and everything passes the router's rules.

With the router `up` starts the custodian (custodian.py), which keeps the services' retained state (the
planner's choice, the world's clay) so that a restarted service carries on where it was; `custodian:
{machine: NAME}` places it elsewhere (with `router: false` and --machine it must be placed, or `false`).

Watchdog: each service's event loop replaces a file of `up`'s (SCULPTBOT_WATCHDOG_FILE, service.py) at every
heartbeat once it serves; one that has not for `watchdog_s` (default 60 s, 0: never; longer while a handler
said it is busy, Context.busy) is hung (a deadlocked handler, which keeps its liveliness token and answers
nothing; a stopped process), and gets SIGKILL and a restart.

Restarts: 0.5 s after the first exit, doubling to 30 s while it keeps failing; back to 0.5 s once it has run
30 s. A process that exits with code 2 (its command line or config refused: the same on every start) is not
restarted. After CRASH_LOOP_AFTER quick exits in a row `up` says so with the service's last stderr lines, and goes on.
Ctrl-C / SIGTERM / SIGHUP (its terminal closed) stops services (SIGTERM, then SIGKILL after --stop-timeout; a second
one: SIGKILL now), then the router; exit 0. Children get SIGTERM if `up` itself dies (Linux parent-death signal);
one that ignores it is stopped by the next `up` (remove_orphans: the pids are noted in the watchdog folder).

Machine selection:
- `sculptbot up FILE` (no --machine): one-host mode. Every entry and the router start here, with the
  top-level `bus` settings only (`machines` is ignored): a whole deployment on one PC, e.g. in simulation.
- `sculptbot up FILE --machine NAME`: only entries labelled NAME (or "*"), and the router if its machine is
  NAME, with `bus` + `machines.NAME` settings. NAME must be a key of `machines:` (without that section, a
  label), and the router needs a `machine:`. Entries without a label are NOT started: a service started
  twice (two arm drivers, two answers to one query) is a silent bug, a missing one is loud (`sculptbot
  status`, query timeouts). Label every entry of a multi-machine file.
"""
from __future__ import annotations

import collections
import concurrent.futures
import ctypes
import dataclasses
import json
import os
import queue
import signal
import socket
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field

from sculptbot.runtime.bus import BusConfig
from sculptbot.runtime.config_types import NotHere
from sculptbot.runtime.session import DEFAULT_ROUTER
from sculptbot.runtime.launch_file import LaunchError, LaunchFile, load_launch, validate
from sculptbot.runtime.security import KIND_IDENTITY
from sculptbot.runtime.service import WATCHDOG_ENV

__all__ = ["LaunchError", "LaunchFile", "load_launch", "validate", "plan", "bus_config", "check_services",
           "Supervisor", "Entry", "remove_orphans"]

BACKOFF_START_S, BACKOFF_MAX_S, BACKOFF_RESET_AFTER_S = 0.5, 30.0, 30.0
# Exits in a row, each before it ran BACKOFF_RESET_AFTER_S, after which `up` says the service is crash-looping,
# with its last lines (they scroll away among the other services' by then). It goes on restarting it: the
# cause may pass (a robot switched back on, a device plugged in), and a cell that gave up would stay down.
CRASH_LOOP_AFTER = 5
TAIL_LINES = 5   # of a child's stderr, kept for the messages about its exits
# A service that has not served (sent its first heartbeat) this long after its start is said once: the
# watchdog never judges a starting one (weights loading, kernels compiling), so a stuck start is silent else.
STARTING_SAY_AFTER_S = 300.0
USAGE_ERROR = 2  # sculptbot's exit status for refused input (apps/cli.py): a restart would be refused alike


@dataclass
class Entry:
    """One process to run."""
    name: str
    cmd: list[str]
    restart: bool = True
    is_router: bool = False
    ready: tuple[str, int] | None = None  # (host, port) to wait for before starting the others
    kind: str = ""
    watchdog_s: float = 0.0  # SIGKILL and restart it when its event loop has not beaten for this long; 0: never


# ----------------------------------------------------------------------------------------- planning

def _runs_on(labels: tuple[str, ...], machine: str | None) -> bool:
    return machine is None or machine in labels or "*" in labels


def _connectable(endpoint: str) -> str:
    """A router listening on a wildcard address is reached on loopback from its own machine."""
    return endpoint.replace("/0.0.0.0:", "/127.0.0.1:").replace("/[::]:", "/[::1]:")


def tcp_address(endpoint: str) -> tuple[str, int] | None:
    """("10.0.0.2", 7447) for "tcp/10.0.0.2:7447" or "tls/..." (TLS runs over TCP; metadata after ? or #
    ignored); None for other protocols."""
    proto, _, addr = _connectable(endpoint).partition("/")
    if proto not in ("tcp", "tls"):
        return None
    addr = addr.split("?")[0].split("#")[0]
    host, _, port = addr.rpartition(":")
    try:
        return host.strip("[]"), int(port)
    except ValueError:
        return None


def bus_config(doc: LaunchFile, machine: str | None) -> BusConfig:
    settings = doc.bus
    if machine is not None and machine in doc.machines:
        settings = doc.machines[machine].over(settings)
    default_connect = ([_connectable(e) for e in doc.router.listen or [DEFAULT_ROUTER]]
                       if doc.router is not None else [DEFAULT_ROUTER])
    cfg = BusConfig(robot=doc.robot, mode=settings.mode or "peer",
                    connect=list(settings.connect or ()) or default_connect, config_file=settings.config,
                    multicast_scouting=bool(settings.multicast_scouting),
                    shared_memory=False if settings.no_shm else None)
    if settings.listen is not None:
        cfg.listen = list(settings.listen)
    return cfg


def _secured(cfg: BusConfig, doc: LaunchFile, identity: str) -> BusConfig:
    """With `security:`, a process is a client of the router (so the router's access control sees all it
    does) over mutual TLS, with the certificate of its identity (sculptbot/runtime/security.py)."""
    if doc.security is None:
        return cfg
    return dataclasses.replace(cfg, mode="client", listen=[],
                               config_file=os.path.join(doc.security.certs, f"{identity}.json5"))


def _check_machine(doc: LaunchFile, machine: str) -> None:
    """`--machine NAME` names a machine of the file: a key of `machines:`, or without that section a label."""
    labels = {m for s in doc.services for m in s.machines}
    labels |= set(doc.router.machines if doc.router else ()) | set(doc.custodian.machines if doc.custodian else ())
    known = set(doc.machines) or labels - {"*"}
    if machine in known or (not known and "*" in labels):  # labels "*" only: every machine runs the same
        return
    if not known:
        raise LaunchError(f"{doc.path}: --machine {machine}: no entry of the file has a `machine:` label")
    raise LaunchError(f"{doc.path}: machine {machine!r} is not in the launch file (known: {sorted(known)})")


def _custodian_here(doc: LaunchFile, machine: str | None, router_here: bool) -> bool:
    """Whether the custodian starts here: on `custodian.machine`, else beside the router, else (`router: false`)
    in one-host mode only."""
    if doc.custodian is None:  # `custodian: false`
        return False
    if doc.custodian.machines:
        return _runs_on(doc.custodian.machines, machine)
    if doc.router is not None:
        return router_here
    if machine is None:
        return True
    raise LaunchError(f"{doc.custodian.where}: custodian: with `router: false` and --machine, say which machine "
                      "runs the custodian (it gives restarted services their state back): `custodian: {machine: "
                      "NAME}`, or `custodian: false` when one runs with the router elsewhere")


def elsewhere(doc: LaunchFile, machine: str | None) -> list[str]:
    """What plan(doc, machine) leaves out, each as "NAME (where it runs)": the launch file's other machines'
    services, and those labelled for none, which start on no machine with --machine."""
    if machine is None:
        return []
    out = [] if doc.router is None or _runs_on(doc.router.machines, machine) else \
        [f"router ({', '.join(doc.router.machines)})"]
    out += [f"{s.name} ({', '.join(s.machines) if s.machines else 'no machine: it starts nowhere'})"
            for s in doc.services if not _runs_on(s.machines, machine)]
    return out


LOOPBACK = ("127.", "[::1]", "localhost")


def unreachable_router(doc: LaunchFile) -> str | None:
    """Where a machine is told to connect to another host while the router listens on loopback only (no
    other machine can reach it), the words for it; else None."""
    if doc.router is None:
        return None
    listen = list(doc.router.listen) or [DEFAULT_ROUTER]
    if not all(e.partition("/")[2].startswith(LOOPBACK) for e in listen):
        return None
    for name, settings in doc.machines.items():
        remote = [e for e in settings.connect or () if not e.partition("/")[2].startswith(LOOPBACK)]
        if remote:
            return (f"machine {name!r} connects to {remote[0]}, but the router listens on {', '.join(listen)}, "
                    "loopback only: no other machine can reach it (router.listen: tcp/0.0.0.0:PORT or the LAN address)")
    return None


def plan(doc: LaunchFile, machine: str | None = None, python: str = sys.executable) -> list[Entry]:
    """The processes `up` starts for `machine` (None: everything, one-host mode), router first."""
    router = doc.router
    if machine is not None:
        _check_machine(doc, machine)
        if router is not None and not router.machines:  # else it would start on no machine, silently
            raise LaunchError(f"{router.where}: router: give `machine:` — which machine runs the router? "
                              "(with --machine only labelled entries start; `router: false` if one runs elsewhere)")
    cfg = bus_config(doc, machine)
    base = [python, "-m", "sculptbot"]
    entries = []
    router_here = router is not None and _runs_on(router.machines, machine)
    if router_here:
        listen = list(router.listen) or [DEFAULT_ROUTER]
        cmd = base + ["router"]
        for e in listen:
            cmd += ["--listen", e]
        for e in router.connect:
            cmd += ["--connect", e]
        if doc.security is not None:
            cmd += ["--config", os.path.join(doc.security.certs, "router.json5")]
        elif router.config:
            cmd += ["--config", router.config]
        if cfg.shared_memory is False:
            cmd.append("--no-shm")
        entries.append(Entry("router", cmd, router.restart, is_router=True,
                             ready=next(filter(None, map(tcp_address, listen)), None), kind="router"))
    if _custodian_here(doc, machine, router_here):
        # Keeps the services' retained state across their restarts (custodian.py).
        entries.append(Entry("custodian", base + ["custodian"] + _secured(cfg, doc, "custodian").to_args(), True,
                             kind="custodian"))
    for s in doc.services:
        if not _runs_on(s.machines, machine):
            continue  # with --machine, unlabelled entries are skipped too (see the module docstring)
        config = s.full_config()
        cmd = base + ["run", s.kind, "--name", s.name]
        if config:
            cmd += ["--config-json", json.dumps(config, sort_keys=True)]
        cmd += _secured(cfg, doc, s.identity or KIND_IDENTITY.get(s.kind, "")).to_args() + list(s.args)
        entries.append(Entry(s.name, cmd, s.restart, kind=s.kind, watchdog_s=s.watchdog_s))
    return entries


class HostProblem(str):
    """A problem check_services found that is this machine's (config_types.NotHere: a file or a GPU not here),
    which a preview of another machine's processes (`up --dry-run --machine`) only warns of."""


def check_services(doc: LaunchFile, names: set[str] | None = None, configs: bool = True) -> list[str]:
    """What the file alone cannot say: every kind installed, and (configs) every config key one its service
    takes (Service.check_config: the service classes are imported; their SDKs load only when they start),
    what a checked Config's `check_here()`, where it has one, finds missing on this machine, and two entries
    of one kind whose Configs give one `name` (two cameras cam0: the second would be refused at every start).
    names: only these services (those this machine starts)."""
    from sculptbot.runtime.service import service_kinds
    kinds, problems = service_kinds(), []
    instances: dict[tuple[str, str], object] = {}   # (kind, Config name) -> the first entry of it
    for s in doc.services:
        here = names is None or s.name in names
        if s.kind not in kinds:
            if here:
                problems.append(f"{s.where}: service {s.name!r}: unknown kind {s.kind!r}; installed: {sorted(kinds)}")
            continue
        if not configs:
            continue
        try:
            cls = kinds[s.kind].load()
        except ImportError:   # another machine's kind may need a package this one lacks
            if here:
                raise
            continue
        named = "name" in {f.name for f in dataclasses.fields(cls.Config)}
        if not (here or named):   # another machine's entry, checked here only for the name it takes
            continue
        try:
            checked = cls.check_config(s.full_config(), name=s.name)
            if here:   # what only the machine that runs it can tell (the model's CUDA device); names: this machine's
                cls.checked_here(checked)
        except (ValueError, TypeError) as exc:
            if here:   # another machine's entry is that machine's to report
                text = f"{s.where}: service {s.name!r}: {exc}"
                problems.append(HostProblem(text) if isinstance(exc, NotHere) else text)
            continue
        # A Config's `name` names the instance in its topics (camera/<name>/...), on whichever machine it runs.
        instance = getattr(checked, "name", None) if named else None
        if not isinstance(instance, str) or not instance:
            continue
        first = instances.setdefault((s.kind, instance), s)
        if first is not s and (here or first.name in names):
            problems.append(f"{s.where}: service {s.name!r}: {s.kind}: config name {instance!r}: service "
                            f"{first.name!r} ({first.where}) is {s.kind} {instance!r} too; the two would publish "
                            f"the same topics, and the second is refused at every start: give each its own name")
    return problems


# ----------------------------------------------------------------------------------------- supervisor

def _with_log_level(cmd: list[str], level: str) -> list[str]:
    """`python -m sculptbot ARGS` -> `python -m sculptbot --log-level LEVEL ARGS`."""
    if cmd[1:3] != ["-m", "sculptbot"] or "--log-level" in cmd:
        return cmd
    return cmd[:3] + ["--log-level", level] + cmd[3:]


def _die_with_parent():
    """Runs in the child between fork and exec: SIGTERM it if its parent dies, even by SIGKILL (no orphans).
    Linux sends it when the thread that forked exits: spawn from a thread that lives as long as the child."""
    _prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


try:
    _prctl = ctypes.CDLL(None, use_errno=True).prctl  # resolved here: nothing may be loaded after fork
except (OSError, AttributeError):  # not Linux: no parent-death signal, shutdown still stops children
    _prctl = None

# subprocess.Popen(..., preexec_fn=DIE_WITH_PARENT): the child gets SIGTERM when its parent dies (None off Linux).
DIE_WITH_PARENT = _die_with_parent if _prctl else None

_spawns: "queue.SimpleQueue | None" = None
_spawns_lock = threading.Lock()


def popen_dying_with_parent(argv: list[str], **popen) -> subprocess.Popen:
    """subprocess.Popen(argv, preexec_fn=DIE_WITH_PARENT, **popen) from whichever thread: as the signal comes
    when the forking thread ends, a call off the main thread is forked by one spawner thread that lives as
    long as the process. The child then dies with the process (SIGKILL included), not with the thread that
    asked: `collect`'s per-cell recorders, started in worker threads, were orphaned by a SIGKILL; `chaos`'s
    restarted recorder outlives the thread that restarted it."""
    global _spawns
    if threading.current_thread() is threading.main_thread():
        return subprocess.Popen(argv, preexec_fn=DIE_WITH_PARENT, **popen)
    with _spawns_lock:
        if _spawns is None:
            requests: queue.SimpleQueue = queue.SimpleQueue()
            threading.Thread(target=_spawner, args=(requests,), name="spawner", daemon=True).start()
            _spawns = requests   # only once its thread runs: a queue nobody reads would block every caller
    done: concurrent.futures.Future = concurrent.futures.Future()
    _spawns.put((argv, popen, done))
    return done.result()


def _no_spawner_in_child() -> None:   # a forked child has the queue but not the thread that reads it
    global _spawns
    _spawns = None


os.register_at_fork(after_in_child=_no_spawner_in_child)


def _spawner(requests: "queue.SimpleQueue") -> None:
    while True:
        argv, popen, done = requests.get()
        try:
            done.set_result(subprocess.Popen(argv, preexec_fn=DIE_WITH_PARENT, **popen))
        except BaseException as exc:   # the caller's thread raises it
            done.set_exception(exc)


class Output:
    """Writes children's lines, prefixed with their name, without interleaving within a line."""

    def __init__(self, width: int, out=None, err=None):
        self.width, self.lock = width, threading.Lock()
        self.out, self.err = out or sys.stdout, err or sys.stderr

    def line(self, name: str, text: str, stream=None) -> None:
        with self.lock:
            stream = stream or self.out
            try:
                stream.write(f"{name:<{self.width}} | {text}\n")
                stream.flush()
            except (OSError, ValueError):
                # Its reader is gone (the terminal of an `up &` closed: EIO; `up | tee` with tee ended: EPIPE):
                # the line is lost, not the cell. A pump that raised here stopped draining its child, which then
                # blocked once its pipe was full (64 KiB of lines); `up` raised at its next word of its own.
                pass

    def pump(self, name: str, pipe, stream, tail: collections.deque | None = None) -> threading.Thread:
        def run():
            with pipe:
                for raw in iter(pipe.readline, b""):
                    text = raw.decode(errors="replace").rstrip("\r\n")
                    self.line(name, text, stream)
                    if tail is not None and text.strip():
                        tail.append(text)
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
    hung_for: float = 0.0  # > 0: the watchdog killed it after this many seconds without a heartbeat
    beat: tuple | None = None  # the watchdog file's (mtime, text) last seen, when (monotonic), busy for (s)
    beat_seen: float = 0.0
    busy_for: float = 0.0
    failures: int = 0  # exits in a row that came before it ran BACKOFF_RESET_AFTER_S
    tail: collections.deque = field(default_factory=lambda: collections.deque(maxlen=TAIL_LINES))  # its stderr
    starting_said: bool = False


WATCHDOG_DIR_PREFIX = "sculptbot-up-watchdog-"   # then `up`'s pid: a folder whose `up` was SIGKILLed is found


CHILDREN_FILE = "children.json"   # in the watchdog folder: `up`'s and each child's (name, pid, start time)
ORPHAN_GRACE_S = 3.0       # an orphan's time to stop on SIGTERM (it ignored the parent-death one already)
ORPHAN_KILL_WAIT_S = 5.0   # and to be gone after SIGKILL: its sockets close only when it has


def _stat(pid: int) -> tuple[str, int] | None:
    """Process pid's state letter and start time (clock ticks since boot, from /proc/PID/stat), None if there
    is none. With the pid, the start time names one process, not whichever later reuses the number; unlike
    psutil's create_time (boot time + ticks) it never shifts when the wall clock is stepped."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            fields = fh.read().rsplit(b")", 1)[1].split()   # after "pid (comm)", which may hold spaces
        return fields[0].decode(), int(fields[19])
    except (OSError, IndexError, ValueError):
        return None


def _started(pid: int) -> int | None:
    found = _stat(pid)
    return found[1] if found else None


def remove_orphans(stop_timeout: float = 10.0, say=None) -> None:
    """The watchdog folders of `up`s that were killed outright (their shutdown never ran): gone with them,
    and so are those `up`s' children that outlived them. A child gets SIGTERM when its `up` dies, but one that
    ignores it (a handler deadlocked in its event loop) ran on for good, holding its service's ports beside the
    next `up`'s services. They get SIGTERM (and SIGCONT, should one be stopped), SIGKILL after
    min(stop_timeout, ORPHAN_GRACE_S) (they already ignored one SIGTERM), and are waited for: the next `up`
    checks the router's port right after, which a process still tearing down holds. A folder goes only once
    its orphans are gone, so that an `up` interrupted here finds them again."""
    root = tempfile.gettempdir()
    orphans, folders = [], []
    for name in os.listdir(root):
        pid = name[len(WATCHDOG_DIR_PREFIX):].split("-", 1)[0] if name.startswith(WATCHDOG_DIR_PREFIX) else ""
        if not pid.isdigit():
            continue
        folder = os.path.join(root, name)
        try:
            if os.stat(folder).st_uid != os.getuid():   # another user's (`up` makes it 0700): not ours to judge
                continue
            with open(os.path.join(folder, CHILDREN_FILE)) as fh:
                noted = json.load(fh)
        except (OSError, ValueError):
            noted = {}
        up = noted.get("up") if isinstance(noted, dict) else None
        if isinstance(up, list) and len(up) == 2 and isinstance(up[1], int):
            if _alive(*up):
                continue   # that `up` runs
        else:
            try:
                os.kill(int(pid), 0)
                continue
            except ProcessLookupError:
                pass
            except PermissionError:   # another user's live `up`
                continue
        for child in noted.get("children", []) if isinstance(noted, dict) else []:
            try:
                child_name, child_pid, started = child
                if isinstance(child_pid, int) and isinstance(started, int) and _alive(child_pid, started):
                    orphans.append((child_name, child_pid, started))
            except (TypeError, ValueError):
                continue
        folders.append(folder)
    say = say or (lambda text: print(f"up | {text}", file=sys.stderr))
    if orphans:
        grace = min(stop_timeout, ORPHAN_GRACE_S)
        say("processes of an `up` that was killed outright are still running: "
            + ", ".join(f"{n} (pid {p})" for n, p, _ in orphans) + f"; stopping them (SIGTERM, SIGKILL after {grace:g} s)")
        running = lambda: [(n, p, t) for n, p, t in orphans if _alive(p, t)]  # noqa: E731
        for sig, wait_s in ((signal.SIGTERM, grace), (signal.SIGKILL, ORPHAN_KILL_WAIT_S)):
            for _, p, t in running():
                _signal_process(p, t, sig)
            deadline = time.monotonic() + wait_s
            while time.monotonic() < deadline and running():
                time.sleep(0.05)
        left = running()
        if left:   # not ours to signal after all (another user's), or stuck in the kernel (D state)
            say("still running after SIGKILL: " + ", ".join(f"{n} (pid {p})" for n, p, _ in left))
            return   # their folders stay, for the next `up` to try again
    for folder in folders:
        shutil.rmtree(folder, ignore_errors=True)


_remove_orphaned_watchdog_dirs = remove_orphans   # its former name


def _alive(pid: int, started: int) -> bool:
    """Whether the process pid that started at `started` runs (a zombie, dead and not yet reaped, does not)."""
    found = _stat(pid)
    return found is not None and found[1] == started and found[0] != "Z"


def _signal_process(pid: int, started: int, sig: int) -> None:
    """Signal an orphan's process group (each child led its own) and the process itself (one that moved to a
    group of its own), if pid is still the process that started at `started`."""
    if not _alive(pid, started):
        return
    signals = (sig, signal.SIGCONT) if sig == signal.SIGTERM else (sig,)   # a stopped one wakes to take it
    for send in (os.killpg, os.kill):
        for one in signals:
            try:
                send(pid, one)
            except (ProcessLookupError, PermissionError):
                pass


def _signal_group(pid: int, sig: int) -> None:
    """Signal a child's process group (each child leads its own: the service's own helpers go too)."""
    try:
        os.killpg(pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


class Supervisor:
    """Starts the entries (router first, waiting until it listens), restarts the ones that exit, and on
    stop() terminates services, then the router: SIGTERM, wait, SIGKILL."""

    def __init__(self, entries: list[Entry], stop_timeout: float = 10.0, out=None, err=None, quiet: bool = False):
        """quiet: the children log from WARNING up (they run with --log-level WARNING), and the first starts
        are one line; restarts, exits and every warning still show. For tools that launch a cell and report
        their own progress (`sculptbot demo`, `sculpt --launch`)."""
        if quiet:
            entries = [dataclasses.replace(e, cmd=_with_log_level(e.cmd, "WARNING")) for e in entries]
        self.children = [Child(e) for e in entries]
        self.quiet = quiet
        self.stop_timeout = stop_timeout
        self.io = Output(max([len(e.name) for e in entries] + [2]), out, err)
        self.stop_event, self.hurry = threading.Event(), threading.Event()
        remove_orphans(stop_timeout, self.say)
        self.watchdog_dir = tempfile.mkdtemp(prefix=f"{WATCHDOG_DIR_PREFIX}{os.getpid()}-")

    def say(self, text: str) -> None:
        self.io.line("up", text, self.io.err)

    def _note_children(self) -> None:
        """Write down `up`'s and its children's pids and start times, for the next `up` should this one be
        killed outright (_remove_orphaned_watchdog_dirs). Replaced whole: a reader never sees half of it."""
        noted = {"up": [os.getpid(), _started(os.getpid())],
                 "children": [[c.entry.name, c.proc.pid, _started(c.proc.pid)] for c in self.children if c.proc]}
        path = os.path.join(self.watchdog_dir, CHILDREN_FILE)
        try:
            with open(path + ".tmp", "w") as fh:
                json.dump(noted, fh)
            os.replace(path + ".tmp", path)
        except OSError as exc:   # a full /tmp: the cell runs on, the note is lost
            self.say(f"cannot note the children's pids in {path}: {exc}")

    def _watchdog_file(self, c: Child) -> str:
        return os.path.join(self.watchdog_dir, c.entry.name)

    def _spawn(self, c: Child) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1")  # children's lines reach us as they are written
        env.pop(WATCHDOG_ENV, None)
        if c.entry.watchdog_s > 0:
            try:
                os.unlink(self._watchdog_file(c))  # armed again by the new process's first beat
            except FileNotFoundError:
                pass
            env[WATCHDOG_ENV] = self._watchdog_file(c)
        c.starts += 1
        c.started_at = time.monotonic()
        c.hung_for, c.beat = 0.0, None
        c.tail.clear()   # this start's lines only (a start that fails below must not show the last run's)
        try:
            # Own process group: a terminal's Ctrl-C reaches `up` only, which stops children in order.
            c.proc = subprocess.Popen(c.entry.cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                      stderr=subprocess.PIPE, env=env, process_group=0,
                                      preexec_fn=DIE_WITH_PARENT)
        except OSError as exc:
            self.say(f"cannot start {c.entry.name}: {exc}")
            c.proc = None
            self._exited(c, 127)
            return
        c.starting_said = False
        c.threads = [self.io.pump(c.entry.name, c.proc.stdout, self.io.out),
                     self.io.pump(c.entry.name, c.proc.stderr, self.io.err, c.tail)]
        self._note_children()
        if not self.quiet or c.starts > 1:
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

    def _check_watchdog(self, c: Child) -> None:
        """SIGKILL a child whose event loop has beaten (so it serves) but not for watchdog_s; the main loop
        then restarts it as after any exit. Before its first beat (starting: loading a model, compiling
        kernels) it is not judged; while a handler has said it is busy (Context.busy: a long simulation, a
        query still waiting) the silence counts from the end of that. Time is this process's monotonic clock
        from when a change of the file was seen: a step of the wall clock moves nothing."""
        if c.hung_for:
            return   # killed already: the main loop restarts it once it has exited
        path = self._watchdog_file(c)
        try:
            with open(path) as fh:   # replaced whole by the child (service.py): one version, read and stat'ed
                text = fh.read().strip()
                mark = (os.fstat(fh.fileno()).st_mtime_ns, text)
        except FileNotFoundError:
            return
        now = time.monotonic()
        if mark != c.beat:
            c.beat, c.beat_seen = mark, now
            try:
                c.busy_for = max(0.0, float(text)) if text else 0.0
            except ValueError:
                c.busy_for = 0.0
            return
        silent = now - c.beat_seen
        if silent > c.entry.watchdog_s + c.busy_for:
            c.hung_for = silent
            busy = f", {c.busy_for:.0f} s of it declared busy" if c.busy_for else ""
            self.say(f"{c.entry.name} (pid {c.proc.pid}) has sent no heartbeat for {silent:.0f} s "
                     f"(watchdog_s {c.entry.watchdog_s:g}{busy}): hung; SIGKILL")
            self._signal(c, signal.SIGKILL)

    def _exited(self, c: Child, code: int) -> None:
        ran = time.monotonic() - c.started_at
        c.returncode = code
        for t in c.threads:   # its last lines, which may still be in the pipes, before what is said of its exit
            t.join(0.5)
        last = f": {c.tail[-1]}" if c.tail and code != 0 else ""
        if not c.entry.restart:
            c.done = True
            self.say(f"{c.entry.name} exited with code {code} after {ran:.1f} s (restart: false){last}")
            return
        if code == USAGE_ERROR:
            # Refused input: every restart would be refused alike, a crash loop that fixes nothing.
            c.done = True
            self.say(f"{c.entry.name} exited with code 2 after {ran:.1f} s: its command line or config was refused "
                     f"({'its error: ' + c.tail[-1] if c.tail else 'its error is above'}); not restarting it. Fix "
                     "the launch file and start `up` again")
            return
        if ran >= BACKOFF_RESET_AFTER_S:
            c.backoff = BACKOFF_START_S  # it had been healthy: this is a new failure, not a crash loop
            c.failures = 0
        c.failures += 1
        c.next_start = time.monotonic() + c.backoff
        why = " (the watchdog's SIGKILL)" if c.hung_for else ""
        self.say(f"{c.entry.name} exited with code {code}{why} after {ran:.1f} s; restarting in {c.backoff:g} s")
        if c.failures == CRASH_LOOP_AFTER:
            self.say(f"{c.entry.name} keeps failing: {c.failures} exits in a row, each within "
                     f"{BACKOFF_RESET_AFTER_S:g} s of its start; `up` goes on restarting it, with up to "
                     f"{BACKOFF_MAX_S:g} s between tries, until it runs. " + ("Its last lines:" if c.tail else "It wrote nothing on stderr."))
            for text in list(c.tail):   # a copy: a helper process still holding the pipe may write on
                self.say(f"    {c.entry.name} | {text}")
        c.backoff = min(c.backoff * 2, BACKOFF_MAX_S)

    def _check_starting(self, c: Child, now: float) -> None:
        """Say once of a service that has not served STARTING_SAY_AFTER_S after its start (stuck in its start:
        a device that never answers), as the watchdog, which judges only a serving one, never would."""
        if c.starting_said or c.beat is not None or now - c.started_at < STARTING_SAY_AFTER_S:
            return
        c.starting_said = True
        if not os.path.exists(self._watchdog_file(c)):
            self.say(f"{c.entry.name} (pid {c.proc.pid}) has not served yet, {now - c.started_at:.0f} s after its "
                     "start (no heartbeat): still starting, or stuck in its start; the watchdog judges it only once "
                     "it serves" + (f". Its last line: {c.tail[-1]}" if c.tail else ""))

    def run(self) -> int:
        """Until stop() (or every child has exited for good). 0 after a stop, else 1 if any child failed."""
        try:
            for c in self.children:
                if self.stop_event.is_set():
                    break
                self._spawn(c)
                if c.entry.ready and c.proc is not None:
                    self._wait_ready(c)
            if self.quiet:
                self.say(f"started {len(self.children)} processes: "
                         + ", ".join(c.entry.name for c in self.children if c.proc is not None))
            while not self.stop_event.wait(0.1):
                now = time.monotonic()
                for c in self.children:
                    if c.done:
                        continue
                    if c.proc is not None and c.proc.poll() is not None:
                        code = c.proc.returncode
                        c.proc = None
                        self._exited(c, code)
                    elif c.proc is not None and c.entry.watchdog_s > 0:
                        self._check_watchdog(c)
                        self._check_starting(c, now)
                    elif c.proc is None and now >= c.next_start:
                        self._spawn(c)
                if all(c.done for c in self.children):
                    failed = [f"{c.entry.name} (code {c.returncode})" for c in self.children if c.returncode != 0]
                    self.say("every process has exited and none restarts"
                             + (f"; failed: {', '.join(failed)}" if failed else ""))
                    return 1 if failed else 0
            return 0
        finally:
            self._shutdown()

    def stop(self) -> None:
        """Stop the cell (SIGTERM, then SIGKILL after stop_timeout); called again while it stops (a second
        Ctrl-C), SIGKILL what is still running at once rather than wait out a long --stop-timeout."""
        if self.stop_event.is_set():
            self.hurry.set()
        self.stop_event.set()

    def _shutdown(self) -> None:
        services = [c for c in self.children if not c.entry.is_router]
        routers = [c for c in self.children if c.entry.is_router]
        if self.stop_event.is_set() and any(c.proc is not None and c.proc.poll() is None for c in self.children):
            self.say(f"stopping (SIGTERM, SIGKILL after {self.stop_timeout:g} s; Ctrl-C again to SIGKILL at once)")
        for group in (services, routers):  # the router last: services say goodbye through it
            running = [c for c in group if c.proc is not None and c.proc.poll() is None]
            for c in running:
                self._signal(c, signal.SIGTERM)
            deadline = time.monotonic() + self.stop_timeout
            while any(c.proc.poll() is None for c in running) and time.monotonic() < deadline \
                    and not self.hurry.wait(0.05):
                pass
            for c in running:
                if c.proc.poll() is None:
                    why = ("still running at the second stop signal" if self.hurry.is_set()
                           else f"did not stop within {self.stop_timeout:g} s")
                    self.say(f"{c.entry.name} (pid {c.proc.pid}) {why}: SIGKILL")
                    self._signal(c, signal.SIGKILL)
                    c.proc.wait()
        for c in self.children:
            for t in c.threads:
                t.join(2.0)
        shutil.rmtree(self.watchdog_dir, ignore_errors=True)
        self.say("stopped")

    @staticmethod
    def _signal(c: Child, sig: int) -> None:
        _signal_group(c.proc.pid, sig)  # the whole group: a service's own helpers go too
