"""The launch file of `sculptbot up`, parsed into dataclasses (the format is in launch.py's docstring).

Every mistake is a LaunchError naming the file and line, and the entry it is in:
`mycell.yaml:14: services[2] (cam0): unknown keys ['srial'] (known: ...)`, for a camera entry with `srial:`. YAML itself would take the
last of two equal keys silently; here a repeated key is an error too.
"""
from __future__ import annotations

import argparse
import collections.abc
import json
import os
import reprlib

from dataclasses import dataclass, field, fields, replace

import yaml

from sculptbot.runtime.config_types import read_exponents_as_numbers
from sculptbot.runtime.session import connect_endpoint, endpoint, endpoint_port
from sculptbot.runtime.ports import NAME

RESERVED = {"router", "up", "custodian"}  # the names `up` prefixes its own, the router's and the custodian's lines with
MODES = {"peer", "client", "router"}
# A hung service (a deadlocked handler, a stopped process) keeps its liveliness token and answers nothing;
# the longest handler measured blocks its loop for about 3 s (the model scoring a cem step), the sculpt
# loop retries for 180 s, so a minute tells a hang from work and leaves time to restart and carry on.
WATCHDOG_DEFAULT_S, WATCHDOG_MAX_S = 60.0, 86400.0


class LaunchError(ValueError):
    """A launch file that cannot be started as written."""


@dataclass(frozen=True)
class BusSettings:
    """Bus settings of `bus` or `machines.NAME`; None: not set here (a machine's settings override the
    top-level ones only where set)."""
    mode: str | None = None
    connect: tuple[str, ...] | None = None
    listen: tuple[str, ...] | None = None
    config: str | None = None  # a zenoh JSON5 file
    no_shm: bool | None = None
    multicast_scouting: bool | None = None

    def over(self, base: "BusSettings") -> "BusSettings":
        """These settings where set, else base's."""
        return replace(base, **{f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) is not None})


@dataclass(frozen=True)
class RouterSpec:
    listen: tuple[str, ...] = ()  # empty: the default router endpoint
    connect: tuple[str, ...] = ()
    machines: tuple[str, ...] = ()  # empty: one-host mode only (`up --machine` refuses an unplaced router)
    restart: bool = True
    config: str | None = None
    where: str = field(default="", compare=False)  # "file:line", for plan()'s errors


@dataclass(frozen=True)
class CustodianSpec:
    """`custodian: {machine: NAME}`: where the custodian (retained state across restarts) runs; by default
    beside the router. `custodian: false`: none (LaunchFile.custodian is None)."""
    machines: tuple[str, ...] = ()  # empty: the router's machine
    where: str = field(default="", compare=False)  # "file:line", for plan()'s errors


@dataclass(frozen=True)
class ServiceSpec:
    name: str
    kind: str
    backend: str | None = None  # passed as config key "backend"
    config: dict = field(default_factory=dict)
    machines: tuple[str, ...] = ()  # labels; "*" for every machine; empty: one-host mode only
    restart: bool = True
    args: tuple[str, ...] = ()
    where: str = ""  # "file:line" of the entry, for later error messages
    identity: str | None = None  # with `security:`, the certificate it connects with (default: by kind)
    # `up` kills and restarts a service whose event loop sent no heartbeat for this long (hung); 0: never.
    watchdog_s: float = WATCHDOG_DEFAULT_S

    def full_config(self) -> dict:
        """The config the service is started with: `config`, plus `backend` when given."""
        return {**self.config, **({"backend": self.backend} if self.backend is not None else {})}


@dataclass(frozen=True)
class SecuritySpec:
    """`security: {certs: DIR}`: every link mutual TLS with the certificates `sculptbot certs init DIR` made,
    zenoh's access control in the router (sculptbot/runtime/security.py). DIR is relative to the file."""
    certs: str


@dataclass
class LaunchFile:
    robot: str = "default"
    security: SecuritySpec | None = None
    router: RouterSpec | None = field(default_factory=RouterSpec)  # None: `router: false`, one runs elsewhere
    custodian: CustodianSpec | None = field(default_factory=CustodianSpec)
    bus: BusSettings = field(default_factory=BusSettings)
    machines: dict[str, BusSettings] = field(default_factory=dict)
    services: list[ServiceSpec] = field(default_factory=list)
    path: str = ""


# ----------------------------------------------------------------------------------------- YAML with lines

class _Mapping(dict):
    """A YAML mapping that remembers where it and each of its keys are (1-based lines)."""
    line: int = 0
    key_lines: dict

    def line_of(self, key) -> int:
        return self.key_lines.get(key, self.line)


class _Loader(yaml.SafeLoader):
    pass


def _mapping(loader: _Loader, node: yaml.MappingNode) -> _Mapping:
    # Repeats are looked for among the keys written here, before merging: a key merged in (`<<: *defaults`)
    # is one this mapping may override, as YAML's merge keys mean.
    written = {}
    for key_node, _ in node.value:
        if key_node.tag == "tag:yaml.org,2002:merge":
            continue
        key, line = loader.construct_object(key_node, deep=True), key_node.start_mark.line + 1
        if not isinstance(key, collections.abc.Hashable):
            raise LaunchError(f"{loader.name}:{line}: a key is a {type(key).__name__} ({_shown(key)}); keys are names")
        if key in written:
            raise LaunchError(f"{loader.name}:{line}: key {key!r} given twice (first on line {written[key]})")
        written[key] = line
    loader.flatten_mapping(node)  # the merged pairs first, then the written ones, which win
    merged = len(node.value) - len(written)
    out = _Mapping()
    out.line, out.key_lines = node.start_mark.line + 1, {}
    for i, (key_node, value_node) in enumerate(node.value):
        key = loader.construct_object(key_node, deep=True)
        if i < merged and key in out:
            continue  # `<<: [*a, *b]`: the first mapping listed wins
        out[key] = loader.construct_object(value_node, deep=True)
        out.key_lines[key] = key_node.start_mark.line + 1
    return out


_Loader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _mapping)
read_exponents_as_numbers(_Loader)   # 1e-3, 1.0e12 are numbers, as in YAML 1.2 (config_types.py)


# A launch file is a page or two of YAML (launch/sim.yaml: 2 KB); a bigger one is no launch file (a log, a
# recording named by mistake), and PyYAML takes about 0.5 s a MB to refuse it.
MAX_FILE_BYTES = 1 << 20


def _read(path: str) -> bytes:
    """The file's bytes, refused as a launch file past MAX_FILE_BYTES (read no further: /dev/zero has no end).
    A pipe is read as a file (`sculptbot up <(envsubst < cell.yaml.in)`). OSError when it cannot be read."""
    if os.path.isdir(path):
        raise LaunchError(f"{path}: is a folder, not a launch file (YAML)")
    with open(path, "rb") as f:
        raw = f.read(MAX_FILE_BYTES + 1)
    if len(raw) > MAX_FILE_BYTES:
        raise LaunchError(f"{path}: more than {MAX_FILE_BYTES >> 20} MB, so not a launch file (those are a few KB "
                          "of YAML)")
    return raw


def load_launch(path: str) -> LaunchFile:
    """Read and check a launch file. OSError when it cannot be read, LaunchError for anything wrong in it
    (a YAML syntax error included, with its line)."""
    raw = _read(path)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise LaunchError(f"{path}: not a launch file (YAML text): byte {exc.start} is not UTF-8") from None
    try:
        loader = _Loader(text)
        loader.name = path
        try:
            doc = loader.get_single_data()
        finally:
            loader.dispose()
    except RecursionError:   # PyYAML composes nested nodes recursively: about 250 levels here
        raise LaunchError(f"{path}: not a launch file: lists or mappings nested too deeply for its reader") from None
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark
        raise LaunchError(f"{path}:{mark.line + 1 if mark else '?'}: not valid YAML: {exc.problem}") from None
    except yaml.YAMLError as exc:   # the reader's (a control character in the text), which marks no line
        raise LaunchError(f"{path}: not valid YAML: {' '.join(str(exc).split())[:200]}") from None
    try:
        return validate(doc if doc is not None else {}, where=path)
    except RecursionError:   # aliases of aliases: each node shallow for the reader, the value ~1000 levels deep
        raise LaunchError(f"{path}: not a launch file: its values nest too deeply (aliases of aliases?)") from None


# ----------------------------------------------------------------------------------------- checking

_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxstring, _REPR.maxother = 3, 80, 80


def _shown(value) -> str:
    """A value for an error message, cut short: YAML aliases can make a small file hold a value whose
    repr() runs to gigabytes (nested lists of `*alias`, a billion laughs)."""
    return _REPR.repr(value)


class _At:
    """Where in the file a value is, for error messages: "path:line: what"."""

    def __init__(self, path: str, parent, key=None, what: str = ""):
        self.path, self.what = path, what
        lines = getattr(parent, "line_of", None)
        self.line = lines(key) if lines and key is not None else getattr(parent, "line", 0)

    def error(self, text: str) -> LaunchError:
        where = f"{self.path}:{self.line}" if self.line else self.path
        return LaunchError(f"{where}: {self.what + ': ' if self.what else ''}{text}")


def _mapping_of(value, allowed: set, at: _At) -> dict:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise at.error(f"expected a mapping, got {type(value).__name__} {_shown(value)}")
    unknown = set(value) - allowed
    if unknown:
        key = sorted(unknown, key=str)[0]
        raise _At(at.path, value, key, at.what).error(f"unknown keys {sorted(unknown, key=str)} "
                                                      f"(known: {sorted(allowed)})")
    return value


def _strings(value, at: _At) -> tuple[str, ...]:
    if value is None:
        return ()
    if isinstance(value, str):
        return (value,)
    if isinstance(value, list) and all(isinstance(v, str) for v in value):
        return tuple(value)
    raise at.error(f"expected a string or a list of strings, got {_shown(value)}")


def _bool(value, at: _At) -> bool:
    if not isinstance(value, bool):
        raise at.error(f"expected true or false, got {_shown(value)}")
    return value


def _watchdog(value, at: _At) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value <= WATCHDOG_MAX_S:
        raise at.error(f"expected seconds from 0 (no watchdog) to {WATCHDOG_MAX_S:g}, got {_shown(value)}")
    return float(value)


def _optional_str(value, at: _At) -> str | None:
    if value is not None and not isinstance(value, str):
        raise at.error(f"expected a string, got {_shown(value)}")
    return value


def _endpoints(value, at: _At, check=endpoint) -> tuple[str, ...]:
    """Endpoints, refused here as `sculptbot run` would refuse them (bus.endpoint, bus.connect_endpoint), not
    by every child's start."""
    out = _strings(value, at)
    for e in out:
        try:
            check(e)
        except argparse.ArgumentTypeError as exc:
            raise at.error(str(exc)) from None
    return out


def _router_listen(value, at: _At) -> tuple[str, ...]:
    out = _endpoints(value, at)
    for e in out:
        if endpoint_port(e) == 0:   # zenoh would take a free port, and no service could be told which
            raise at.error(f"{e}: the router needs a fixed port, which every service is told to --connect to "
                           "(e.g. tcp/127.0.0.1:7447)")
    return out


def _labels(value, at: _At, machines: dict) -> tuple[str, ...]:
    """Machine labels; with a `machines:` section each must be one of its keys (a misspelt one would start its
    entry nowhere, silently)."""
    labels = _strings(value, at)
    unknown = [m for m in labels if machines and m != "*" and m not in machines]
    if unknown:
        raise at.error(f"unknown machine {unknown[0]!r} (known, from `machines:`: {sorted(machines)}, or \"*\")")
    return labels


def _bus(value, path: str, parent, key, what: str) -> BusSettings:
    at = _At(path, parent, key, what)
    d = _mapping_of(value, {f.name for f in fields(BusSettings)}, at)
    sub = lambda k: _At(path, d, k, f"{what}.{k}")
    mode = _optional_str(d.get("mode"), sub("mode"))
    if mode is not None and mode not in MODES:
        raise sub("mode").error(f"expected one of {sorted(MODES)}, got {mode!r}")
    listen = _endpoints(d["listen"], sub("listen")) if "listen" in d else None
    for e in listen or ():
        # Every process `up` starts on a machine (the custodian, each service) listens there: a fixed port
        # would go to the first, and the others would crash-loop on "Address already in use".
        if (endpoint_port(e) or 0) > 0:
            raise sub("listen").error(f"{e}: every process of the machine listens there, so the port must be 0 "
                                      f"(each takes a free one), not {endpoint_port(e)}; a fixed port is the router's "
                                      "(router.listen)")
    return BusSettings(
        mode=mode,
        connect=_endpoints(d["connect"], sub("connect"), connect_endpoint) if "connect" in d else None,
        listen=listen,
        config=_optional_str(d.get("config"), sub("config")),
        no_shm=_bool(d["no_shm"], sub("no_shm")) if d.get("no_shm") is not None else None,
        multicast_scouting=(_bool(d["multicast_scouting"], sub("multicast_scouting"))
                            if d.get("multicast_scouting") is not None else None))


def _router(value, path: str, parent, machines: dict) -> RouterSpec | None:
    at = _At(path, parent, "router", "router")
    where = f"{path}:{at.line}" if at.line else path
    if value is False:
        return None
    if value is None or value is True:
        return RouterSpec(where=where)
    if isinstance(value, str):
        return RouterSpec(listen=_router_listen(value, at), where=where)
    d = _mapping_of(value, {"listen", "connect", "machine", "restart", "config"}, at)
    sub = lambda k: _At(path, d, k, f"router.{k}")
    return RouterSpec(listen=_router_listen(d.get("listen"), sub("listen")),
                      connect=_endpoints(d.get("connect"), sub("connect"), connect_endpoint),
                      machines=_labels(d.get("machine"), sub("machine"), machines),
                      restart=_bool(d.get("restart", True), sub("restart")),
                      config=_optional_str(d.get("config"), sub("config")), where=where)


def _custodian(value, path: str, parent, machines: dict) -> CustodianSpec | None:
    at = _At(path, parent, "custodian" if "custodian" in parent else "router", "custodian")
    where = f"{path}:{at.line}" if at.line else path
    if value is False:
        return None
    if value is None or value is True:
        return CustodianSpec(where=where)
    d = _mapping_of(value, {"machine"}, at)
    return CustodianSpec(machines=_labels(d.get("machine"), _At(path, d, "machine", "custodian.machine"), machines),
                         where=where)


SERVICE_KEYS = {"name", "kind", "backend", "config", "machine", "restart", "args", "identity", "watchdog_s"}

# Flags `up` gives every service from the file (its name and config, the robot, the bus settings). Given again
# in `args`, the later one would win silently: a service moved to another namespace, mode or zenoh config.
# (--listen and --connect in `args` add endpoints, and --no-shm only turns shared memory off: allowed.)
FILE_FLAGS = ("--name", "--config-json", "--set", "--robot", "--mode", "--config", "--multicast-scouting",
              "--no-multicast-scouting")
FILE_SHORT_FLAGS = {"-m": "--mode", "-c": "--config"}


def _file_flag(arg: str) -> str | None:
    """The FILE_FLAGS flag that arg is (argparse also takes a unique prefix, --rob, and --flag=VALUE)."""
    if arg.startswith("--"):
        name = arg.split("=", 1)[0]
        return next((f for f in FILE_FLAGS if len(name) > 2 and f.startswith(name)), None)
    return FILE_SHORT_FLAGS.get(arg[:2])


def _json_values(value, path: str, parent, key, what: str) -> None:
    """A config travels to its service as --config-json: refuse here what JSON cannot carry (a YAML date,
    !!binary, a non-string key), naming the key, rather than fail in json.dumps with neither file nor line."""
    if isinstance(value, dict):
        for k, v in value.items():
            if not isinstance(k, str):
                raise _At(path, value, k, what).error(f"key {k!r} is not a string (a config is passed as JSON)")
            _json_values(v, path, value, k, f"{what}.{k}")
    elif isinstance(value, list):
        for i, v in enumerate(value):
            _json_values(v, path, parent, key, f"{what}[{i}]")
    elif value is not None and not isinstance(value, (str, int, float)):
        raise _At(path, parent, key, what).error(
            f"a YAML {type(value).__name__} ({value!r}) cannot be passed to the service (a config is passed as "
            "JSON): write a string (quote it), a number, true/false, a list or a mapping")


# A config reaches its service as one command-line argument (--config-json), and Linux takes at most 128 KiB
# in one (MAX_ARG_STRLEN, its NUL included): a longer one failed every start ("Argument list too long").
MAX_CONFIG_JSON = 128 * 1024 - 1


def _json_length(value, memo: dict) -> int:
    """len(json.dumps(value)), each node's length computed once however often it is used: YAML aliases nested
    in aliases (a billion laughs) make a few lines expand to gigabytes of JSON."""
    if not isinstance(value, (dict, list)):
        return len(json.dumps(value, default=str))
    if id(value) not in memo:
        if isinstance(value, dict):   # {"k": v, "k2": v2}: each key quoted, ": ", and ", " between items
            inner = sum(len(json.dumps(str(k))) + 2 + _json_length(v, memo) for k, v in value.items())
        else:
            inner = sum(_json_length(v, memo) for v in value)
        memo[id(value)] = 2 + inner + 2 * max(len(value) - 1, 0)
    return memo[id(value)]


def _service(value, i: int, path: str, parent, machines: dict) -> ServiceSpec:
    named = value.get("name", value.get("kind")) if isinstance(value, dict) else None
    label = f"services[{i}]" + (f" ({named})" if isinstance(named, str) else "")
    at = _At(path, parent, None, label)
    at.line = getattr(value, "line", 0)
    d = _mapping_of(value, SERVICE_KEYS, at)
    kind = d.get("kind")
    if not isinstance(kind, str) or not kind:
        raise at.error("has no kind (a string: see `sculptbot run --list`)")
    name = d.get("name", kind)
    sub = lambda k: _At(path, d, k, f"{label}.{k}")
    if not isinstance(name, str) or not NAME.fullmatch(name) or name in RESERVED:
        raise sub("name").error(f"bad name {_shown(name)} (letters, digits, _ . -; not {' or '.join(sorted(RESERVED))}); "
                                "it is part of the service's keys")
    config = d.get("config")
    if config is not None and not isinstance(config, dict):
        raise sub("config").error(f"config must be a mapping, got {_shown(config)}")
    too_long = f"is more than {(MAX_CONFIG_JSON + 1) // 1024} KiB as JSON (aliases expanded), the most one command-line argument may be (it " \
               "is passed to the service as --config-json): put bulky data in a file the service reads"
    if _json_length(config or {}, {}) > MAX_CONFIG_JSON:   # before walking it: it may expand to gigabytes
        raise sub("config").error(too_long)
    _json_values(config or {}, path, d, "config", f"{label}.config")
    if len(json.dumps(config or {}, sort_keys=True)) > MAX_CONFIG_JSON:   # escapes make it longer than counted
        raise sub("config").error(too_long)
    if "backend" in d and "backend" in (config or {}):   # full_config would take the entry's without a word
        raise sub("backend").error(f"backend is given twice: {_shown(d['backend'])} here and {_shown(config['backend'])} in "
                                   "config; keep one")
    args = tuple(str(a) for a in _strings(d.get("args"), sub("args")))
    flag = next(filter(None, map(_file_flag, args)), None)
    if flag:
        raise sub("args").error(f"{flag} is set by the file (name:, config:, robot:, bus: or machines:); "
                                "set it there, not in args")
    return ServiceSpec(name=name, kind=kind, backend=_optional_str(d.get("backend"), sub("backend")),
                       config=dict(config or {}), machines=_labels(d.get("machine"), sub("machine"), machines),
                       restart=_bool(d.get("restart", True), sub("restart")), args=args,
                       where=f"{path}:{at.line}" if at.line else path,
                       identity=_optional_str(d.get("identity"), sub("identity")),
                       watchdog_s=_watchdog(d.get("watchdog_s", WATCHDOG_DEFAULT_S), sub("watchdog_s")))


def _security(value, path: str, parent) -> SecuritySpec | None:
    if value is None:
        return None
    at = _At(path, parent, "security", "security")
    d = _mapping_of(value, {"certs"}, at)
    certs = _optional_str(d.get("certs"), _At(path, d, "certs", "security.certs"))
    if not certs:
        raise at.error("needs certs: the folder `sculptbot certs init DIR --machines ...` made")
    base = os.path.dirname(os.path.abspath(path)) if os.path.exists(path) else os.getcwd()
    folder = certs if os.path.isabs(certs) else os.path.join(base, certs)
    if not os.path.exists(os.path.join(folder, "ca.pem")):
        raise _At(path, d, "certs", "security.certs").error(
            f"{folder} holds no ca.pem: make it with `sculptbot certs init {certs} --machines NAME=ADDRESS ...`")
    return SecuritySpec(certs=folder)


TOP_KEYS = {"robot", "router", "custodian", "bus", "machines", "services", "security"}


def validate(doc, where: str = "launch file") -> LaunchFile:
    """A parsed YAML document (or a plain dict) as a LaunchFile; LaunchError on the first problem."""
    # Top-level keys starting with x- are the file's own, e.g. `x-defaults: &d {...}` for `- {<<: *d, ...}`.
    extensions = {k for k in doc if isinstance(k, str) and k.startswith("x-")} if isinstance(doc, dict) else set()
    top = _mapping_of(doc, TOP_KEYS | extensions, _At(where, doc))
    robot = top.get("robot", "default")
    if not isinstance(robot, (str, int)) or isinstance(robot, bool) or not NAME.fullmatch(str(robot)):
        raise _At(where, top, "robot", "robot").error(f"bad robot name {_shown(robot)} (letters, digits, _ . -)")
    machines_doc = top.get("machines")
    if machines_doc is not None and not isinstance(machines_doc, dict):
        raise _At(where, top, "machines", "machines").error("must be a mapping of machine name -> bus settings")
    machines = {str(name): _bus(m, where, machines_doc, name, f"machines.{name}")
                for name, m in (machines_doc or {}).items()}
    services_doc = top.get("services")
    if services_doc is not None and not isinstance(services_doc, list):
        raise _At(where, top, "services", "services").error("must be a list")
    services, seen = [], {}
    for i, s in enumerate(services_doc or []):
        spec = _service(s, i, where, services_doc, machines)
        if spec.name in seen:
            raise LaunchError(f"{spec.where}: services[{i}] ({spec.name}): two services named {spec.name!r} (the other at "
                              f"{seen[spec.name]}): give each its own `name:`")
        seen[spec.name] = spec.where
        services.append(spec)
    security = _security(top.get("security"), where, top)
    router = _router(top.get("router"), where, top, machines)
    if security is not None:
        _check_secured(router, services, security, where, top)
    custodian = _custodian(top.get("custodian"), where, top, machines)
    bus = _bus(top.get("bus"), where, top, "bus", "bus")
    # A client listens nowhere (BusConfig.to_args drops its listen endpoints): refused, not dropped silently.
    # A machine whose listen comes from `bus:` is told so, and how to say it listens nowhere.
    for what, settings, at in [("bus", bus, _At(where, top, "bus", "bus"))] + [
            (f"machines.{name}", m.over(bus), _At(where, machines_doc, name, f"machines.{name}"))
            for name, m in machines.items()]:
        if settings.mode == "client" and settings.listen:
            inherited = what != "bus" and machines[what.split(".", 1)[1]].listen is None
            raise at.error(f"mode client with listen {list(settings.listen)}"
                           + (" (inherited from bus:)" if inherited else "") + ": a client listens nowhere; "
                           + ("give this machine `listen: []`, or use mode peer" if inherited
                              else "drop listen, or use mode peer"))
    if not services:  # an empty or misindented file would otherwise start a bare router
        raise _At(where, top, "services", "services").error(
            "no services to start: list them under `services:` (a router alone is `sculptbot router`)")
    return LaunchFile(robot=str(robot), router=router, security=security, custodian=custodian, bus=bus,
                      machines=machines, services=services, path=where)


def _check_secured(router: RouterSpec | None, services: list[ServiceSpec], security: SecuritySpec, where: str,
                   top) -> None:
    """With security, the router listens on tls/ endpoints only, and every service has a certificate."""
    from sculptbot.runtime.session import DEFAULT_ROUTER
    from sculptbot.runtime.security import KIND_IDENTITY, check as check_identity
    at = _At(where, top, "router", "router")
    if router is not None:
        plain = [e for e in (router.listen or (DEFAULT_ROUTER,)) if not e.startswith("tls/")]
        if plain:
            raise at.error(f"with security every link is TLS: listen on tls/ endpoints, not {plain}")
        if router.config:
            raise at.error("with security the router's zenoh config is the certs folder's router.json5; "
                           "drop router.config")
    for s in services:
        identity = s.identity or KIND_IDENTITY.get(s.kind)
        if identity is None:
            raise LaunchError(f"{s.where}: {s.name}: with security it needs an identity (kind {s.kind!r} has no "
                              "default): add `identity: NAME`, a certificate in the certs folder")
        problem = check_identity(security.certs, identity)
        if problem:
            raise LaunchError(f"{s.where}: {s.name} (machine {', '.join(s.machines) or 'any'}): {problem}")
    # The router and the custodian beside it are secured too: a missing config made them crash-loop
    for name in (("router", "custodian") if router is not None else ()):
        problem = check_identity(security.certs, name)
        if problem:
            raise at.error(f"{name} (machine {', '.join(router.machines) or 'any'}): {problem}")
