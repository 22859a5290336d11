"""A thin typed layer over zenoh-python.

Keys are namespaced per robot: topic "camera/cam0/frames" on robot "cell1" is the Zenoh key
"sculptbot/cell1/camera/cam0/frames". Runtime keys start with "_" (heartbeats, liveliness, query traces,
service info), so `sculptbot/<robot>/**` is everything a recorder needs.

The default session is local: peer mode, connecting to a router on 127.0.0.1:7447 (`sculptbot router`, which
`sculptbot up` starts), listening on a loopback port, multicast scouting off. Nothing leaves the machine
unless the user passes --connect/--listen/--config.
"""
from __future__ import annotations

import argparse
import itertools
import json
import logging
import os
import queue
import re
import threading
import time
import uuid
import weakref
from dataclasses import dataclass, field
from typing import Callable

import zenoh
import zenoh.ext

from sculptbot.runtime import messages
from sculptbot.runtime.messages import Header, MessageError, decode, encode, encode_into
from sculptbot.runtime.messages import new_header
from sculptbot.runtime.ports import NAME, Endpoint, Topic
from sculptbot.runtime.schemas import ErrorReply, QueryTrace, ServiceInfo

log = logging.getLogger("sculptbot.bus")

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
TRACE, HEARTBEAT, LIVE, INFO = "_trace", "_heartbeat", "_live", "_info"
RETAINED = "_retained"  # the custodian's queryable: _retained/<a retained output's topic> (custodian.py)


MISSING_AFTER_S = 8.0   # a query with no live service on its namespace fails after this (issue: within 10 s)
CHECK_EVERY_S = 2.0     # from then on, a pending query checks this often that its server is still live
# Processes that hold a liveliness token but answer no queries (and no info query): with only these live, no
# one is left to answer.
SILENT_SERVICES = frozenset({"recorder", "custodian"})


# Every Bus not closed yet: close_all() at a command's end (apps/cli.py), since a zenoh session left open
# (an interrupt between opening and the `with` that closes it) holds the interpreter's exit for ever.
_OPEN: "weakref.WeakSet[Bus]" = weakref.WeakSet()


def open_buses() -> set:
    return set(_OPEN)


def close_all(keep: set = frozenset()) -> None:
    """Close every Bus still open but those in `keep` (open_buses() before: what a caller's caller holds)."""
    for bus in list(_OPEN):
        if bus in keep:
            continue
        try:
            bus.close()
        except Exception as exc:
            log.debug("closing a bus left open: %s", exc)


class _ServerWatch:
    """Whether anyone is left to answer a query (Bus.query): looked up from MISSING_AFTER_S after it was sent,
    then every CHECK_EVERY_S, and only while this session reaches a router or peer (its own lost link hides
    every token). `pending`: a queryable has the query (zenoh's get is still open).

    Nothing has it (the get closed with no reply, and is re-sent): it fails at once when no service is live, or
    none serves the topic. Otherwise only at two looks in a row: no service but silent ones is live, or the
    instances that served the topic at an earlier look are all gone. While something has the query, a late
    info reply is no sign of anything (a busy service answers it late)."""

    def __init__(self, bus: "Bus", topic: str, start: float):
        self.bus, self.topic = bus, topic
        self.next = start + MISSING_AFTER_S
        self.servers: set[tuple[str, str]] | None = None   # (service, instance) serving the topic
        self.bad_once = False   # the last look already found no one to answer

    def problem(self, pending: bool) -> str | None:
        now = time.monotonic()
        if now < self.next:
            return None
        self.next = now + CHECK_EVERY_S
        if not self.bus.reached():
            self.bad_once = False
            return None
        immediate = not pending and self.servers is None   # the old rule of a query no one took: at once
        problem = self._look(pending)
        if problem is None or immediate:
            self.bad_once = False
            return problem
        if not self.bad_once:   # once more before giving up: a liveliness update may be on its way
            self.bad_once = True
            return None
        return problem

    def _look(self, pending: bool) -> str | None:
        key, robot = self.bus.key(self.topic), self.bus.cfg.robot
        live = set(self.bus.live_services(timeout=0.5))
        if self.servers is not None:
            if self.servers & live:
                return None
            went = ", ".join(sorted({s for s, _ in self.servers}))
            return (f"no reply on {key}: {went}, which had the query, went away before answering (its liveliness "
                    "token is gone: stopped, killed or restarting; a new instance did not get the query)")
        if not live:
            return (f"no reply on {key}: no service is running on robot namespace {robot!r} (no liveliness token "
                    f"after {MISSING_AFTER_S:.0f} s; is the cell up, and is --robot right?)")
        if self.topic.startswith("_"):   # the runtime's own keys: no service declares them
            return None
        names = {s for s, _ in live}
        none_serves = (f"no reply on {key}: no live service on robot namespace {robot!r} serves {self.topic} "
                       f"(live: {', '.join(sorted(names))}); is it running, or restarting?")
        if names <= SILENT_SERVICES:
            return none_serves
        serving = self.bus.serving(self.topic)
        if serving == [] and not pending:
            return none_serves
        self.servers = {(s, i) for s, i in live if s in (serving or ())} or None   # none seen live: look again
        return None


class QueryError(RuntimeError):
    """A query got an error reply, or no reply at all."""

    def __init__(self, text: str, kind: str = "error"):
        super().__init__(text)
        self.kind = kind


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


def existing_file(text: str) -> str:
    if not os.path.isfile(text):
        raise argparse.ArgumentTypeError(f"{text}: no such file")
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
    try:
        return _open_telling_refusals(conf, cfg, secured) if secured else zenoh.open(conf)
    except SessionOpenError:
        raise
    except Exception as exc:   # zenoh's ZError: say which session could not open, on which endpoints
        raise SessionOpenError(f"{zenoh_reason(exc)} [{describe(cfg)}]") from None


TLS_PROBE_AFTER_S = 2.0   # a session a router accepts opens well within it


def _open_telling_refusals(conf: zenoh.Config, cfg: BusConfig, secured: list[str]) -> zenoh.Session:
    """zenoh.open, and if it has not returned after TLS_PROBE_AFTER_S, one TLS handshake of our own with the
    routers at `secured` (security.handshake_problem): a router that refuses this config's certificates
    fails the open at once, saying why, instead of after zenoh's minute of silence. The abandoned open goes
    on in its thread and closes whatever it gets."""
    from sculptbot.runtime.security import handshake_problem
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
        problem = handshake_problem(cfg.config_file, secured)
        with lock:
            if problem and not done.is_set():
                outcome["abandoned"] = True
                raise SessionOpenError(f"{problem} [{describe(cfg)}]")
    done.wait()
    if outcome["error"] is not None:
        raise outcome["error"]
    return outcome["session"]


class LinkWatch:
    """Says in a service's log what its session reaches: a warning when it has reached no router or peer
    `after_s` after it started (again every `repeat_s` while that lasts), one when it loses every one it
    had, and a line when it reaches one again. Zenoh keeps reconnecting by itself; until it does, nothing is
    sent or received, and the service's heartbeats say "serving" to no one."""

    def __init__(self, bus: "Bus", logger: logging.Logger, after_s: float = 3.0, repeat_s: float = 60.0):
        self.bus, self.log, self.after_s, self.repeat_s = bus, logger, after_s, repeat_s
        self.started = self.next_warning = time.monotonic() + after_s
        self.was_reached = False
        self.warned = False

    def check(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        if self.bus.cfg.mode == "router":   # a router is what others reach; alone it waits for them
            return
        reached = self.bus.reached()
        where = describe(self.bus.cfg)
        if reached:
            if self.warned:
                self.log.info("reached a router or peer again [%s]", where)
            self.was_reached, self.warned = True, False
            return
        if self.was_reached:
            self.log.warning("lost every router and peer it reached [%s]; zenoh is reconnecting, and until then "
                             "nothing is sent or received", where)
            self.was_reached, self.warned, self.next_warning = False, True, now + self.repeat_s
        elif now >= self.next_warning:
            self.log.warning("has reached no router or peer %.0f s after starting [%s]: is `sculptbot up` or "
                             "`sculptbot router` running there, and --connect right? Still trying",
                             now - self.started + self.after_s, where)
            self.warned, self.next_warning = True, now + self.repeat_s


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


MSGPACK = "application/msgpack"
_encodings: dict[tuple, zenoh.Encoding] = {}


def encoding_for(schema: str | None = None, version: int | None = None) -> zenoh.Encoding:
    """The zenoh Encoding every put, query and reply carries: msgpack and the schema, e.g.
    "application/msgpack;sculptbot.PointCloud/1", so zenoh tools and bridges can tell types apart."""
    key = (schema, version)
    enc = _encodings.get(key)
    if enc is None:
        enc = _encodings[key] = zenoh.Encoding(f"{MSGPACK};{schema}/{version}" if schema else MSGPACK)
    return enc


def encoding_of(msg_or_payload) -> zenoh.Encoding:
    """The Encoding of a message, or of an encoded payload (its schema peeked; plain msgpack if it has none)."""
    if isinstance(msg_or_payload, (bytes, bytearray, memoryview)):
        try:
            schema, version, _ = messages.peek_schema(bytes(msg_or_payload))
        except MessageError:
            return encoding_for()
        return encoding_for(schema, version) if isinstance(schema, str) and isinstance(version, int) else encoding_for()
    return encoding_for(msg_or_payload.SCHEMA, msg_or_payload.VERSION)


class Publisher:
    """Typed publisher: fills in the header (instance id, per-publisher sequence, publish time)."""

    def __init__(self, bus: "Bus", topic: str, cls: type | None, retained: bool = False):
        self.bus, self.topic, self.cls = bus, topic, cls
        self.key = bus.key(topic)
        if retained:  # the last sample stays available to late joiners that ask for history
            self._pub = zenoh.ext.declare_advanced_publisher(
                bus.session, self.key, congestion_control=zenoh.CongestionControl.BLOCK,
                cache=zenoh.ext.CacheConfig(max_samples=1), publisher_detection=True)
        else:
            self._pub = bus.session.declare_publisher(self.key, congestion_control=zenoh.CongestionControl.BLOCK)
        self._seq = itertools.count(1)
        # A payload with a large array is encoded into this reused buffer (zenoh copies it during put): see
        # messages.encode_into. One buffer per publisher, the size of its last such message.
        self._buffer: bytearray | None = None
        self._buffer_lock = threading.Lock()

    def put(self, msg) -> messages.Message:
        if self.cls is not None and not isinstance(msg, self.cls):
            raise TypeError(f"publisher on {self.topic} sends {self.cls.__name__}, not {type(msg).__name__}")
        msg = msg.with_header(new_header(self.bus.instance, next(self._seq), self.bus.clock(), msg.header.cause))
        encoding = encoding_of(msg)
        if not self._buffer_lock.acquire(blocking=False):  # another thread is putting: no shared buffer
            self._pub.put(encode(msg), encoding=encoding)
            return msg
        try:
            payload = encode_into(msg, self._buffer)
            if type(payload) is bytearray:
                self._buffer = payload
            self._pub.put(payload, encoding=encoding)
        finally:
            self._buffer_lock.release()
        return msg

    def put_raw(self, payload: bytes) -> None:
        self._pub.put(payload, encoding=encoding_of(payload))

    def close(self):
        self._pub.undeclare()


class IncomingQuery:
    """A query received by a queryable. Reply exactly once; the reply and the request are traced."""

    def __init__(self, bus: "Bus", topic: str, zquery: zenoh.Query):
        self.bus, self.topic, self._q = bus, topic, zquery
        self.payload = zquery.payload.to_bytes() if zquery.payload is not None else b""
        self.request_header = Header()
        self.replied = False
        try:
            self.request_header = messages.peek_schema(self.payload)[2]
        except MessageError:
            pass  # decode() will report it properly to whoever handles the query
        self.bus.trace(topic, "request", self.request_header, self.payload)

    def decode(self, cls: type | None = None):
        return decode(self.payload, expect=cls)

    def reply(self, msg) -> None:
        msg = msg.with_header(Header(self.bus.instance, next(self.bus._reply_seq), self.bus.clock(), msg.header.cause))
        data = encode(msg)
        self._finish("reply", data, lambda: self._q.reply(self._q.key_expr, data, encoding=encoding_of(msg)))

    def reply_error(self, text: str, kind: str = "error", cause=()) -> None:
        """`cause`: the Header.cause of the service's ErrorReply (service.Causes), kept for replay."""
        data = encode(ErrorReply(error=text, kind=kind).with_header(
            Header(self.bus.instance, next(self.bus._reply_seq), self.bus.clock(), cause)))
        self._finish("error", data, lambda: self._q.reply_err(data, encoding=encoding_for(ErrorReply.SCHEMA,
                                                                                            ErrorReply.VERSION)))

    def _finish(self, role: str, data: bytes, send: Callable) -> None:
        if self.replied:
            raise RuntimeError(f"query on {self.topic} answered twice")
        self.replied = True
        try:
            send()
        finally:
            self._q.drop()  # finalise now, or the caller waits for its full timeout
        self.bus.trace(self.topic, role, self.request_header, data)


class Bus:
    """One zenoh session, namespaced by robot, with typed publish/subscribe and query/reply."""

    def __init__(self, cfg: BusConfig | None = None, instance: str | None = None,
                 clock: Callable[[], int] = time.time_ns, session: zenoh.Session | None = None):
        self.cfg = cfg or BusConfig()
        self.instance = instance or uuid.uuid4().hex[:12]
        self.clock = clock
        self.session = session or open_session(self.cfg)
        self.prefix = f"sculptbot/{self.cfg.robot}"
        self._query_seq = itertools.count(1)
        self._reply_seq = itertools.count(1)
        self._trace_pubs: dict[str, Publisher] = {}
        self._trace_lock = threading.Lock()
        self._declared: list = []
        self._live: set | None = None  # liveliness tokens seen, once live_services() is first called
        self._live_setup = threading.Lock()
        _OPEN.add(self)

    # ----------------------------------------------------------------------------------- keys
    def key(self, topic: str) -> str:
        return f"{self.prefix}/{topic}"

    def topic_of(self, key: str) -> str:
        return key[len(self.prefix) + 1:] if key.startswith(self.prefix + "/") else key

    # ----------------------------------------------------------------------------------- pub/sub
    def publisher(self, topic: str | Topic, cls: type | None = None, retained: bool = False) -> Publisher:
        """retained=True: a zenoh-ext advanced publisher that keeps its last sample for late joiners. A typed
        Topic (ports.py) brings its type and retention."""
        if isinstance(topic, Topic):
            topic, cls, retained = topic.topic, cls or topic.type, retained or topic.retained
        pub = Publisher(self, topic, cls, retained)
        self._declared.append(pub)
        return pub

    def subscribe(self, topic: str | Topic, callback: Callable, cls: type | None = None, raw: bool = False,
                  history: bool = False):
        """callback(msg) per sample; with raw=True, callback(topic, payload_bytes). Runs on zenoh's thread:
        keep it short (enqueue and return), or the session's receive path stalls. history=True: a zenoh-ext
        advanced subscriber that first gets what retained publishers (service.Output retained) cached. A typed
        Topic (ports.py) brings its type."""
        if isinstance(topic, Topic):
            topic, cls = topic.topic, cls if cls is not None or raw else topic.type
        def on_sample(sample: zenoh.Sample):
            payload = sample.payload.to_bytes()
            if raw:
                callback(self.topic_of(str(sample.key_expr)), payload)
                return
            try:
                msg = decode(payload, expect=cls)
            except MessageError as exc:
                log.warning("dropping malformed message on %s: %s", sample.key_expr, exc)
                return
            callback(msg)
        if history:
            sub = zenoh.ext.declare_advanced_subscriber(
                self.session, self.key(topic), on_sample,
                history=zenoh.ext.HistoryConfig(detect_late_publishers=True))
        else:
            sub = self.session.declare_subscriber(self.key(topic), on_sample)
        self._declared.append(sub)
        return sub

    # ----------------------------------------------------------------------------------- queries
    def queryable(self, topic: str, on_query: Callable[[IncomingQuery], None]):
        """on_query(IncomingQuery) runs on zenoh's thread; it may hand the query to another thread, which must
        then reply (or reply_error)."""
        qbl = self.session.declare_queryable(self.key(topic), lambda q: on_query(IncomingQuery(self, topic, q)))
        self._declared.append(qbl)
        return qbl

    def serve(self, topic: str, handler: Callable, request_cls: type | None = None):
        """A queryable answering on zenoh's thread: handler(request) -> reply message. Errors become replies."""
        def on_query(q: IncomingQuery):
            try:
                q.reply(handler(q.decode(request_cls)))
            except MessageError as exc:
                q.reply_error(f"bad request on {topic}: {exc}", "bad_request")
            except Exception as exc:  # the service stays up; the caller learns why
                log.exception("query handler on %s failed", topic)
                q.reply_error(f"{type(exc).__name__}: {exc}", "failed")
        return self.queryable(topic, on_query)

    def query(self, topic: str | Endpoint, request, reply_cls: type | None = None, timeout: float = 5.0):
        """Send a typed request; return the typed reply. Raises QueryError for an error reply or no reply.

        A session that has just opened may not know the route to a queryable yet, and zenoh then returns
        no reply at once: such a query is re-sent until `timeout` has passed. From MISSING_AFTER_S on, it
        fails at once ("missing") when no one is left to answer (_ServerWatch): no service holds a liveliness
        token on this robot namespace (a wrong --robot, or no cell running), none serves the topic, or the
        instances that served it when the query was sent have gone (killed, restarted: their query is lost),
        instead of waiting out a long timeout. topic: a
        name (`key?a=b`: with selector parameters, which the queryable may read), or a typed Endpoint (ports.py:
        then its reply type unless reply_cls is given)."""
        if isinstance(topic, Endpoint):
            topic, reply_cls = topic.topic, reply_cls or topic.reply
        topic, _, parameters = topic.partition("?")   # "key?a=b": selector parameters ride with the key
        selector = self.key(topic) + (f"?{parameters}" if parameters else "")
        req = request.with_header(Header(self.instance, next(self._query_seq), self.clock(), request.header.cause))
        payload = encode(req)
        start = time.monotonic()
        deadline = start + timeout
        watch = _ServerWatch(self, topic, start)

        def failed(text: str, kind: str) -> QueryError:
            # No reply came, so no queryable traced one: say on the trace key what this query got, so that a
            # recording holds it and a replayed service's query fails the same way (replay_check.py).
            try:
                self.trace(topic, "failed", req.header, encode(ErrorReply(error=text, kind=kind).with_header(
                    Header(self.instance, 0, self.clock(), req.header.cause))))
            except Exception as exc:   # a closing session: the caller still learns why its query failed
                log.debug("could not trace the failed query on %s: %s", topic, exc)
            return QueryError(text, kind)
        while True:
            # The replies come through a queue, so that a long wait can look up between them whether anyone
            # is left to answer (a killed cell: its queries would otherwise wait out their whole timeout).
            replies: queue.SimpleQueue = queue.SimpleQueue()
            self.session.get(selector, payload=payload, encoding=encoding_of(req),
                             timeout=max(deadline - time.monotonic(), 0.01),
                             handler=zenoh.handlers.Callback(lambda r, q=replies: q.put(r),
                                                             lambda q=replies: q.put(None)))
            while True:
                try:
                    reply = replies.get(timeout=min(CHECK_EVERY_S, max(deadline - time.monotonic(), 0.01)))
                except queue.Empty:
                    problem = watch.problem(pending=True)
                    if problem:
                        raise failed(problem, "missing") from None
                    continue
                if reply is None:   # every queryable has answered, or zenoh's timeout has passed
                    break
                if reply.ok is not None:
                    return decode(reply.ok.payload.to_bytes(), expect=reply_cls)
                try:
                    err = decode(reply.err.payload.to_bytes(), expect=ErrorReply)
                except MessageError:
                    text = reply.err.payload.to_bytes().decode(errors="replace")
                    if text == "Timeout":   # zenoh's own: a queryable got it and had not answered by the timeout
                        raise failed(f"no reply on {self.key(topic)} within {timeout} s: the service has the "
                                     "query and had not answered (it may still be working on it)", "timeout") from None
                    raise QueryError(text) from None
                raise QueryError(err.error, err.kind)
            if deadline - time.monotonic() < 0.05:
                raise failed(f"no reply on {self.key(topic)} within {timeout} s (is the service running?)", "timeout")
            problem = watch.problem(pending=False)   # no route yet (a session just opened), or no one serves it
            if problem:
                raise failed(problem, "missing")
            time.sleep(0.05)

    def service_infos(self, timeout: float = 1.0) -> list[ServiceInfo]:
        """The ServiceInfo of each live service, as each answers for itself on its own key (one get, to every
        queryable, unconsolidated; sculptbot/runtime/live.py run_live answers it)."""
        infos = []
        for reply in self.session.get(self.key(f"{INFO}/*/*"), target=zenoh.QueryTarget.ALL,
                                      consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout):
            if reply.ok is None:
                continue
            try:
                infos.append(decode(reply.ok.payload.to_bytes(), expect=ServiceInfo))
            except MessageError:
                continue
        return infos

    def serving(self, topic: str, timeout: float = 1.0) -> list[str] | None:
        """The live services whose ServiceInfo declares queryable `topic` (None if no info could be read)."""
        infos = self.service_infos(timeout)
        return [i.service for i in infos if topic in (i.queryables or {}).values()] if infos else None

    # ----------------------------------------------------------------------------------- runtime keys
    def trace(self, topic: str, role: str, request_header: Header, payload: bytes) -> None:
        with self._trace_lock:
            pub = self._trace_pubs.get(topic)
            if pub is None:
                pub = self._trace_pubs[topic] = self.publisher(f"{TRACE}/{topic}", QueryTrace)
            pub.put(QueryTrace(key=topic, role=role, request_source=request_header.source,
                                           request_seq=request_header.seq, payload=payload))

    def keep(self, declared):
        """Hold a zenoh declaration made on self.session (a raw queryable, a subscriber): undeclared by close()."""
        self._declared.append(declared)
        return declared

    def liveliness_token(self, service: str):
        token = self.session.liveliness().declare_token(self.key(f"{LIVE}/{service}/{self.instance}"))
        self._declared.append(token)
        return token

    def live_services(self, timeout: float = 1.0) -> list[tuple[str, str]]:
        """(service, instance) for every liveliness token under this robot.

        Kept current by a liveliness subscriber (declared on the first call, with history), because a
        liveliness get alone sometimes answers empty at once with zenoh 1.10.2 (seen about one call in
        five); the first call also asks with a get, and waits up to `timeout` for the answers."""
        with self._live_setup:   # one thread sets it up; the others wait for it filled, not an empty set
            if self._live is None:
                live: set = set()

                def on_token(sample: zenoh.Sample):
                    parts = self.topic_of(str(sample.key_expr)).split("/")
                    if len(parts) == 3:
                        with self._trace_lock:
                            (live.add if sample.kind == zenoh.SampleKind.PUT else live.discard)((parts[1], parts[2]))
                self._declared.append(self.session.liveliness().declare_subscriber(
                    self.key(f"{LIVE}/**"), on_token, history=True))
                for reply in self.session.liveliness().get(self.key(f"{LIVE}/**"), timeout=timeout):
                    if reply.ok is not None:
                        on_token(reply.ok)
                self._live = live
        with self._trace_lock:
            return sorted(self._live)

    def reached(self) -> bool:
        """Whether this session is connected to a router or a peer now (what `sculptbot status` checks)."""
        info = self.session.info
        return bool(list(info.routers_zid()) or list(info.peers_zid()))

    def close(self) -> None:
        for d in reversed(self._declared):
            try:
                d.undeclare()
            except Exception:
                pass
        self._declared.clear()
        _OPEN.discard(self)
        self.session.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
