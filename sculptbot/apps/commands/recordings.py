"""`sculptbot recordings`: the command line of sculptbot/runtime/recordings.py."""
from __future__ import annotations

import os
import sys

from sculptbot.apps.arg_types import int_in
from sculptbot.apps.commands.record import namespace_topic, output_problem
from sculptbot.runtime.recording_tools import format_info, format_message, recover, summarize
from sculptbot.runtime.recordings import PART_SUFFIX, RecordingReader, not_a_regular_file, require_file, same_file

TOPICS_HELP = ('key expressions, e.g. fusion/** (default: all). One leading "/" is dropped from topics and patterns '
               'alike before matching (MCAP topics may begin with one, bus keys cannot): ** selects every topic, '
               '/view/** the viewable copies; given twice, both lists')


def register(sub) -> None:
    p = sub.add_parser("recordings", help="inspect, print and repair MCAP recordings")
    rsub = p.add_subparsers(dest="recordings_command", required=True, metavar="ACTION")
    q = rsub.add_parser("info", help="topics, schemas, counts, duration and sequence gaps")
    q.add_argument("file")
    q.set_defaults(func=cmd_info)
    q = rsub.add_parser("cat", help="decoded messages, one per line (arrays shown as dtype and shape)")
    q.add_argument("file")
    q.add_argument("--topics", nargs="+", action="extend", default=None, type=recorded_topic_pattern, help=TOPICS_HELP)
    q.add_argument("--limit", type=int_in(1, 2**62), default=None, help="print at most this many messages")
    q.set_defaults(func=cmd_cat)
    q = rsub.add_parser("export", help="write a recording's viewable channels (Foxglove's schemas) into a new MCAP")
    q.add_argument("file")
    q.add_argument("--foxglove", action="store_true", required=True,
                   help="Foxglove's well-known schemas (protobuf): opens in Foxglove and Rerun")
    add_output_args(q)
    q.set_defaults(func=cmd_export)
    q = rsub.add_parser("recover", help="rewrite a truncated or unfinished recording as a valid indexed one")
    q.add_argument("file")
    add_output_args(q)
    q.set_defaults(func=cmd_recover)


def add_output_args(q) -> None:
    q.add_argument("-o", "--output", required=True,
                   help=f"MCAP file to write, never the input (a new one: see --overwrite); written as "
                        f"OUTPUT{PART_SUFFIX} and renamed when complete")
    q.add_argument("--overwrite", action="store_true", help=f"replace the --output file (and OUTPUT{PART_SUFFIX}) "
                                                            "if it exists")


def recorded_topic_pattern(text: str) -> str:
    """argparse type of `cat --topics`: a key expression, optionally after one "/", kept (runtime
    RecordedTopicFilter drops it on both sides)."""
    namespace_topic(text)
    return text


def refuse_bad_output(action: str, src: str, out: str, overwrite: bool) -> None:
    """Exit 2 unless `out` may be written: never the input (not even through a link), never anything but a
    regular file (record.py output_problem), an existing file only with --overwrite (the convention of
    `sculptbot record`, sculptbot/apps/commands/record.py)."""
    part = out + PART_SUFFIX
    for path in (out, part):
        if same_file(src, path):
            raise SystemExit(f"recordings {action}: {path} is the input {src}: give a new -o")
    problem = output_problem(out, overwrite=True)   # a FIFO, device or link is refused even with --overwrite
    kind = not_a_regular_file(part, follow=False)   # the .part is opened for writing: a FIFO there waits for ever
    if not problem and kind:
        problem = f"{part} is {kind}, not a regular file: remove it, or give another -o"
    if problem:
        raise SystemExit(f"recordings {action}: -o {problem}")
    for path in (out, part):
        if os.path.isfile(path) and os.path.getsize(path) and not overwrite:
            raise SystemExit(f"recordings {action}: {path} exists ({os.path.getsize(path)} bytes): give a new -o, "
                             "or --overwrite to replace it")


def cmd_info(args) -> int:
    """Exit 1 when the file is damaged (its intact parts are still summarised)."""
    require_file(args.file)
    summary = summarize(args.file)
    try:
        print(format_info(summary))
    except BrokenPipeError:  # `| head`
        sys.stderr.close()
    return 1 if summary["corrupt"] else 0


def cmd_cat(args) -> int:
    require_file(args.file)
    t0, shown, stopped = None, 0, False
    reader = RecordingReader(args.file)
    try:
        for rec in reader.messages(args.topics):
            if args.limit is not None and shown >= args.limit:
                stopped = True
                break
            shown += 1
            t0 = rec.log_time if t0 is None else t0
            print(format_message(rec, t0))
    except BrokenPipeError:  # `| head`
        sys.stderr.close()
        return 0
    for warning in reader.warnings:
        print(f"warning: {args.file}: {warning}", file=sys.stderr)
    for damage in reader.corrupt:
        print(f"DAMAGED: {damage}", file=sys.stderr)
    if args.topics and not shown:   # a pattern that matched nothing would otherwise print nothing at all
        print(f"note: no message in {args.file} is on a topic matching {' '.join(args.topics)}; "
              f"its topics: {topics_line(reader)}", file=sys.stderr)
    if reader.appended:
        print(f"warning: {args.file}: {reader.appended}: not read (a recording ends at its footer)", file=sys.stderr)
    if not reader.finished and not stopped and not reader.corrupt:
        print(f"note: {args.file} ends early ({reader.error or 'no footer'}): the messages above are those before "
              "it; `sculptbot recordings recover` finishes the file", file=sys.stderr)
    return 1 if reader.corrupt else 0


def topics_line(reader: RecordingReader, most: int = 12) -> str:
    """The recorded topics, sorted, for a note: the first `most`, then how many more."""
    topics = sorted({ch.topic for ch in reader.channels.values()})
    if not topics:
        return "none"
    more = f" and {len(topics) - most} more (`sculptbot recordings info`)" if len(topics) > most else ""
    return ", ".join(topics[:most]) + more


def cmd_export(args) -> int:
    from services.viewer.bridge import SdkMissing, require_sdk
    require_file(args.file)
    refuse_bad_output("export", args.file, args.output, args.overwrite)
    RecordingReader(args.file).check()
    try:
        require_sdk()
    except SdkMissing as exc:  # as --ray without Ray (sculptbot/apps/ray_pool.py): exit 2, naming the package
        raise SystemExit(f"recordings export: --foxglove: {exc}") from None
    from sculptbot.apps.viewable import export_foxglove
    r = export_foxglove(args.file, args.output)
    total = sum(r["topics"].values())
    if not total:   # an empty file would open in Foxglove without a word: none was written
        held = summarize(args.file)["topics"]
        viewable = [t for t in held if t.startswith("/view/")]
        why = (f"it holds viewable copies already ({', '.join(sorted(viewable)[:3])}, ...): open it as it is"
               if viewable else f"its {sum(t['count'] for t in held.values())} messages are on "
               f"{', '.join(sorted(held)[:8])}{', ...' if len(held) > 8 else ''}, none of which is drawn" if held
               else "it holds no messages")
        print(f"sculptbot recordings export: failed: nothing in {args.file} converts to a viewable message ({why}); "
              f"{args.output} not written" + (" (the file there is as it was)" if os.path.exists(args.output) else ""),
              file=sys.stderr)
        return 1
    print(f"exported {total} viewable messages into {args.output}: "
          + ", ".join(f"{t} {n}" for t, n in sorted(r["topics"].items())))
    print(f"open it in Foxglove (Open local file) or Rerun (`rerun {args.output}`)")
    failed = r["failed"]
    if failed:  # the recording keeps them; only the viewable copy lacks them
        print(f"{failed} message{'s' if failed != 1 else ''} could not be converted whole "
              f"(first: {getattr(failed, 'first', '') or 'no reason recorded'}): what could not is not in "
              f"{args.output}", file=sys.stderr)
    for damage in r["corrupt"]:
        print(f"DAMAGED: {damage}: those messages were not exported", file=sys.stderr)
    if r["ends_early"] and not r["corrupt"]:   # as `recordings cat` says: a recording its writer never finished
        print(f"note: {args.file} ends early ({r['ends_early']}): exported what it holds up to there", file=sys.stderr)
    return 1 if r["corrupt"] else 0


def cmd_recover(args) -> int:
    require_file(args.file)
    refuse_bad_output("recover", args.file, args.output, args.overwrite)
    r = recover(args.file, args.output)
    how = "was finished" if r["finished"] else f"ends early: {r['error'] or 'no footer'}"
    print(f"recovered {r['messages']} messages into {args.output} (input {how})")
    if not r["messages"]:   # a finished file of nothing: said, so it is not taken for the run it was meant to keep
        print(f"warning: {args.file} holds no message that could be recovered: {args.output} is an empty recording",
              file=sys.stderr)
    for damage in r["corrupt"]:
        print(f"  skipped: {damage}")
    if r["appended"]:
        print(f"warning: {args.file}: {r['appended']}: not copied into {args.output}", file=sys.stderr)
    return 0
