"""`sculptbot eval ...`: offline evaluations that print a Markdown report, one subcommand each
(`eval dynamics` here; `eval sculpt` in eval_sculpt.py). torch is imported only when run."""
from __future__ import annotations

import os

from sculptbot.apps.arg_types import named_files


def register(sub) -> None:
    p = sub.add_parser("eval", help="evaluate a model or the system offline (prints Markdown)")
    esub = p.add_subparsers(dest="what", required=True, metavar="WHAT")
    _register_dynamics(esub)
    from sculptbot.apps.commands.eval_sculpt import register_sculpt
    register_sculpt(esub)


def _register_dynamics(esub) -> None:
    p = esub.add_parser("dynamics", help="Table I: next-state CD on held-out trajectories, with baselines")
    p.add_argument("--data", default="data/random.npz", help="dataset file (default data/random.npz)")
    p.add_argument("--model", action="append", default=None, metavar="NAME=WEIGHTS",
                   help="a model to evaluate (repeatable); default: the two shipped weights files")
    p.add_argument("--json", default=None, help="also write mean/std/n per row to this file")
    p.add_argument("--device", default="cpu", metavar="auto|cpu|cuda",
                   help="torch device (default cpu: the committed tables are CPU figures; services/model/device.py)")
    p.set_defaults(func=cmd_dynamics)


DEFAULT_MODELS = {"predictor trained on approximator centroids": "services/model/weights/dynamics_approx.pt",
                  "predictor trained on true centroids": "services/model/weights/dynamics_gt.pt"}


MAX_JSON_BYTES = 1 << 20   # a report is a few kB; a larger file at --json is no report of this command


def _check_json_out(path: str, inputs: list[str]) -> None:
    """--json is refused before the evaluation when it is one of the command's own inputs (a dataset or a
    weights file it would overwrite) or cannot be written there."""
    from sculptbot.runtime.files import probe_writable
    for given in inputs:
        if os.path.exists(path) and os.path.exists(given) and os.path.samefile(path, given):
            raise SystemExit(f"eval dynamics: --json {path} is an input of this evaluation ({given}): it would be "
                             "overwritten; give another file")
    if os.path.isdir(path):
        raise SystemExit(f"eval dynamics: --json {path} is a folder; give a file")
    if os.path.isfile(path) and os.path.getsize(path) > 0:   # a weights file or a dataset was overwritten
        import json
        try:
            with open(path, "rb") as f:
                json.loads(f.read(MAX_JSON_BYTES + 1).decode())
        except (ValueError, OSError) as exc:
            raise SystemExit(f"eval dynamics: --json {path} exists and is not a JSON report "
                             f"({type(exc).__name__}): it would be overwritten; give another file") from None
    folder = os.path.dirname(os.path.abspath(path))
    try:
        probe_writable(folder)
    except OSError as exc:
        raise SystemExit(f"eval dynamics: --json {path}: cannot write in {folder} ({exc.strerror or exc})") from None


def cmd_dynamics(args) -> int:
    from services.model.device import device_or_exit
    from services.model.eval_dynamics import run
    device = device_or_exit(args.device, "sculptbot eval dynamics")
    models = named_files(args.model, "eval dynamics: --model", "mine=runs/dynamics.pt") if args.model else DEFAULT_MODELS
    if args.model and len(models) < len(args.model):   # a second NAME= replaced the first without a word
        names = [item.partition("=")[0].strip() for item in args.model]
        raise SystemExit(f"eval dynamics: --model {sorted({n for n in names if names.count(n) > 1})[0]!r} given "
                         "twice; give each model its own name")
    missing = [f"{name} ({path})" for name, path in models.items() if not os.path.isfile(path)]
    if missing:
        raise SystemExit(f"eval dynamics: no weights file for {', '.join(missing)}")
    if args.json:
        _check_json_out(args.json, [*args.data.split(","), *models.values()])
    try:
        print(run(args.data, models, args.json, device))
    except (ValueError, FileNotFoundError) as exc:   # a bad dataset or weights file: named as this command's
        raise SystemExit(f"eval dynamics: {exc}") from None
    return 0
