"""`sculptbot status`: the command line of sculptbot/runtime/status.py."""
from __future__ import annotations

import sys

from sculptbot.apps.arg_types import positive_seconds
from sculptbot.runtime.bus import Bus
from sculptbot.runtime.session import add_bus_args, config_from_args, describe
from sculptbot.runtime.status import collect, format_details, format_rows, other_namespaces


def register(sub) -> None:
    p = sub.add_parser("status", help="list live services, their heartbeats, the stale ones, and those gone "
                                      "without stopping (the custodian's memory)")
    p.add_argument("--timeout", type=positive_seconds, default=1.5,
                   help="seconds to listen for heartbeats (longer, up to 3 periods, while one is missing)")
    add_bus_args(p)
    p.set_defaults(func=cmd_status)


def cmd_status(args) -> int:
    cfg = config_from_args(args)
    with Bus(cfg) as bus:
        rows, listened = collect(bus, args.timeout)
        reached = bus.reached()
        others = other_namespaces(bus) if not rows and reached else []
    if not rows and not reached:   # not an empty cell: nothing at all answered this session
        print(f"sculptbot status: reached no router or peer in {listened:.1f} s [{describe(cfg)}] (is the "
              f"router up, and is --connect right?)", file=sys.stderr)
        return 1
    if not rows:   # a wrong --robot looks like an empty cell: say where services do run
        print(f"no services on robot {cfg.robot!r} (listened {listened:.1f} s via {', '.join(cfg.connect)})"
              + (f"; services are live on robot namespace(s) {', '.join(repr(o) for o in others)}: "
                 f"--robot {others[0]}?" if others else ""))
        return 0
    print(format_rows(rows))
    details = format_details(rows)
    if details:
        print("\n" + details)
    failing = 0
    for flag in ("STALE", "GONE"):
        flagged = [r for r in rows if r.flag == flag]
        if flagged:
            print(f"\n{len(flagged)} {flag.lower()}: " + ", ".join(f"{r.service}/{r.instance}" for r in flagged),
                  file=sys.stderr)
            failing = 1
    return failing
