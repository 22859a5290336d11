"""`sculptbot planner use NAME [--set k=v ...]`: swap the running planner service's planner live (a
PlannerChoice on planner/use), then wait for its heartbeat to report it. `sculptbot planner list`: the
planners installed here (entry-point group "sculptbot.planners") with their options."""
from __future__ import annotations

import queue
import sys
import time

import yaml

from sculptbot.apps.arg_types import positive_seconds
from sculptbot.runtime.config_types import yaml_value
from sculptbot.runtime.bus import HEARTBEAT
from sculptbot.runtime.session import add_bus_args, config_from_args
from sculptbot.runtime.messages import MessageError, decode, encode
from sculptbot.interfaces.topics import PLANNER_USE


# A failure as every command says one (sculptbot/apps/cli.py): what `planner use` prints before exit 1.
FAILED = "sculptbot planner use: failed:"


def register(sub) -> None:
    p = sub.add_parser("planner", help="choose or list the planners of the planner service")
    psub = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    u = psub.add_parser("use", help="switch the running planner service to another planner")
    u.add_argument("name", help="planner name (see `sculptbot planner list`)")
    u.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a planner option, e.g. --set samples=100 (values parsed as YAML)")
    u.add_argument("--wait", type=positive_seconds, default=5.0, help="seconds to wait for the heartbeat to confirm")
    add_bus_args(u)
    u.set_defaults(func=cmd_use)
    ls = psub.add_parser("list", help="list the installed planners and their options")
    ls.set_defaults(func=cmd_list)


def parse_options(pairs: list[str], flag: str = "planner: --set") -> dict:
    """["samples=100", ...] -> {"samples": 100, ...}, each value parsed as YAML; the planner checks them."""
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise SystemExit(f"{flag} expects KEY=VALUE, got {pair!r}")
        if not value.strip():   # YAML would read it as null, and the planner would keep its default silently
            raise SystemExit(f"{flag} {pair!r}: no value after '=' (leave the option out to keep its default)")
        try:
            parsed = yaml_value(value)   # 1e3 a number, as in launch files
        except yaml.YAMLError as exc:
            problem = getattr(exc, "problem", None) or type(exc).__name__
            raise SystemExit(f"{flag} {key.strip()}: {value!r} is not a value ({problem}; lists are "
                             "written [1, 2], text with ':' or brackets in quotes)") from None
        except ValueError as exc:   # Python's own limit on the digits of a whole number (4300)
            raise SystemExit(f"{flag} {key.strip()}: {value[:20]!r}... ({len(value)} characters) is not a value "
                             f"({exc})") from None
        if parsed is None:   # null, ~: the planner would keep its default silently
            raise SystemExit(f"{flag} {pair!r}: null is no value (leave the option out to keep its default)")
        if key.strip() in out:   # the last would win without a word
            raise SystemExit(f"{flag} {key.strip()} is given twice ({out[key.strip()]!r}, then {parsed!r}); "
                             "give it once")
        out[key.strip()] = parsed
    return out


def cmd_list(args) -> int:
    from services.planner.planners import installed_planners, load_planner
    for name in sorted(installed_planners()):
        try:
            planner = load_planner(name)
            doc = (type(planner).__doc__ or "").strip().splitlines()[0:1]
            print(f"{name}: {planner.defaults}  {doc[0] if doc else ''}")
        except Exception as exc:  # a broken plugin is listed, not fatal
            print(f"{name}: cannot load ({type(exc).__name__}: {exc})")
    return 0


def cmd_use(args) -> int:
    from sculptbot.runtime.bus import Bus
    from sculptbot.runtime.session import describe
    from sculptbot.interfaces import Heartbeat, PlannerChoice
    from sculptbot.interfaces.planner import choice_id_of
    from services.planner.planners import installed_planners, load_planner
    options = parse_options(args.set)
    expected = None   # the options as the service resolves them, where the planner is installed here too
    if args.name not in installed_planners():
        # The service may have plugins this machine lacks: send anyway, the heartbeat tells.
        print(f"sculptbot planner use: note: {args.name!r} is not installed here "
              f"({', '.join(sorted(installed_planners()))})", file=sys.stderr)
    else:   # the service would refuse them the same way: say so now, without a bus round trip
        expected = load_planner(args.name).resolve_options(options)
    choice = PlannerChoice(planner=args.name, options=options or None)
    try:   # what the planner cannot decode it cannot refuse either: the wait would end saying it was busy
        decode(encode(choice))
    except (MessageError, OverflowError) as exc:
        why = exc if isinstance(exc, MessageError) else "a number among its options is beyond 64 bits"
        raise SystemExit(f"planner use: {args.name[:64]!r}{' ...' if len(args.name) > 64 else ''} cannot be "
                         f"sent: {why}") from None
    beats: queue.SimpleQueue = queue.SimpleQueue()
    with Bus(config_from_args(args)) as bus:
        bus.subscribe(f"{HEARTBEAT}/**", lambda _t, payload: beats.put(payload), raw=True)
        pub = bus.publisher(PLANNER_USE)
        time.sleep(1.0)  # let the planner service's subscription reach this new publisher
        waited = time.monotonic() + args.wait
        while not bus.reached() and time.monotonic() < waited:   # a router or peer found late (scouting)
            time.sleep(0.2)
        if not bus.reached():
            print(f"{FAILED} sent nothing: reached no router or peer [{describe(bus.cfg)}] (is the cell's router "
                  "up, and is --connect right? `sculptbot status` checks the same)", file=sys.stderr)
            return 1
        sent = pub.put(choice)
        mine, last_beat = choice_id_of(sent), None
        deadline = time.monotonic() + args.wait
        while time.monotonic() < deadline:
            try:
                hb = decode(beats.get(timeout=max(0.01, deadline - time.monotonic())))
            except queue.Empty:
                break
            except Exception:
                continue
            if not isinstance(hb, Heartbeat) or hb.kind != "planner":
                continue
            last_beat, details = time.monotonic(), hb.details or {}
            if details.get("taken_id") == mine:   # this message, handled (not a beat sent before it was)
                print(f"planner: {hb.service} now uses {details.get('planner')} with {details.get('options')} "
                      "(from its next plan on)")
                return 0
            refused = details.get("refused") or {}
            if details.get("refused_id") == mine or mine in refused:
                why = details.get("rejected") if details.get("refused_id") == mine else refused[mine]
                print(f"{FAILED} {hb.service} refused: {why}", file=sys.stderr)
                return 1
            if mine in (details.get("taken_ids") or []):
                # Taken, then another choice (a second `planner use`, a cell's --planner) before the beat.
                now = (details.get("planner"), details.get("options"))
                if now == (args.name, expected if expected is not None else now[1]):
                    print(f"planner: {hb.service} now uses {now[0]} with {now[1]} (from its next plan on)")
                    return 0
                print(f"{FAILED} {hb.service} took {args.name!r}, then a later choice replaced it: it now uses "
                      f"{now[0]} with {now[1]}", file=sys.stderr)
                return 1
        live = [i for s, i in bus.live_services_heard(1.0) if s == "planner"]
    if not live:
        print(f"{FAILED} sent {args.name!r}, but no planner service is live on robot {bus.cfg.robot!r} "
              f"[{describe(bus.cfg)}] (`sculptbot status --robot NAME` lists what is where)", file=sys.stderr)
    elif last_beat is None:
        print(f"{FAILED} sent {args.name!r}; the planner service on robot {bus.cfg.robot!r} is live but sent no "
              f"heartbeat in {args.wait:g} s: busy (a long plan?). It takes the choice before its next plan; a "
              "longer --wait shows it confirmed", file=sys.stderr)
    else:
        print(f"{FAILED} sent {args.name!r}; the planner has not taken it within {args.wait:g} s (busy with a "
              "plan?): it takes it before its next plan; a longer --wait shows it confirmed", file=sys.stderr)
    return 1
