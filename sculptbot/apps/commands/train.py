"""`sculptbot train ...`: offline training jobs, one subcommand each (tokenizer, dynamics). Long jobs
resume from `<out>/ckpt-last.pth`; run them under nice. One job per --out: a second training on an output
another is writing is refused with one line naming the holder (sculptbot/runtime/output_lock.py), as is a
checkpoint that does not read."""
from __future__ import annotations

import dataclasses
from dataclasses import fields

from sculptbot.apps.arg_types import RayAddress, int_in, json_object
from sculptbot.apps.progress import wanted


def register(sub) -> None:
    p = sub.add_parser("train", help="train a model (resumable)")
    tsub = p.add_subparsers(dest="what", required=True, metavar="MODEL")
    _register_tokenizer(tsub)
    _register_dynamics(tsub)


def _register_tokenizer(tsub) -> None:
    from services.model.train_tokenizer import TrainConfig
    p = tsub.add_parser("tokenizer", help="pretrain the Point-BERT dVAE tokenizer on the procedural corpus")
    defaults = TrainConfig()
    for f in fields(TrainConfig):
        if f.name == "overrides":
            continue
        p.add_argument("--" + f.name.replace("_", "-"), type=type(getattr(defaults, f.name)),
                       default=getattr(defaults, f.name), help=f"(default {getattr(defaults, f.name)})")
    p.add_argument("--model-json", default="{}", help="DVAEConfig overrides as a JSON object")
    p.add_argument("--export", default=None, help="after training, write the weights-only file here")
    p.add_argument("--stop-at", type=int_in(1, 10**9), default=None,
                   help="pause at this step (checkpointed; rerun to resume)")
    p.add_argument("--no-progress", action="store_true",
                   help="log lines instead of a progress bar (so does output to a file or pipe)")
    p.set_defaults(func=cmd_tokenizer)


def cmd_tokenizer(args) -> int:
    from pathlib import Path

    from services.model.device import device_or_exit
    from services.model.train_tokenizer import TrainConfig, export_weights, train
    overrides = json_object(args.model_json, "train tokenizer: --model-json")
    cfg = _config(lambda: TrainConfig(**{f.name: getattr(args, f.name) for f in fields(TrainConfig)
                                         if f.name != "overrides"}, overrides=overrides), "train tokenizer")
    device_or_exit(cfg.device, "sculptbot train tokenizer")
    _check_out(cfg.out, "train tokenizer")
    _check_export(args.export, "train tokenizer", "tokenizer", cfg.out)
    ckpt = _one_line(lambda: train(cfg, progress=wanted(args), stop_at=args.stop_at), "train tokenizer")
    if args.export:
        _one_line(lambda: export_weights(ckpt, Path(args.export)), "train tokenizer")
        print(f"exported {args.export}")
    return 0


def _register_dynamics(tsub) -> None:
    p = tsub.add_parser("dynamics", help="train the latent dynamics model (DGCNN token predictor)")
    from services.model.configs import TrainConfig  # torch-free: the flags are its fields
    for name, default in dataclasses.asdict(TrainConfig()).items():
        kw = {"choices": ["approximator", "gt"]} if name == "centroids" else {}
        p.add_argument("--" + name.replace("_", "-"), type=type(default), default=default,
                       help=f"(default {default!r})", **kw)
    p.add_argument("--export", default=None, help="after training, write the service's weights file here")
    p.add_argument("--stop-at", type=int_in(1, 10**9), default=None,
                   help="pause at this step (checkpointed; rerun to resume)")
    p.add_argument("--no-progress", action="store_true",
                   help="log lines instead of a progress bar (so does output to a file or pipe)")
    p.add_argument("--sweep", action="append", default=None, metavar="KEY=V1,V2",
                   help="a hyper-parameter sweep: every combination is a run in <out>/KEY=V,... (repeatable; "
                        "sculptbot/apps/commands/train_sweep.py)")
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS", action=RayAddress,
                   help="with --sweep: each run a Ray task (no ADDRESS: Ray on this machine; 'auto': its cluster)")
    p.set_defaults(func=cmd_dynamics)


def cmd_dynamics(args) -> int:
    from pathlib import Path

    from services.model.device import device_or_exit
    from services.model.train_dynamics import TrainConfig, export, train
    cfg = _config(lambda: TrainConfig(**{f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig)}),
                  "train dynamics")
    if not args.ray:   # on Ray the cluster's GPUs count, not this machine's (train_sweep.gpus_for)
        device_or_exit(cfg.device, "sculptbot train dynamics")
    _check_out(cfg.out, "train dynamics", cache=True)   # a sweep's runs go in folders under it
    if args.sweep:
        if args.export or args.stop_at is not None:
            raise SystemExit("train dynamics: --sweep trains several models: export the chosen one afterwards "
                             "(--export with its --out), and pause by interrupting (each run resumes)")
        from sculptbot.apps.commands.train_sweep import cmd_sweep
        return _one_line(lambda: cmd_sweep(cfg, args.sweep, args.ray), "train dynamics")
    if args.ray:
        raise SystemExit("train dynamics: --ray runs the runs of a --sweep")
    _check_export(args.export, "train dynamics", "dynamics", cfg.out)
    ckpt = _one_line(lambda: train(cfg, progress=wanted(args), stop_at=args.stop_at), "train dynamics")
    if args.export:
        _one_line(lambda: export(ckpt, Path(args.export)), "train dynamics")
        print(f"exported {args.export}")
    return 0


def _config(make, command: str):
    """make() -> a TrainConfig; a setting it refuses as the command's one line (`sculptbot train dynamics:
    error: steps must be at least 1, got 0`, not `sculptbot train: ...`)."""
    try:
        return make()
    except ValueError as exc:
        raise SystemExit(f"{command}: {exc}") from None


def _check_out(path: str, command: str, cache: bool = False) -> None:
    """--out must be a folder this job can write (made if missing), refused before any work; with cache=True
    so must its parent, where train dynamics keeps the code cache beside the runs."""
    import os
    if os.path.exists(path) and not os.path.isdir(path):
        raise SystemExit(f"{command}: --out {path} exists and is not a folder; give the run's folder")
    where = [os.path.abspath(path)] + ([os.path.dirname(os.path.abspath(path))] if cache else [])
    for folder in where:
        _probe_folder(folder, f"{command}: --out {path}")


def _probe_folder(folder: str, what: str) -> None:
    """SystemExit naming `folder` when a file cannot be made in it, or in the nearest folder above it that
    exists (where it would be made): without it a read-only place failed at the output lock, as a "failed"
    PermissionError or an "error" naming the lock's hidden file. Nothing is created but a scratch file."""
    import os
    from sculptbot.runtime.files import probe_writable
    there = folder
    while not os.path.exists(there):
        there = os.path.dirname(there)
    if not os.path.isdir(there):
        raise SystemExit(f"{what}: {there} is a file, not a folder")
    try:
        probe_writable(there)
    except OSError as exc:
        raise SystemExit(f"{what}: cannot write in {there} ({exc.strerror or exc})") from None


def _check_export(path: str | None, command: str, kind: str, out: str) -> None:
    """An --export that cannot be written, or that would replace what it must not (a file that is not
    weights of its kind: the training data, the other model's weights, a checkpoint; the run's own
    checkpoint), is refused before the training, not after it."""
    import os
    if path is None:
        return
    folder = os.path.dirname(os.path.abspath(path)) or "."
    if os.path.isdir(path):
        raise SystemExit(f"{command}: --export {path} is a folder; give the weights file's path")
    if os.path.exists(folder) and not os.path.isdir(folder):
        raise SystemExit(f"{command}: --export {path}: {folder} is not a folder")
    if os.path.realpath(path) == os.path.realpath(os.path.join(out, "ckpt-last.pth")):
        raise SystemExit(f"{command}: --export {path} is the run's own checkpoint, which a resume needs; give "
                         "another path")
    _probe_folder(folder, f"{command}: --export {path}")
    from services.model.checkpoints import CheckpointError, check_export_dest
    try:
        check_export_dest(path, kind)
    except CheckpointError as exc:
        raise SystemExit(f"{command}: {exc}") from None


def _one_line(job, command: str):
    """job(); another job on the output, a checkpoint that does not read, or a refused resume, as the command's
    one-line refusal (`sculptbot train dynamics: error: ...`, not `sculptbot train: error: ...`)."""
    from sculptbot.runtime.output_lock import OutputBusy
    from services.model.checkpoints import CheckpointError
    try:
        return job()
    except (OutputBusy, CheckpointError) as exc:
        raise SystemExit(f"{command}: {exc}") from None
    except (ValueError, FileNotFoundError) as exc:   # bad data, a missing file, a refused setting: exit 2 all the same
        import logging
        if logging.getLogger().isEnabledFor(logging.DEBUG):   # `--log-level DEBUG` shows where, as cli.main does
            raise
        raise SystemExit(f"{command}: {exc}") from None
    except SystemExit as exc:
        if isinstance(exc.code, str) and not exc.code.startswith(command):   # "train dynamics --ray: ..." too
            raise SystemExit(f"{command}: {exc.code}") from None
        raise
