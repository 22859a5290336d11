"""`sculptbot run KIND` (one service in this process) and `sculptbot router`."""
from __future__ import annotations

import sys
import threading

import yaml

from sculptbot.apps.arg_types import json_object
from sculptbot.runtime.config_types import yaml_value
from sculptbot.runtime.session import (DEFAULT_ROUTER, BusConfig, add_bus_args, check_tls, config_file_settings,
                                       config_from_args, connect_endpoint, endpoint, endpoint_port, existing_file,
                                       key_name, open_session)
from sculptbot.runtime.signals import on_stop_signal


def register(sub) -> None:
    p = sub.add_parser("run", help="run one service in this process")
    p.add_argument("kind", help="service kind (see `sculptbot run --list`)", nargs="?")
    p.add_argument("--name", type=key_name, help="instance name (default: the kind)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config value, parsed as YAML (repeatable)")
    p.add_argument("--config-json", default=None, help="whole config as a JSON object")
    p.add_argument("--list", action="store_true", help="list installed service kinds")
    add_bus_args(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("router", help="run a Zenoh router (there is no zenohd on PyPI or Debian)")
    p.add_argument("--listen", "-l", action="append", default=None, metavar="ENDPOINT", type=endpoint,
                   help=f"endpoint to listen on (default {DEFAULT_ROUTER})")
    p.add_argument("--connect", "-e", action="append", default=[], metavar="ENDPOINT", type=connect_endpoint,
                   help="other routers to connect to")
    p.add_argument("--config", "-c", dest="zenoh_config", default=None, type=existing_file,
                   help="zenoh JSON5 config file (its listen and connect endpoints are used where no flag gives them)")
    p.add_argument("--no-shm", action="store_true", help="disable zenoh shared memory transport")
    p.set_defaults(func=cmd_router)


def parse_settings(pairs: list[str], config_json: str | None = None) -> dict:
    config = json_object(config_json, "--config-json") if config_json is not None else {}
    given = set()
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise SystemExit(f"--set expects KEY=VALUE, got {pair!r}")
        if key in given:   # the last would win without a word
            raise SystemExit(f"--set {key} is given twice; give it once")
        given.add(key)
        try:
            config[key] = yaml_value(value)   # 1e3 a number, as in launch files
        except yaml.YAMLError as exc:
            raise SystemExit(f"--set {key}: {value!r} is not a YAML value "
                             f"({getattr(exc, 'problem', None) or type(exc).__name__})") from None
    return config


def cmd_run(args) -> int:
    from sculptbot.runtime.service import load_service_class, service_kinds
    from sculptbot.runtime.live import run_live
    if args.list or not args.kind:
        for kind, ep in sorted(service_kinds().items()):
            print(f"{kind:12s} {ep.value}")
        return 0
    cls = load_service_class(args.kind)
    service = cls.from_config_dict(parse_settings(args.set, args.config_json), name=args.name)
    code = run_live(service, config_from_args(args))
    if code and service.start_problem:   # the log line above says more; this is the command's own last line
        print(f"sculptbot run: failed: {service.name} ({service.kind}) {service.start_problem}", file=sys.stderr,
              flush=True)
    return code


def cmd_router(args) -> int:
    found = config_file_settings(args.zenoh_config, "router") if args.zenoh_config else {}
    if args.zenoh_config:
        check_tls(args.zenoh_config)
    cfg = BusConfig(mode="router", listen=args.listen or found.get("listen") or [DEFAULT_ROUTER],
                    connect=args.connect or found.get("connect") or [],
                    config_file=args.zenoh_config, shared_memory=False if args.no_shm else None)
    any_port = [e for e in cfg.listen if endpoint_port(e) == 0]
    if any_port:   # zenoh would take a free port, and no service could be told which
        raise ValueError(f"router: listen on {any_port[0]}: a router needs a fixed port for the services to "
                         f"--connect to, e.g. {DEFAULT_ROUTER}")
    session = open_session(cfg)
    stop = threading.Event()
    on_stop_signal(stop.set)
    print(f"zenoh router {session.zid()} listening on {', '.join(cfg.listen)}", flush=True)
    stop.wait()
    session.close()
    return 0
