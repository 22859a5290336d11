"""`sculptbot record`: the command line of sculptbot/runtime/recorder.py."""
from __future__ import annotations

import argparse
import fcntl
import os
import stat
import sys
import threading
import time

from sculptbot.apps.arg_types import int_in, positive_seconds
from sculptbot.runtime.bus import Bus, HEARTBEAT
from sculptbot.runtime.files import probe_writable
from sculptbot.runtime.session import add_bus_args, config_from_args, key_expression
from sculptbot.runtime.output_lock import OutputBusy, OutputLock
from sculptbot.runtime.recorder import MAX_FLUSH_INTERVAL_S, Recorder, log
from sculptbot.runtime.recordings import not_a_regular_file
from sculptbot.runtime.schemas import Heartbeat
from sculptbot.runtime.signals import on_stop_signal



def _identity(path: str) -> tuple[int, int] | None:
    """(device, inode) of the file being recorded, None once it is gone."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino

def register(sub) -> None:
    p = sub.add_parser("record", help="record every message of the robot's namespace to an MCAP file")
    p.add_argument("-o", "--output", required=True, help="MCAP file to write (a new one: see --overwrite)")
    p.add_argument("--overwrite", action="store_true", help="replace the --output file if it exists")
    p.add_argument("--topics", nargs="+", action="extend", default=None, type=namespace_topic,
                   help="key expressions relative to the robot namespace (default **; one leading \"/\" is "
                        "dropped, as ROS writes topics; given twice, both lists); _info/** is always added")
    p.add_argument("--duration", type=positive_seconds, default=None, help="stop after this many seconds")
    p.add_argument("--flush-interval", type=float, default=1.0,
                   help="seconds; after a kill -9 all but the last interval is in the file "
                        f"(max {MAX_FLUSH_INTERVAL_S})")
    p.add_argument("--compression", default="zstd", choices=["zstd", "lz4", "none"],
                   help="MCAP chunk compression (default zstd, level 3; readers need no flag)")
    p.add_argument("--queue-mb", type=int_in(1, 65536), default=256, help="memory for messages waiting to be written")
    p.add_argument("--viewable", action="store_true",
                   help="also write Foxglove channels (images, clouds, transforms, the grasp, CDs) beside the exact "
                        "msgpack ones, so the file opens in Foxglove and Rerun (sculptbot/apps/viewable.py)")
    add_bus_args(p)
    p.set_defaults(func=cmd_record)


def namespace_topic(text: str) -> str:
    """argparse type of --topics: a key expression relative to the robot namespace. One leading "/" is dropped:
    ROS writes topics so (/arm/state), and a bus key cannot begin with one."""
    key = text[1:] if text.startswith("/") else text
    try:
        return key_expression(key)
    except argparse.ArgumentTypeError as exc:   # it names the pattern without its "/": name the one given too
        if key == text:
            raise
        raise argparse.ArgumentTypeError(f"{text!r}: {exc}") from None


def output_problem(path: str, overwrite: bool = False) -> str | None:
    """Why a recorder could not write `path`, or None. Tools that start a recorder (sculpt, demo) ask before
    they launch a cell, so a bad --recording is refused in a second, not after the cell's cold start.
    Only a regular file is ever replaced, and --overwrite does not change that: opening a FIFO for writing
    waits for ever for a reader (a `record -o FIFO` that no signal ended), a device is no file to replace
    (`recover -o /dev/null` as root replaced /dev/null), and a symbolic link, dangling or not, is refused too:
    os.replace would put the file where the link is while opening it writes wherever it points
    (sculptbot/runtime/recordings.py not_a_regular_file)."""
    if path and os.path.isdir(path):
        return f"{path} is a directory"
    if not os.path.basename(path):   # "": recover wrote all of ".part", then failed to rename it to ""
        return f"{path!r} names no file: give a file name"
    kind = not_a_regular_file(path, follow=False)
    if kind:
        return f"{path} is {kind}, not a regular file: give the path of a new or regular file"
    if os.path.isfile(path) and os.path.getsize(path) and not overwrite:
        return f"{path} exists ({os.path.getsize(path)} bytes)"
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        return f"{folder}: no such directory"
    if not os.access(folder, os.W_OK) or (os.path.exists(path) and not os.access(path, os.W_OK)):
        return f"{path}: not writable"
    try:   # what os.access cannot tell (root, a read-only or full file system): a scratch file made there
        probe_writable(folder)
    except OSError as exc:
        return f"{path}: cannot write in {folder} ({exc.strerror or exc})"
    return None


def out_folder(path: str) -> None:
    """--out made and written to once, now: a folder that cannot take a tool's PNG and log is said before
    its run, not after it (sculpt, demo)."""
    from sculptbot.runtime.files import make_writable_folder
    try:
        make_writable_folder(path)
    except OSError as exc:
        raise ValueError(f"--out {path}: cannot write there ({exc.strerror or exc}): give another folder") from None


MIN_FLUSH_INTERVAL_S = 0.01   # below it the writer spins a core and writes a chunk per message


def topic_roots() -> set[str]:
    """The first segments of the cell's topics and endpoints (camera, fusion, model, ...)."""
    from sculptbot.interfaces import topics
    return {t.topic.split("/")[0] for t in vars(topics).values() if hasattr(t, "topic")}


def namespace_hints(patterns: list[str], prefix: str) -> list[str]:
    """A line for each pattern written with the bus prefix (sculptbot/ROBOT/) or the robot's name before it:
    topics are relative to the namespace, so such a pattern names keys that no service publishes."""
    root, robot = prefix.split("/", 1)
    hints = []
    for pattern in patterns:
        records = f"topics are relative to the robot's namespace: it records {prefix}/{pattern}"
        if pattern == prefix or pattern.startswith(prefix + "/"):
            hints.append(f"--topics {pattern}: {records}; did you mean {pattern[len(prefix) + 1:] or '**'}?")
        elif pattern.startswith(root + "/"):
            other, _, rest = pattern[len(root) + 1:].partition("/")
            if "*" in other:   # a pattern over robots: one recorder records one robot's namespace
                hints.append(f"--topics {pattern}: {records}; leave out {root}/{other}/ (--topics {rest or '**'}), "
                             "and give --robot NAME for each robot to record")
            else:
                hints.append(f"--topics {pattern}: {records}; for robot {other}'s keys give --robot {other} "
                             f"--topics {rest or '**'}")
        elif pattern.startswith(robot + "/") and robot not in topic_roots():   # else it may be a topic
            hints.append(f"--topics {pattern}: {records}; did you mean {pattern[len(robot) + 1:]}?")
    return hints


def cmd_record(args) -> int:
    if not MIN_FLUSH_INTERVAL_S <= args.flush_interval <= MAX_FLUSH_INTERVAL_S:
        raise SystemExit(f"--flush-interval must be in [{MIN_FLUSH_INTERVAL_S}, {MAX_FLUSH_INTERVAL_S}] s, got "
                         f"{args.flush_interval:g}")
    problem = output_problem(args.output, overwrite=True)   # existing files: the --overwrite rule below
    if problem:   # before the lock: a FIFO, device or link at -o is left as it was, with no lock file beside it
        raise SystemExit(f"record: -o {problem}")
    if args.viewable:   # refused now, not found out message by message in the file's counts
        from services.viewer.bridge import SdkMissing, require_sdk
        try:
            require_sdk()
        except SdkMissing as exc:
            raise SystemExit(f"record: --viewable: {exc}") from None
    # One recorder per file: two at once (or an --overwrite of a file another records) interleaved their
    # chunks into a file neither could read, and both said "recorded".
    lock = OutputLock(args.output, "sculptbot record")
    try:
        lock.__enter__()
    except OutputBusy as exc:
        raise SystemExit(f"record: {exc}") from None
    try:
        if os.path.isfile(args.output) and os.path.getsize(args.output) and not args.overwrite:
            raise SystemExit(f"record: {args.output} exists ({os.path.getsize(args.output)} bytes): give a new -o, "
                             "or --overwrite to replace it")
        return _record(args)
    finally:
        lock.__exit__(None, None, None)


def _record(args) -> int:
    created = not os.path.exists(args.output)
    try:   # O_NONBLOCK: a FIFO made at -o since output_problem looked fails here (ENXIO) instead of waiting
        fd = os.open(args.output, os.O_WRONLY | os.O_CREAT | os.O_APPEND | os.O_NONBLOCK, 0o666)
    except OSError as exc:
        raise SystemExit(f"record: cannot write {args.output} ({exc.strerror or exc})") from None
    rc = None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise SystemExit(f"record: -o {args.output} is not a regular file: give the path of a new or regular "
                             "file")
        # The lock beside the output is by name: a hard link to a file another recorder writes is another
        # name, and two recorders interleaved their chunks in the one file (the first said "recorded 9
        # messages" of a file that held 2). The file itself is locked too, for as long as it is written.
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            created = False
            raise SystemExit(f"record: {args.output} is being written by another recorder under another name (a "
                             "hard link to its file): wait for it to end, or give another output") from None
        rc = _record_locked(args)
        return rc
    finally:
        # A recorder that failed before its first bytes (no router, a file-size limit, a full disk) leaves no
        # empty file behind: `recordings info` called it "not an MCAP recording".
        if rc != 0 and created and os.path.isfile(args.output) and os.path.getsize(args.output) == 0:
            os.remove(args.output)
        os.close(fd)


def _record_locked(args) -> int:
    stop = threading.Event()
    on_stop_signal(stop.set)
    bus = Bus(config_from_args(args))
    for hint in namespace_hints(args.topics or [], bus.prefix):
        print(f"warning: {hint}", file=sys.stderr, flush=True)
    derive = None
    if args.viewable:
        from sculptbot.apps.viewable import Viewable
        derive = Viewable()
    rec = Recorder(bus, args.output, args.topics, args.flush_interval, args.queue_mb << 20, derive=derive,
                   compression=args.compression)
    deadline = time.monotonic() + args.duration if args.duration is not None else None
    gone, beat, t0 = "", None, time.monotonic()
    try:
        try:
            rec.start()
        except OSError as exc:   # a full disk or a file-size limit at its first bytes: the file named, in a line
            gone = f"cannot write {args.output} ({exc.strerror or exc})"
            return 1
        st = os.fstat(rec.writer.fileno())   # the file it opened, not whatever has the name by now
        written_to = (st.st_dev, st.st_ino)
        # Announced once subscribed: tools that start a recorder wait for this token before acting.
        # It heartbeats like a service, so `sculptbot status` shows its counts and any drops.
        bus.liveliness_token("recorder")
        beat = bus.publisher(f"{HEARTBEAT}/recorder/{bus.instance}", Heartbeat)
        t0 = next_beat = time.monotonic()
        log.info("recording %s on robot %s to %s", " ".join(rec.topics), bus.cfg.robot, args.output)
        while not stop.is_set() and not rec.done.is_set():
            if time.monotonic() >= next_beat and _identity(args.output) != written_to:
                gone = (f"{args.output} was removed or replaced while recording (its folder deleted?): what was "
                        "recorded is lost")
                break
            if time.monotonic() >= next_beat:
                st = rec.stats()
                beat.put(Heartbeat(service="recorder", instance=bus.instance, kind="recorder",
                                   state="degraded" if st["dropped"] else "running",
                                   last_error=f"dropped {st['dropped']} messages" if st["dropped"] else "",
                                   uptime_s=time.monotonic() - t0, handled=st["written"], errors=st["dropped"],
                                   details={"file": args.output, **st}))
                next_beat += 1.0
            left = deadline - time.monotonic() if deadline is not None else 0.5
            if left <= 0:
                break
            stop.wait(min(left, 0.5))
    finally:
        stats = rec.stop()
        if beat is not None:   # as a service says it stops: the custodian forgets it, `status` does not call it GONE
            try:
                beat.put(Heartbeat(service="recorder", instance=bus.instance, kind="recorder", state="stopping",
                                   uptime_s=time.monotonic() - t0, handled=stats["written"], errors=stats["dropped"]))
            except Exception as exc:   # its session closed under it: no one to tell
                log.debug("no stopping heartbeat: %s", exc)
        bus.close()
        if gone:   # said here: the return in the try above ends the command too
            print(f"sculptbot record: failed: {gone}", file=sys.stderr, flush=True)
    if gone:
        return 1
    if rec.failed:
        print(f"sculptbot record: failed: writing {args.output}: {rec.failed}, after {stats['written']} messages; "
              f"what was written before its last flush is kept: `sculptbot recordings recover {args.output} -o "
              "FIXED.mcap` finishes it", file=sys.stderr, flush=True)
        return 1
    secs = (rec.stop_ns - rec.start_ns) / 1e9
    if args.topics and stats["written"] <= stats["infos_written"]:   # the _info/** always added aside
        print(f"note: no message on robot {bus.cfg.robot} matched --topics {' '.join(args.topics)} in {secs:.1f} s "
              "(`sculptbot status` lists what runs)", file=sys.stderr, flush=True)
    try:   # the payloads' size is not the file's (zstd, arrays stored once): 59.7 MB received made a 19.1 MB file
        on_disk = f", {os.path.getsize(args.output) / 1e6:.1f} MB on disk"
    except OSError:
        on_disk = ""
    print(f"recorded {stats['written']} messages ({stats['bytes'] / 1e6:.1f} MB received{on_disk}) in {secs:.1f} s "
          f"to {args.output}; "
          f"dropped {stats['dropped']} ({stats['dropped_bytes'] / 1e6:.1f} MB), "
          f"undecodable {stats['undecodable']}, service infos fetched {stats['info_fetched']}"
          + (f"; {stats['viewable']} viewable messages beside them" if args.viewable else ""), flush=True)
    return 0
