"""A bus session's settings and its opening: BusConfig, the standard flags that make one (--mode --connect
--listen --config --no-multicast-scouting, add_bus_args and config_from_args), the zenoh config they become,
and open_session (with the TLS refusals zenoh does not tell, sculptbot/runtime/security.py).
sculptbot/runtime/bus.py is the typed layer over a session.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import re
import threading
from dataclasses import dataclass, field
import zenoh

from sculptbot.runtime.ports import NAME

log = logging.getLogger("sculptbot.bus")

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"


@dataclass
class BusConfig:
    robot: str = "default"
    mode: str = "peer"
    connect: list[str] = field(default_factory=lambda: [DEFAULT_ROUTER])
    listen: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:0"])
    config_file: str | None = None
    multicast_scouting: bool = False
    shared_memory: bool | None = None  # None: zenoh's default (on)

    def to_args(self) -> list[str]:
        """The command-line flags that reproduce this config (the launcher passes them to children)."""
        args = ["--robot", self.robot, "--mode", self.mode]
        for e in self.connect:
            args += ["--connect", e]
        for e in self.listen if self.mode != "client" else ():   # a client listens nowhere (zenoh_config)
            args += ["--listen", e]
        if self.config_file:
            args += ["--config", self.config_file]
        args.append("--multicast-scouting" if self.multicast_scouting else "--no-multicast-scouting")
        if self.shared_memory is False:
            args.append("--no-shm")
        return args


ENDPOINT = re.compile(r"[a-z][a-z0-9+-]*/\S+")   # zenoh's locator form: PROTOCOL/ADDRESS, e.g. tcp/10.0.0.2:7447


def key_name(text: str) -> str:
    """argparse type of --robot and --name: one key chunk (ports.NAME), since it becomes part of every key."""
    if not NAME.fullmatch(text):
        raise argparse.ArgumentTypeError(f"{text!r}: letters, digits, _ . - only (it becomes part of every key)")
    return text


def key_expression(text: str) -> str:
    """argparse type of --topics: a zenoh key expression (fusion/**, camera/*/frame), checked by zenoh itself."""
    try:
        zenoh.KeyExpr(text)
    except Exception as exc:   # zenoh's ZError, which it does not export under one name
        reason = str(exc).splitlines()[0].split(" at /")[0]   # without the Rust source path
        raise argparse.ArgumentTypeError(f"{text!r} is not a key expression ({reason}); e.g. fusion/** or "
                                         "camera/*/frame") from None
    return text


PORTED = ("tcp", "udp", "tls", "quic", "ws")   # protocols whose address is HOST:PORT
# zenoh's link protocols (its docs' "Locators"); zenoh refuses another only when the session opens
# ("Unicast not supported for foo protocol"), which under `up` was a restart loop of every process.
PROTOCOLS = PORTED + ("unixsock-stream", "unixpipe", "serial", "vsock")


def endpoint_port(text: str) -> int | None:
    """The port of a HOST:PORT endpoint (metadata after ? or # ignored), or None for other protocols."""
    proto, _, address = text.partition("/")
    if proto not in PORTED:
        return None
    port = address.split("?")[0].split("#")[0].rpartition(":")[2]
    return int(port) if port.isdigit() else -1


def endpoint(text: str) -> str:
    """argparse type of --listen (and of the launch file's endpoints): PROTOCOL/ADDRESS, a port in 0..65535
    (0: any free one)."""
    if not ENDPOINT.fullmatch(text):
        raise argparse.ArgumentTypeError(f"{text!r} is not an endpoint: PROTOCOL/ADDRESS, e.g. tcp/10.0.0.2:7447")
    proto, _, address = text.partition("/")
    if proto not in PROTOCOLS:
        raise argparse.ArgumentTypeError(f"{text!r}: {proto!r} is not a zenoh protocol (one of "
                                         f"{', '.join(PROTOCOLS)}), e.g. tcp/10.0.0.2:7447")
    hostport = address.split("?")[0].split("#")[0]
    if proto in PORTED and (":" not in hostport or hostport.endswith("]")):   # tls/10.0.0.2, tcp/[::1]
        raise argparse.ArgumentTypeError(f"{text!r}: no port after the host; e.g. {proto}/{hostport or '10.0.0.2'}"
                                         ":7447 (the router listens on 7447 by default)")
    if proto in PORTED and not hostport.rpartition(":")[0].strip("[]"):
        raise argparse.ArgumentTypeError(f"{text!r}: no host before the port; e.g. {proto}/10.0.0.2:7447 (or "
                                         f"{proto}/0.0.0.0:PORT to listen on every interface)")
    port = endpoint_port(text)
    if port is not None and not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r}: {text.partition('/')[0]} endpoints are HOST:PORT with a port "
                                         "in 1..65535 (0 to listen on any free one), e.g. tcp/10.0.0.2:7447")
    return text


def connect_endpoint(text: str) -> str:
    """argparse type of --connect: an endpoint with a port one can connect to (not 0)."""
    endpoint(text)
    if endpoint_port(text) == 0:
        raise argparse.ArgumentTypeError(f"{text!r}: port 0 means 'any free port' to a listener; nothing can be "
                                         "connected to there. Give the router's port, e.g. tcp/10.0.0.2:7447")
    return text


NO_SUCH_FILE = "no such file"   # existing_file's refusal ends so: `up --dry-run --machine` only warns of it


def existing_file(text: str) -> str:
    if os.path.isdir(text):   # said as such: "no such file" sent the user looking for a file that is there
        raise argparse.ArgumentTypeError(f"{text}: is a folder; give a zenoh JSON5 config file")
    if not os.path.isfile(text):
        raise argparse.ArgumentTypeError(f"{text}: {NO_SUCH_FILE}")
    return text


def add_bus_args(parser: argparse.ArgumentParser) -> None:
    """The standard zenoh flags (as in zenoh-python's examples) plus --robot."""
    g = parser.add_argument_group("bus")
    g.add_argument("--robot", default="default", type=key_name, help="namespace: all keys are sculptbot/<robot>/...")
    g.add_argument("--mode", "-m", choices=["peer", "client", "router"], default=None,
                   help="zenoh mode (default: --config's, else peer)")
    g.add_argument("--connect", "-e", action="append", default=None, metavar="ENDPOINT", type=connect_endpoint,
                   help=f"endpoint to connect to (default: --config's, else {DEFAULT_ROUTER})")
    g.add_argument("--listen", "-l", action="append", default=None, metavar="ENDPOINT", type=endpoint,
                   help="endpoint to listen on (default: --config's, else tcp/127.0.0.1:0, loopback only)")
    g.add_argument("--config", "-c", dest="zenoh_config", default=None, type=existing_file,
                   help="zenoh JSON5 config file; a flag given beside it wins over the same setting in it")
    g.add_argument("--no-multicast-scouting", action="store_true", default=None,
                   help="disable multicast scouting (the default, unless --config enables it)")
    g.add_argument("--multicast-scouting", dest="no_multicast_scouting", action="store_false", default=None,
                   help="enable multicast scouting (finds peers on the LAN)")
    g.add_argument("--no-shm", action="store_true", help="disable zenoh shared memory transport")


RUST_SOURCE = re.compile(r"\s+at /\S+\.rs:\d+\.?")   # zenoh's errors end with where in its Rust code they arose


def zenoh_reason(exc: BaseException) -> str:
    """A zenoh error's text on one line, without its Rust source path."""
    return " ".join(RUST_SOURCE.sub("", str(exc)).split())[:400] or type(exc).__name__


def read_config_file(path: str) -> zenoh.Config:
    """zenoh's reading of a JSON5 config; a ValueError naming the file and zenoh's reason if it cannot."""
    if os.path.isdir(path):
        raise ValueError(f"--config {path}: is a folder; give a zenoh JSON5 config file")
    try:
        return zenoh.Config.from_file(path)
    except Exception as exc:   # zenoh's ZError, which it does not export under one name
        reason = zenoh_reason(exc)
        raise ValueError(f"--config {path}: zenoh cannot read it as a config: {reason}") from None


def config_file_settings(path: str, mode: str | None = None) -> dict:
    """The bus settings a zenoh config file sets, by BusConfig field: mode, connect, listen, multicast_scouting;
    a setting left at zenoh's own default is absent. An endpoint list given per mode ({peer: [...], ...}) is
    read for `mode`, else the file's mode, else peer."""
    conf, default = read_config_file(path), zenoh.Config()
    value = lambda key: json.loads(conf.get_json(key))
    out = {}
    if value("mode") is not None:
        out["mode"] = value("mode")
    for key, name in (("connect/endpoints", "connect"), ("listen/endpoints", "listen")):
        got = value(key)
        if got == json.loads(default.get_json(key)):
            continue
        if isinstance(got, dict):
            got = got.get(mode or out.get("mode", "peer"))
        if got:
            out[name] = [str(e) for e in got]
            check = connect_endpoint if name == "connect" else endpoint   # as the flags are checked
            for e in out[name]:
                try:
                    check(e)
                except argparse.ArgumentTypeError as exc:
                    raise ValueError(f"--config {path}: {name}/endpoints: {exc}") from None
    if value("scouting/multicast/enabled") is not None:
        out["multicast_scouting"] = bool(value("scouting/multicast/enabled"))
    return out


def check_tls(path: str) -> None:
    """A ValueError naming what in a config file's TLS settings would fail (security.config_problem)."""
    from sculptbot.runtime.security import config_problem
    problem = config_problem(path)
    if problem:
        raise ValueError(f"--config {problem}")


def config_from_args(args: argparse.Namespace) -> BusConfig:
    """A flag wins; a setting no flag gave comes from --config's file, else BusConfig's default (so a file's
    own mode and endpoints are used, and a flag beside it still overrides them)."""
    found = config_file_settings(args.zenoh_config, args.mode) if args.zenoh_config else {}
    if args.zenoh_config:
        check_tls(args.zenoh_config)
    cfg = BusConfig(robot=args.robot, mode=args.mode or found.get("mode", "peer"), config_file=args.zenoh_config,
                    multicast_scouting=(not args.no_multicast_scouting if args.no_multicast_scouting is not None
                                        else found.get("multicast_scouting", False)),
                    shared_memory=False if args.no_shm else None)
    connect, listen = args.connect or found.get("connect"), args.listen or found.get("listen")
    if args.listen and cfg.mode == "client":
        log.warning("--listen %s is not used in client mode: a client reaches everything through its router",
                    ", ".join(args.listen))
    if connect:
        cfg.connect = list(connect)
    if listen:
        cfg.listen = list(listen)
    return cfg


def zenoh_config(cfg: BusConfig) -> zenoh.Config:
    conf = read_config_file(cfg.config_file) if cfg.config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(cfg.mode))
    if cfg.connect:
        conf.insert_json5("connect/endpoints", json.dumps(cfg.connect))
    if cfg.listen and cfg.mode != "client":  # a client reaches everything through its router: it listens nowhere
        conf.insert_json5("listen/endpoints", json.dumps(cfg.listen))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    # zenoh-ext advanced publishers (retained state, custodian.py) stamp their samples: they need timestamps.
    conf.insert_json5("timestamping/enabled", "true")
    if cfg.shared_memory is not None:
        conf.insert_json5("transport/shared_memory/enabled", json.dumps(cfg.shared_memory))
    return conf


_zenoh_log_started = False


def open_session(cfg: BusConfig) -> zenoh.Session:
    global _zenoh_log_started
    if not _zenoh_log_started:
        # Errors only; the shared-memory watchdog's "timer overrun" (it woke late on a loaded CPU, nothing was
        # lost) is left out unless SCULPTBOT_VERBOSE=1 (`sculptbot --verbose`). RUST_LOG overrides both.
        quiet = os.environ.get("SCULPTBOT_VERBOSE") != "1"
        zenoh.init_log_from_env_or("error,zenoh_shm::watchdog=off" if quiet else "error")
        _zenoh_log_started = True
    conf = zenoh_config(cfg)
    wait = json.loads(conf.get_json("connect/timeout_ms"))
    wait = wait.get(cfg.mode) if isinstance(wait, dict) else wait
    if cfg.mode == "client" and isinstance(wait, (int, float)) and wait > 5000:   # say what the silence is
        log.info("connecting to the router at %s (zenoh waits up to %.0f s for it)", ", ".join(cfg.connect), wait / 1e3)
    secured = [e for e in cfg.connect if e.startswith("tls/")] if cfg.config_file else []
    plain = [e for e in cfg.connect if e.startswith("tcp/")] if cfg.config_file else []
    try:
        return _open_telling_refusals(conf, cfg, secured, plain) if secured or plain else zenoh.open(conf)
    except SessionOpenError:
        raise
    except Exception as exc:   # zenoh's ZError: say which session could not open, on which endpoints
        reason = zenoh_reason(exc)
        if "shm" in reason.lower() and cfg.shared_memory is not False:
            # Its segment is a file in /dev/shm: a file-size limit (`ulimit -f`) or a full /dev/shm refuses it
            # ("Unable to create POSIX shm segment: OS error 27"), naming neither the cause nor the way round.
            reason += ("; zenoh's shared memory could not be set up (a file-size limit, `ulimit -f`, or a full "
                       "/dev/shm?): --no-shm runs without it")
        raise SessionOpenError(f"{reason} [{describe(cfg)}]") from None


TLS_PROBE_AFTER_S = 2.0   # a session a router accepts opens well within it


def _open_telling_refusals(conf: zenoh.Config, cfg: BusConfig, secured: list[str],
                           plain: list[str] = ()) -> zenoh.Session:
    """zenoh.open, and if it has not returned after TLS_PROBE_AFTER_S, one TLS handshake of our own with the
    routers at `secured` (security.handshake_problem): a router that refuses this config's certificates
    fails the open at once, saying why, instead of after zenoh's minute of silence; and at `plain` (tcp/
    endpoints given beside a config file), a router that speaks TLS there is named. The abandoned open goes
    on in its thread and closes whatever it gets."""
    from sculptbot.runtime.security import handshake_problem, plain_endpoint_speaks_tls
    lock, done = threading.Lock(), threading.Event()
    outcome: dict = {}

    def opener() -> None:
        try:
            session, error = zenoh.open(conf), None
        except Exception as exc:
            session, error = None, exc
        with lock:
            if outcome.get("abandoned"):
                if session is not None:
                    session.close()
                return
            outcome.update(session=session, error=error)
            done.set()

    threading.Thread(target=opener, name="zenoh-open", daemon=True).start()
    if not done.wait(TLS_PROBE_AFTER_S):
        problem = handshake_problem(cfg.config_file, secured) if secured else None
        tls_there = None if problem or done.is_set() else plain_endpoint_speaks_tls(list(plain))
        if tls_there:
            problem = (f"the router at {tls_there} speaks TLS, and this session connects there with plain TCP: "
                       f"--connect tls/{tls_there.split('/', 1)[1]}")
        with lock:
            if problem and not done.is_set():
                outcome["abandoned"] = True
                raise SessionOpenError(f"{problem} [{describe(cfg)}]")
    done.wait()
    if outcome["error"] is not None:
        raise outcome["error"]
    return outcome["session"]


class SessionOpenError(RuntimeError):
    """zenoh refused to open a session; the text ends with the mode, endpoints and config file it was given."""


def describe(cfg: BusConfig) -> str:
    """The session's settings in the flags' words: what to check when it reaches nothing."""
    parts = [f"--mode {cfg.mode}", "--connect " + ", ".join(cfg.connect) if cfg.connect else "no --connect"]
    if cfg.mode != "client" and cfg.listen:
        parts.append("--listen " + ", ".join(cfg.listen))
    if cfg.config_file:
        parts.append(f"--config {cfg.config_file}")
    return "; ".join(parts)
