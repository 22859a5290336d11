"""`sculptbot up`: the command line of sculptbot/runtime/launch.py."""
from __future__ import annotations

import errno
import hashlib
import json
import os
import shlex
import socket
import sys
import tempfile

from sculptbot.apps import REPO_ROOT as ROOT
from sculptbot.apps.arg_types import number_in
from sculptbot.runtime.launch import (HostProblem, LaunchError, Supervisor, check_services, elsewhere, load_launch,
                                     plan, remove_orphans, tcp_address, unreachable_router)
from sculptbot.runtime.output_lock import OutputBusy, OutputLock
from sculptbot.runtime.signals import on_stop_signal


def register(sub) -> None:
    p = sub.add_parser("up", help="start the services of a launch file, each as its own process")
    p.add_argument("launch_file", nargs="?", default=os.path.join(ROOT, "launch", "example.yaml"),
                   help="YAML launch file (default: this checkout's launch/example.yaml)")
    p.add_argument("--machine", default=None, help="start only this machine's entries (see the file format)")
    p.add_argument("--dry-run", action="store_true", help="print the commands and exit")
    p.add_argument("--quiet", action="store_true",
                   help="services log from WARNING up and the first starts are one line (restarts still show)")
    p.add_argument("--stop-timeout", type=number_in(0, 3600, " s"), default=10.0,
                   help="seconds between SIGTERM and SIGKILL at shutdown (default 10: a service takes about 2 s "
                        "on an idle 2-core machine, the model over 5 s under load)")
    p.set_defaults(func=cmd_up)


def _refused_command_lines(entries, doc=None) -> list[str]:
    """Each child's command line as its own parser reads it (its `args:`, its bus flags, a `config:` file that
    is not there), so that a refused one is said once now rather than by the child, alone, after the others
    have started; named by the file and line of its entry in `doc`, as the file's other mistakes are."""
    import contextlib
    import io

    from sculptbot.apps.cli import build_parser
    from sculptbot.runtime.session import NO_SUCH_FILE, check_tls, config_file_settings
    where, lines = {}, {}   # "file:line: service 'NAME'" (or "...: router"), and "file:line: " alone
    if doc is not None:
        where = {s.name: f"{s.where}: service {s.name!r}" for s in doc.services}
        lines = {s.name: f"{s.where}: " for s in doc.services if s.where}
        for name, spec in (("router", doc.router), ("custodian", doc.custodian)):
            if spec is not None and spec.where:
                where[name], lines[name] = f"{spec.where}: {name}", f"{spec.where}: "
    parser, problems, read = build_parser(), [], {}
    bound: list[tuple[str, str, int, str]] = []   # (who, host, port, endpoint) of each fixed TCP listen so far
    for e in entries:
        said = io.StringIO()
        with contextlib.redirect_stderr(said):
            try:
                parsed = parser.parse_args(e.cmd[3:])   # after `python -m sculptbot`
            except SystemExit:
                why = said.getvalue().strip().splitlines()
                problem = (f"{where.get(e.name, e.name)}: its command line is refused: "
                           f"{why[-1] if why else 'bad arguments'}")
                # A file flag (--config F) naming a file not here: the machine it runs on may have it.
                problems.append(HostProblem(problem) if why and why[-1].endswith(f": {NO_SUCH_FILE}") else problem)
                continue
        for listen in getattr(parsed, "listen", None) or ():
            problem = _port_taken(listen, bound, where.get(e.name, e.name))
            if problem:
                problems.append(problem)
            if listen in read:
                continue   # said once, for the first process told to listen there
            read[listen] = _not_listenable(listen)
            if read[listen]:   # this host's: the machine it runs on may have that address
                others = sum(listen in _listens(other.cmd) for other in entries) - 1   # not those that connect there
                problems.append(HostProblem(f"{where.get(e.name, e.name)}: cannot listen on {listen}: {read[listen]}"
                                            + (f"; nor can {others} other process{'es' * (others > 1)} told to" if others else "")))
        config = getattr(parsed, "zenoh_config", None)
        if config and config not in read:   # a zenoh config it cannot read, or TLS settings it would fail on
            try:
                config_file_settings(config)
                check_tls(config)
                read[config] = None
            except ValueError as exc:
                read[config] = str(exc)
        if config and read[config]:
            problem = f"{lines.get(e.name, '')}{e.name}: {read[config]}"
            # Certificates a TLS config names that are not here (security.py's wording): the machine's own.
            problems.append(HostProblem(problem) if "which does not exist here" in read[config] else problem)
    return problems


WILDCARDS = {"0.0.0.0": 4, "::": 6}


def _port_taken(endpoint: str, bound: list, who: str) -> str | None:
    """Why `who` could never listen on `endpoint` here: a process planned before it on this machine listens
    on the same TCP port, at the same address or at a wildcard that covers it (a service told to listen on the
    router's port crash-looped for ever). `bound` collects (who, host, port, endpoint)."""
    proto, _, address = endpoint.partition("/")
    host, _, port = address.split("?")[0].split("#")[0].rpartition(":")
    if proto not in ("tcp", "tls") or not port.isdigit() or int(port) == 0:
        return None
    host = host.strip("[]")
    family = 6 if ":" in host else 4
    for other, other_host, other_port, other_endpoint in bound:
        other_family = 6 if ":" in other_host else 4
        if other_port == int(port) and (other_host == host or _covers(other_host, family)
                                        or _covers(host, other_family)):
            return (f"{who}: cannot listen on {endpoint}: {other} listens on {other_endpoint} on the same machine, "
                    f"and a port is one process's, so it would fail at every start; give it port 0 (any free "
                    f"one) or another")
    bound.append((who, host, int(port), endpoint))
    return None


def _covers(host: str, family: int) -> bool:
    """Whether a listener on `host` holds its port for every address of `family`: a wildcard does, for its
    family (Linux's IPv6 one, dual-stack by default, for IPv4 too)."""
    return WILDCARDS.get(host) in (6, family)


def _listens(cmd: list[str]) -> list[str]:
    """The endpoints a command line is told to listen on (--listen E, --listen=E, -l E)."""
    out = []
    for flag, value in zip(cmd, cmd[1:] + [""]):
        if flag in ("--listen", "-l"):
            out.append(value)
        elif flag.startswith("--listen="):
            out.append(flag.split("=", 1)[1])
    return out


def _not_listenable(endpoint: str) -> str | None:
    """Why this host cannot listen on a tcp/ or tls/ endpoint's address (its port aside: whether it is free is
    the router's check at start), else None. A process told to listen on another machine's address, or on a
    name nothing resolves, fails at every start: a crash loop, the router's taking every service with it."""
    address = tcp_address(endpoint)
    if address is None:
        return None
    host = address[0]
    try:
        found = socket.getaddrinfo(host, 0, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        return f"{host} does not resolve here ({exc.strerror})"
    first = None
    for family, kind, _, _, sockaddr in found:   # zenoh listens on the first that binds (localhost: ::1 or 127.0.0.1)
        try:
            with socket.socket(family, kind) as probe:
                probe.bind(sockaddr)
            return None
        except OSError as exc:
            first = first or exc
    if first.errno == errno.EADDRNOTAVAIL:
        return f"{host} is not an address of this machine (listen on one of its own, or tcp/0.0.0.0:PORT)"
    return f"{host}: {first.strerror}"


def cmd_up(args) -> int:
    try:
        doc = load_launch(args.launch_file)
        entries = plan(doc, args.machine)
    except (OSError, LaunchError) as exc:
        print(f"sculptbot up: error: {exc}", file=sys.stderr)
        return 2
    if not entries:
        print(f"sculptbot up: error: nothing to start in {args.launch_file}"
              + (f" for machine {args.machine!r}" if args.machine else ""), file=sys.stderr)
        return 2
    # Every config key and value is checked before anything starts, a dry run or not: a bad config would
    # fail the same way on every restart. (It imports the service classes, not their SDKs, and the command
    # line parser: about 1-2 s for launch/sim.yaml.)
    problems = check_services(doc, {e.name for e in entries}) + _refused_command_lines(entries, doc)
    if args.dry_run and args.machine:   # a preview of another machine's processes: its files may be there only
        absent = [p for p in problems if isinstance(p, HostProblem)]   # a file or a GPU not on this host
        for problem in absent:
            print(f"sculptbot up: warning: {problem} (on this host; machine {args.machine!r} may have it)",
                  file=sys.stderr)
        problems = [p for p in problems if p not in absent]
    if problems:
        for problem in problems:
            print(f"sculptbot up: error: {problem}", file=sys.stderr)
        return 2
    others = elsewhere(doc, args.machine)
    if others:   # --machine starts only its own entries: say which are left to the other machines
        print(f"sculptbot up: on machine {args.machine!r}; not here: {', '.join(others)}", file=sys.stderr)
    lonely = unreachable_router(doc)
    if lonely:
        print(f"sculptbot up: warning: {lonely}", file=sys.stderr)
    if args.dry_run:
        for e in entries:
            print(shlex.join(e.cmd))
        return 0
    # One `up` per robot namespace and machine: two started at once both passed the port check below, and
    # split the services between them, each restarting the other's twins for ever.
    lock = OutputLock(up_lock_path(doc, args.machine), f"sculptbot up {args.launch_file}")
    try:
        lock.__enter__()   # the kernel lets go of it however `up` ends
    except OutputBusy as exc:
        print(f"sculptbot up: error: robot {doc.robot!r} is already up on {args.machine or 'this host'}: {exc.holder} runs "
              "it; stop it first, or give this file another `robot:`", file=sys.stderr)
        return 2
    except OSError as exc:   # a folder this user cannot write: the check is lost, not the cell
        print(f"sculptbot up: warning: cannot take the one-up-per-robot lock ({exc}); starting anyway",
              file=sys.stderr)
        lock = None
    try:
        return _run(args, entries)
    finally:
        if lock is not None:
            lock.__exit__(None, None, None)


def up_lock_path(doc, machine: str | None) -> str:
    """The lock of one robot namespace on one machine and bus (its router or connect endpoints), in a folder
    of this user's own: another user's cell, or a cell of the same name on another router, is not this one."""
    from sculptbot.runtime.launch import bus_config
    key = json.dumps([doc.robot, machine, sorted(bus_config(doc, machine).connect or [])])
    folder = os.path.join(tempfile.gettempdir(), f"sculptbot-{os.getuid()}")
    os.makedirs(folder, mode=0o700, exist_ok=True)
    return os.path.join(folder, f"up-{doc.robot}-{hashlib.sha1(key.encode()).hexdigest()[:12]}")


def _run(args, entries) -> int:
    # A killed `up`'s children that outlived it (deaf to SIGTERM: a deadlocked event loop) would hold the router's
    # port or their services' ports: stopped first, and said.
    remove_orphans(args.stop_timeout, lambda text: print(f"sculptbot up: {text}", file=sys.stderr))
    taken = _router_port_taken(entries)
    if taken:
        print(f"sculptbot up: error: {taken}", file=sys.stderr)
        return 2
    sup = Supervisor(entries, stop_timeout=args.stop_timeout, quiet=args.quiet)
    on_stop_signal(sup.stop)
    return sup.run()


def _router_port_taken(entries) -> str | None:
    """Why the router cannot listen, if its port is in use: a second `up` of the same file would otherwise
    restart its router forever ("Address already in use") while its services joined the first cell."""
    for e in entries:
        if not (e.is_router and e.ready):
            continue
        host, port = e.ready
        try:
            family, kind, _, _, address = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
            with socket.socket(family, kind) as probe:
                probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)   # a closed router's TIME_WAIT is no owner
                probe.bind(address)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                return (f"the router's port {host}:{port} is in use: another `sculptbot up` or `sculptbot router` "
                        f"runs there (`sculptbot status --connect tcp/{host}:{port} --robot ROBOT` lists its "
                        "services); stop it, or give this file's router another port")
    return None
