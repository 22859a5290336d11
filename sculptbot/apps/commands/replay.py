"""`sculptbot replay`: the command line of sculptbot/runtime/replay.py."""
from __future__ import annotations

import os
import sys
import threading
import time

from sculptbot.apps.arg_types import number_in, positive_seconds
from sculptbot.apps.commands.recordings import recorded_topic_pattern
from sculptbot.runtime.bus import Bus
from sculptbot.runtime.session import add_bus_args, config_from_args
from sculptbot.runtime.port_conflicts import live_infos
from sculptbot.runtime.recordings import require_file
from sculptbot.runtime.replay import (MAX_DELAY_S, MAX_START_OFFSET_S, RATE_RANGE, PlayOptions, contents, play,
                                      refuse_empty_selection, unmatched_patterns)
from sculptbot.runtime.replay_check import CheckResult, InstanceCheck, check
from sculptbot.runtime.signals import STOP_SIGNALS, on_stop_signal


CHECK_HELP = ("re-execute these services from the recording, with no bus and the recorded clock: each instance is "
              "fed exactly the inputs, queries and ticks it handled live (their causes are recorded on its "
              "outputs and replies), and every output, reply and outgoing request must match the recorded one "
              "byte for byte (bodies; headers are transport metadata). Exits 1 at the first divergence, 2 if a "
              "service cannot be checked (the others are still checked), none of its instances made an output or "
              "reply (NOTHING TO CHECK), or the recording is damaged. A recording cut short (its recorder killed "
              "mid-write) is checked as far as it goes, with a warning.")
# Playback flags, by destination, with how they are spelled: --check ignores them, so it refuses them.
PLAYBACK_FLAGS = {"rate": "--rate", "topics": "--topics", "start_offset": "--start-offset",
                  "playback_duration": "--playback-duration", "loop": "--loop",
                  "include_runtime": "--include-runtime", "delay": "--delay", "into_live": "--into-live"}
# Kinds a replay may play into: a viewer shows what it is given, replayed or live (README, "Seeing the cell").
# (A recorder records a replay and is no service: it holds no ServiceInfo.)
PASSIVE_KINDS = {"viewer"}


def register(sub) -> None:
    p = sub.add_parser("replay", help="play a recording back onto the bus, or --check services against it")
    p.add_argument("file", nargs="?", help="the MCAP recording")
    # Playback flags default to None, so --check can tell which were given and refuse them.
    p.add_argument("--rate", "-r", type=number_in(*RATE_RANGE), default=None,
                   help=f"playback speed factor (default 1, {RATE_RANGE[0]:g} to {RATE_RANGE[1]:g})")
    p.add_argument("--topics", nargs="+", action="extend", type=recorded_topic_pattern, default=None,
                   help="key expressions to play, relative to the robot namespace, e.g. arm/** (default: all but "
                        "the runtime topics; one leading \"/\" is dropped, as ROS writes topics; given twice, both "
                        "lists)")
    p.add_argument("--start-offset", type=number_in(0, MAX_START_OFFSET_S, " s"), default=None,
                   help="start this many seconds into the recording (from its first message)")
    p.add_argument("--playback-duration", type=positive_seconds, default=None, metavar="S",
                   help="play S seconds of the recording from --start-offset (recording time: at --rate 2 they "
                        "take S/2 s; each pass, with --loop), as ros2 bag play's flag does")
    p.add_argument("--loop", action="store_true", default=None,
                   help="play again from the start (--start-offset) when done; a pass lasts at least the recording's span and at "
                        "least 0.1 s")
    p.add_argument("--include-runtime", action="store_true", default=None,
                   help="also play runtime topics (_heartbeat, _info, _trace, ...), skipped by default")
    p.add_argument("--delay", "-d", type=number_in(0, MAX_DELAY_S, " s"), default=None,
                   help="seconds to wait after connecting before the first message (default 0.5), so subscribers' "
                        "declarations have reached this session (zenoh drops puts nobody is known to want)")
    p.add_argument("--into-live", action="store_true", default=None,
                   help="play even though services run live on the target robot (they would handle the replayed "
                        "messages mixed with their own); refused by default, naming them")
    p.add_argument("--check", nargs="+", action="extend", metavar="SERVICE", default=None, help=CHECK_HELP)
    add_bus_args(p)
    p.set_defaults(func=cmd_replay)


def _looks_like_a_file(text: str) -> bool:
    return text.lower().endswith(".mcap") or os.path.exists(text)


def _take_back_the_file(args) -> None:
    """`replay --check fusion run.mcap`, `replay --topics demo/t run.mcap`: a list flag took the file as one of
    its items (run.mcap is a valid key expression too). Any path that exists is taken as the file, so one that
    is no recording is refused as such (require_file), not as "no recording given"."""
    for dest, flag in (("check", "--check"), ("topics", "--topics")):
        items = getattr(args, dest)
        if args.file is not None or not items or not _looks_like_a_file(items[-1]):
            continue
        if len(items) == 1:   # `replay --topics run.mcap`: the flag has nothing left
            raise SystemExit(f"{flag} took {items[0]} as its value: give the recording first "
                             f"(sculptbot replay FILE {flag} ...)")
        args.file = items.pop()


def cmd_replay(args) -> int:
    _take_back_the_file(args)
    if args.file is None:
        raise SystemExit("no recording given: sculptbot replay FILE [--check SERVICE ...]")
    if args.topics:   # ROS writes topics with a leading "/" (/arm/state); bus keys cannot begin with one
        args.topics = [t.removeprefix("/") for t in args.topics]
    require_file(args.file)
    if args.check:
        return _check(args)
    options = PlayOptions(_given(args.rate, 1.0), args.topics, _given(args.start_offset, 0.0), bool(args.loop),
                          bool(args.include_runtime), args.playback_duration)
    held = contents(args.file)
    try:
        refuse_empty_selection(held, options)   # before connecting: a selection of nothing costs no wait
    except ValueError as exc:   # the flags select nothing: a usage error
        raise SystemExit(str(exc)) from None
    for pattern in unmatched_patterns(held, options):
        print(f"note: --topics {pattern} matches none of the recording's topics: nothing of it is played",
              file=sys.stderr, flush=True)
    robot = config_from_args(args).robot
    if held.robot and held.robot != robot:
        print(f"note: recorded on robot {held.robot}, replaying onto robot {robot}", file=sys.stderr, flush=True)
    stop, stopped_by = threading.Event(), []
    for sig in STOP_SIGNALS:   # one relay per signal, to exit as the rest of the CLI does: 130 SIGINT, 143 SIGTERM
        on_stop_signal(lambda sig=sig: (stopped_by.append(sig), stop.set()), signals=(sig,))
    bus = Bus(config_from_args(args))
    try:
        connected = time.monotonic()
        _refuse_live_services(bus, _live_services(bus), bool(args.into_live))   # this takes >= 0.6 s itself
        delay = _given(args.delay, 0.5) - (time.monotonic() - connected)
        if delay > 0:
            stop.wait(delay)
        t0 = time.monotonic()
        result = play(bus, args.file, options, stop)
    finally:
        bus.close()
    cut = stop.is_set() and not args.loop   # a signal ended it before the recording's end (--loop ends so)
    print(f"replayed {result.sent} messages in {time.monotonic() - t0:.2f} s"
          + ("; interrupted before the end of the recording" if cut else ""), file=sys.stderr, flush=True)
    for line in result.notes():
        print(line, file=sys.stderr, flush=True)
    for damage in result.damaged:
        print(f"DAMAGED: {damage}: those messages were not played", file=sys.stderr, flush=True)
    return 1 if result.damaged else 128 + stopped_by[0] if cut else 0


def _given(value, default):
    return default if value is None else value


def _check(args) -> int:
    given = [flag for dest, flag in PLAYBACK_FLAGS.items() if getattr(args, dest) is not None]
    if given:
        verb = "applies" if len(given) == 1 else "apply"
        raise SystemExit(f"{', '.join(given)} {verb} only to playback: --check re-executes services offline, "
                         "with the recorded clock, from the whole recording")
    doubled = sorted({n for n in args.check if args.check.count(n) > 1})
    if doubled:
        raise SystemExit(f"--check names {', '.join(doubled)} more than once")
    result = check(args.file, args.check)
    for line in render_check(result):
        print(line, flush=True)
    return result.rc


def _live_services(bus: Bus) -> set[str]:
    """The live services on the target robot that a replay would mix with (each answers for itself)."""
    return {info.service for info in live_infos(bus) if info.kind not in PASSIVE_KINDS}


def _refuse_live_services(bus: Bus, live: set[str], into_live: bool) -> None:
    """Replayed messages reach live services as their own inputs would (a live doubler doubles the replayed
    ticks; a replayed planner/use switches a live planner): refuse unless asked for by --into-live."""
    if live and not into_live:
        raise SystemExit(f"services run live on robot {bus.cfg.robot}: {', '.join(sorted(live))}; the replay "
                         "would mix with their messages (--into-live plays anyway; or replay onto another --robot)")


def render_check(result: CheckResult) -> list[str]:
    """The lines `replay --check` prints: warnings, then one verdict per instance checked, or the problem."""
    lines = [f"warning: {w}" for w in result.warnings]
    lines += [_render_instance(i) for i in result.instances]
    if result.problem:
        lines.append(result.problem)
    return lines


def _render_instance(i: InstanceCheck) -> str:
    if i.verdict == "refused":
        return f"REFUSED {i.service} (instance {i.instance}): {i.detail}"
    if i.verdict == "empty":
        return (f"NOTHING TO CHECK {i.service} ({i.kind}, instance {i.instance}): the recording holds no output or "
                "reply of it, so nothing it did can be compared")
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
