"""`sculptbot replay`: the command line of sculptbot/runtime/replay.py."""
from __future__ import annotations

import sys
import threading
import time

from sculptbot.runtime.bus import Bus, add_bus_args, config_from_args
from sculptbot.runtime.recordings import require_file
from sculptbot.runtime.replay import PlayOptions, play
from sculptbot.runtime.replay_check import CheckResult, InstanceCheck, check
from sculptbot.runtime.signals import on_stop_signal


CHECK_HELP = ("re-execute these services from the recording, with no bus and the recorded clock: each instance is "
              "fed exactly the inputs, queries and ticks it handled live (their causes are recorded on its "
              "outputs and replies), and every output, reply and outgoing request must match the recorded one "
              "byte for byte (bodies; headers are transport metadata). Exits 1 at the first divergence, 2 if a "
              "service cannot be checked or the recording is damaged. A recording cut short (its recorder killed "
              "mid-write) is checked as far as it goes, with a warning.")


def register(sub) -> None:
    p = sub.add_parser("replay", help="play a recording back onto the bus, or --check services against it")
    p.add_argument("file", nargs="?", help="the MCAP recording")
    p.add_argument("--rate", "-r", type=float, default=1.0, help="playback speed factor")
    p.add_argument("--topics", nargs="+", default=None, help="key expressions to play (default: all)")
    p.add_argument("--start-offset", type=float, default=0.0, help="start this many seconds into the recording")
    p.add_argument("--loop", action="store_true", help="play again from the start when done")
    p.add_argument("--include-runtime", action="store_true",
                   help="also play runtime topics (_heartbeat, _info, _trace, ...), skipped by default")
    p.add_argument("--delay", "-d", type=float, default=0.5,
                   help="seconds to wait after connecting before the first message, so subscribers' "
                        "declarations have reached this session (zenoh drops puts nobody is known to want)")
    p.add_argument("--check", nargs="+", metavar="SERVICE", default=None, help=CHECK_HELP)
    add_bus_args(p)
    p.set_defaults(func=cmd_replay)


def cmd_replay(args) -> int:
    if args.file is None and args.check and len(args.check) > 1 and args.check[-1].lower().endswith(".mcap"):
        args.file = args.check.pop()   # `replay --check fusion run.mcap`: --check took the file as a service
    if args.file is None:
        raise ValueError("no recording given: sculptbot replay FILE [--check SERVICE ...]")
    require_file(args.file)
    if args.check:
        result = check(args.file, args.check)
        for line in render_check(result):
            print(line, flush=True)
        return result.rc
    options = PlayOptions(args.rate, args.topics, args.start_offset, args.loop, args.include_runtime)
    stop = threading.Event()
    on_stop_signal(stop.set)
    bus = Bus(config_from_args(args))
    try:
        if args.delay > 0:
            stop.wait(args.delay)
        t0 = time.monotonic()
        result = play(bus, args.file, options, stop)
    finally:
        bus.close()
    print(f"replayed {result.sent} messages in {time.monotonic() - t0:.2f} s", file=sys.stderr, flush=True)
    for damage in result.damaged:
        print(f"DAMAGED: {damage}: those messages were not played", file=sys.stderr, flush=True)
    return 1 if result.damaged else 0


def render_check(result: CheckResult) -> list[str]:
    """The lines `replay --check` prints: warnings, then one verdict per instance checked, or the problem."""
    lines = [f"warning: {w}" for w in result.warnings]
    lines += [_render_instance(i) for i in result.instances]
    if result.problem:
        lines.append(result.problem)
    return lines


def _render_instance(i: InstanceCheck) -> str:
    if i.verdict == "refused":
        return f"REFUSED {i.detail}"
    if i.verdict == "divergence":
        return f"DIVERGENCE in {i.service} (instance {i.instance}): {i.detail}"
    c = i.counts
    notes = ""
    if c.cut_off:
        notes += f", {c.cut_off} trailing emissions cut off (the instance or the recording ended)"
    if c.unanswered:
        notes += f", {c.unanswered} outgoing queries that reached no queryable live either"
    if c.skipped:
        notes += f"; {len(c.skipped)} stretch(es) not checkable, first: {c.skipped[0]}"
    if c.notes:
        notes += "; " + "; ".join(c.notes)
    return (f"OK {i.service} ({i.kind}, instance {i.instance}): {c.inputs} inputs, {c.queries} queries, "
            f"{c.ticks} ticks fed as handled live; {c.outputs} outputs, {c.replies} replies and {c.outgoing} "
            f"outgoing queries identical, {i.handler_errors} handler errors{notes}")
