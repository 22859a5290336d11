"""`sculptbot recordings`: the command line of sculptbot/runtime/recordings.py."""
from __future__ import annotations

import sys

from sculptbot.apps.arg_types import int_in
from sculptbot.runtime.bus import key_expression
from sculptbot.runtime.recordings import RecordingReader, format_info, format_message, recover, require_file, summarize


def register(sub) -> None:
    p = sub.add_parser("recordings", help="inspect, print and repair MCAP recordings")
    rsub = p.add_subparsers(dest="recordings_command", required=True, metavar="ACTION")
    q = rsub.add_parser("info", help="topics, schemas, counts, duration and sequence gaps")
    q.add_argument("file")
    q.set_defaults(func=cmd_info)
    q = rsub.add_parser("cat", help="decoded messages, one per line (arrays shown as dtype and shape)")
    q.add_argument("file")
    q.add_argument("--topics", nargs="+", default=None, type=key_expression, help="key expressions, e.g. demo/** (default: all)")
    q.add_argument("--limit", type=int_in(1, 2**62), default=None, help="print at most this many messages")
    q.set_defaults(func=cmd_cat)
    q = rsub.add_parser("export", help="write a recording's viewable channels (Foxglove's schemas) into a new MCAP")
    q.add_argument("file")
    q.add_argument("--foxglove", action="store_true", required=True,
                   help="Foxglove's well-known schemas (protobuf): opens in Foxglove and Rerun")
    q.add_argument("-o", "--output", required=True)
    q.set_defaults(func=cmd_export)
    q = rsub.add_parser("recover", help="rewrite a truncated or unfinished recording as a valid indexed one")
    q.add_argument("file")
    q.add_argument("-o", "--output", required=True)
    q.set_defaults(func=cmd_recover)


def cmd_info(args) -> int:
    """Exit 1 when the file is damaged (its intact parts are still summarised)."""
    require_file(args.file)
    summary = summarize(args.file)
    print(format_info(summary))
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
    for damage in reader.corrupt:
        print(f"DAMAGED: {damage}", file=sys.stderr)
    if not reader.finished and not stopped and not reader.corrupt:
        print(f"note: {args.file} ends early ({reader.error or 'no footer'}): the messages above are those before "
              "it; `sculptbot recordings recover` finishes the file", file=sys.stderr)
    return 1 if reader.corrupt else 0


def cmd_export(args) -> int:
    from sculptbot.apps.viewable import export_foxglove
    require_file(args.file)
    r = export_foxglove(args.file, args.output)
    total = sum(r["topics"].values())
    print(f"exported {total} viewable messages into {args.output}: "
          + ", ".join(f"{t} {n}" for t, n in sorted(r["topics"].items())))
    print(f"open it in Foxglove (Open local file) or Rerun (`rerun {args.output}`)")
    for damage in r["corrupt"]:
        print(f"DAMAGED: {damage}: those messages were not exported", file=sys.stderr)
    return 1 if r["corrupt"] else 0


def cmd_recover(args) -> int:
    require_file(args.file)
    r = recover(args.file, args.output)
    how = "was finished" if r["finished"] else f"stopped at {r['error'] or 'end of data (no footer)'}"
    print(f"recovered {r['messages']} messages into {args.output} (input {how})")
    for damage in r["corrupt"]:
        print(f"  skipped: {damage}")
    return 0
