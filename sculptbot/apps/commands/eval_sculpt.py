"""`sculptbot eval sculpt`: the paper's sculpting experiments (Tables II and III) in simulation.

For each target, each method and each seed, one episode from the start cylinder (sculptbot/apps/episode.py: the
same loop as `sculptbot sculpt`), run on in-process simulated cells (sculptbot/apps/local_cell.py: the world,
cameras, fusion, model and planner services of the simulated system, without the arm), spread over
--workers processes, each its own world. A method is PLANNER/DATA (the planner with the dynamics model
trained on that data: the names of eval_sculpt_setup.WEIGHTS, or NAME=PATH by --weights) or "oracle" /
"oracle-rim" / "oracle-extent" / "oracle-ahead" / "oracle-cem" (the random-data model, or ORACLE/DATA's, shortlists; the simulated world
itself scores the shortlist). Each
finished run is appended to runs.jsonl in the report folder (flushed to disk), so an interrupted evaluation
resumes with the runs it lacks and the report can be rebuilt at any point (--report-only).

One folder, one setting: a run records the settings of SETTINGS, its oracle_keep (oracles) and its model's
weights file and sha256 (hashed once per command); a resume that differs in any of them, or a folder whose
runs differ (--report-only too), is refused naming what differs. A run recorded before the hash existed is
known by its weights path only (a resume giving that file again extends it). One job per folder: a run
holds the folder's lock (sculptbot/runtime/output_lock.py); a second is refused naming the first.
"""
from __future__ import annotations

import json
import os
import re
import sys
import time

import numpy as np

from sculptbot.apps.arg_types import RayAddress, grasp_budget, int_in, named_files, planning_seed
from sculptbot.apps.episode import add_episode_args, check_episode_args
from sculptbot.apps.progress import add_progress_arg, bar, wanted
from sculptbot.interfaces.chamfer import CD_NAME
from sculptbot.runtime.files import atomic_write, file_sha256, probe_writable, remove_leftovers
from services.world.clay import FIDELITIES

from sculptbot.apps import REPO_ROOT as ROOT  # noqa: E402
from sculptbot.apps.commands.eval_sculpt_setup import (DEFAULT_METHODS, LIBRARY, METHODS, ORACLES, SETTING_DEFAULTS, SETTINGS,  # noqa: E402,F401
                                                       TARGETS, WEIGHTS, cloud_name, is_oracle, mixed_settings, parse_method,
                                                       run_data, same_file)


def register_sculpt(esub) -> None:
    p = esub.add_parser("sculpt", help="Tables II/III: sculpt each target with each method and seed")
    p.add_argument("--targets", nargs="+", default=list(TARGETS))
    p.add_argument("--methods", nargs="+", default=list(DEFAULT_METHODS),
                   help=f"PLANNER/DATA (DATA: {', '.join(WEIGHTS)}, or a --weights name), "
                        f"{' or '.join(ORACLES)}")
    p.add_argument("--seeds", nargs="+", type=planning_seed, default=[0, 1, 2])
    p.add_argument("--max-grasps", type=grasp_budget, default=16, help="the grasp budget of each run (1..1000)")
    p.add_argument("--oracle-keep", type=int_in(1, 64), default=5,
                   help="candidates the oracle simulates per step (the shortlisting model's best of its pool; "
                        "1..64, the world simulates at most 64)")
    p.add_argument("--planner-option", action="append", default=[], metavar="KEY=VALUE", dest="planner_option",
                   help="an option for every method's planner (repeatable; e.g. widths=300 or "
                        "widths=[150,300]); a run records the options given, not the planner's defaults, so one report "
                        "folder holds one setting of them")
    add_episode_args(p)
    p.add_argument("--workers", type=int_in(0, 64), default=1,
                   help="simulated cells in parallel (one process each; 0 only with --ray)")
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS", action=RayAddress,
                   help="run the cells as Ray actors: no ADDRESS starts Ray here, 'auto' joins this machine's "
                        "cluster, ray://HEAD:10001 connects to one (--workers: actors, 0 = one per cluster CPU)")
    add_progress_arg(p)
    p.add_argument("--fidelity", default="fast", choices=sorted(FIDELITIES),
                   help="clay fidelity of the simulated world (fast: as reports/sculpt was made; or default)")
    p.add_argument("--weights", action="append", default=None, metavar="DATA=FILE",
                   help=f"dynamics weights per data name (default {WEIGHTS})")
    p.add_argument("--report", default=os.path.join(ROOT, "reports", "sculpt"),
                   help="folder for runs.jsonl, README.md and the PNGs")
    p.add_argument("--report-only", action="store_true", help="rebuild the report from runs.jsonl, run nothing")
    p.set_defaults(func=cmd_eval_sculpt)


def parse_planner_options(text: str) -> dict:
    """A run's recorded planner_options ("widths=300,min_gain_rel=0.02") as the planner's options."""
    from sculptbot.apps.commands.planner import parse_options
    return parse_options(split_options(text), flag="eval sculpt: --planner-option")


def split_options(text: str) -> list[str]:
    """"widths=[1,2],samples=50" -> ["widths=[1,2]", "samples=50"]: split at the commas before a KEY=."""
    return [o.strip() for o in re.split(r",(?=\s*[A-Za-z_][A-Za-z0-9_]*\s*=)", text) if o.strip()]


def check_planner_options(methods, options: dict, oracle_keep: int) -> None:
    """Every method's planner takes these options (names and bounds), or the command ends naming which
    does not: before any run, not in each worker."""
    from services.planner.planners import load_planner
    for method in methods:
        planner = parse_method(method)[0]
        try:
            planner_class = load_planner(planner)
        except KeyError as exc:
            raise SystemExit(f"eval sculpt: method {method}: {exc.args[0]}") from None
        try:
            planner_class.resolve_options({**({"keep": oracle_keep} if planner in ORACLES else {}), **options})
        except (ValueError, KeyError, TypeError) as exc:
            raise SystemExit(f"eval sculpt: --planner-option for {method}: {exc.args[0] if exc.args else exc}") from None


def check_targets(names) -> None:
    """Every --targets entry loads (a library or reachable name, or a good file), or the command ends
    naming the first that does not: before any cell is built, not in each worker."""
    from services.planner.targets import load_target
    for name in names:
        try:
            load_target(name)
        except (ValueError, KeyError) as exc:
            raise SystemExit(f"eval sculpt: --targets: {exc.args[0] if exc.args else exc}") from None


def run_key(target: str, method: str, seed: int) -> str:
    return f"{target}|{method}|{seed}"


def eval_job(cell, job: dict) -> dict:
    """One episode (runs in a cell worker)."""
    from sculptbot.apps.episode import run_episode
    from services.planner.targets import load_target
    planner, data = parse_method(job["method"])
    cell.reset()
    options = {"keep": job["oracle_keep"]} if planner in ORACLES else {}
    options.update(parse_planner_options(job.get("planner_options", "")))
    cell.use_planner(planner, options or None, model=data)
    from sculptbot.interfaces.shape_metrics import shape_scores
    target = load_target(job["target"])
    episode = run_episode(cell, target, job["max_grasps"], job["seed"], log=lambda _: None,
                          patience=job.get("patience", 0), keep_going=job.get("keep_going", False))
    out = {k: episode[k] for k in ("grasps", "initial_cd", "final_cd", "stop", "seconds", "steps", "result")}
    out.update({f"initial_{k}": v for k, v in shape_scores(episode["start"], target).items()})
    out.update(shape_scores(episode["result"], target))
    return out


RECORD_KEYS = {"target", "method", "seed", "grasps", "initial_cd", "final_cd"}   # what the report reads of each


def load_runs(path: str) -> dict[str, dict]:
    runs = {}
    if os.path.exists(path):
        with open(path, "rb") as fh:
            for n, raw in enumerate(fh, 1):
                try:
                    line = raw.decode("utf-8")
                    r = json.loads(line) if line.strip() else None
                except (UnicodeDecodeError, json.JSONDecodeError):  # cut short by a kill, or damaged: made again
                    print(f"eval sculpt: {path}:{n} is not a whole record; ignored", file=sys.stderr)
                    continue
                if r and (not isinstance(r, dict) or not RECORD_KEYS <= set(r)):
                    lacks = sorted(RECORD_KEYS - set(r)) if isinstance(r, dict) else sorted(RECORD_KEYS)
                    print(f"eval sculpt: {path}:{n} is not a run record (it has no {', '.join(lacks)}); ignored",
                          file=sys.stderr)
                    continue
                if r:
                    for key, value in SETTING_DEFAULTS.items():
                        r.setdefault(key, value)
                    runs[run_key(r["target"], r["method"], r["seed"])] = r
    return runs


def end_whole(path: str) -> None:
    """Before records are appended: a last line cut short (a kill mid-write) is dropped, so the next record
    starts a line of its own (its run is made again); a whole record that only lacks its newline gets it."""
    if not os.path.exists(path):
        return
    with open(path, "rb+") as fh:
        size = fh.seek(0, os.SEEK_END)
        start = size
        while start > 0:   # back to the last newline, a block at a time
            step = min(65536, start)
            fh.seek(start - step)
            block = fh.read(step)
            cut = block.rfind(b"\n")
            if cut >= 0:
                start = start - step + cut + 1
                break
            start -= step
        if start == size:
            return
        fh.seek(start)
        tail = fh.read()
        try:
            whole = isinstance(json.loads(tail), dict)
        except ValueError:
            whole = False
        if whole:
            fh.seek(size)
            fh.write(b"\n")
        else:
            fh.truncate(start)
            print(f"eval sculpt: {path}: dropped its last line, cut short ({size - start} bytes; not a whole "
                  "record): that run is made again", file=sys.stderr, flush=True)
        fh.flush()
        os.fsync(fh.fileno())


def append_run(path: str, record: dict) -> None:
    """One record, one line, on disk before the next run is counted done."""
    with open(path, "a") as fh:
        fh.write(json.dumps(record) + "\n")
        fh.flush()
        os.fsync(fh.fileno())


def check_weights_files(paths: list[str]) -> None:
    """Each weights file loads as a model of finite numbers, or the command ends naming it: a file that is no
    model, or a diverged training's, is said once now, not by every episode's planner."""
    from services.model.dynamics import load_model
    for path in paths:
        try:
            load_model(path)
        except ValueError as exc:
            raise SystemExit(f"eval sculpt: {exc}") from None


def weights_sha256(weights: str, cache: dict) -> str:
    """The sha256 of a weights file ("a.pt+b.pt", an ensemble: each member's, joined by +), each file read
    once per command (cache)."""
    out = []
    for part in weights.split("+"):
        key = os.path.realpath(part)
        if key not in cache:
            cache[key] = file_sha256(part)
        out.append(cache[key])
    return "+".join(out)


def check_writable(folder: str, runs_path: str) -> None:
    """The report folder takes new files and its outputs can be rewritten, or the command ends now, not after
    its first episode."""
    for where in (folder, os.path.join(folder, "clouds")):
        try:
            probe_writable(where)
        except OSError as exc:
            raise SystemExit(f"eval sculpt: --report {folder}: cannot write in {where} ({exc.strerror or exc}); "
                             "make it writable or give another --report folder") from None
    for name in ("runs.jsonl", "README.md", "final_cd_library.png", "final_cd_reachable.png", "shapes_library.png",
                 "shapes_reachable.png"):
        path = os.path.join(folder, name)
        if os.path.exists(path):
            try:
                open(path, "ab").close()
            except OSError as exc:
                raise SystemExit(f"eval sculpt: --report {folder}: cannot write {path} ({exc.strerror or exc}); "
                                 "make it writable or give another --report folder") from None


def _setting_hint(key: str, value) -> str:
    """The flags that give a setting the value a report folder's runs were made with."""
    flag = f"--{key.replace('_', '-')}"
    if key == "planner_options":
        return f"pass the same --planner-option flags ({value or 'none'})"
    if isinstance(value, bool):
        return f"pass {flag}" if value else f"leave out {flag}"
    return f"pass {flag} {value}"


def cmd_eval_sculpt(args) -> int:
    from contextlib import nullcontext

    from sculptbot.runtime.output_lock import OutputBusy, OutputLock
    check_episode_args(args, "eval sculpt")
    # One canonical text per setting (what runs record and a table compares): each KEY=VALUE once, sorted.
    pairs = sorted(p for o in args.planner_option for p in split_options(o))
    args.planner_options, options = ",".join(pairs), parse_planner_options(",".join(pairs))
    if len(options) < len(pairs):
        keys = [p.partition("=")[0].strip() for p in pairs]
        raise SystemExit(f"eval sculpt: --planner-option names {sorted({k for k in keys if keys.count(k) > 1})} "
                         f"more than once")
    weights = {**WEIGHTS, **named_files(args.weights or [], "eval sculpt: --weights", "mine=runs/dynamics.pt")}
    for flag, given in (("--targets", args.targets), ("--methods", args.methods), ("--seeds", args.seeds)):
        twice = sorted({str(v) for v in given if given.count(v) > 1})
        if twice:   # each would run its episodes again, and the table count them twice
            raise SystemExit(f"eval sculpt: {flag} names {', '.join(twice)} more than once")
    if not args.report_only:
        check_planner_options(args.methods, options, args.oracle_keep)
        check_targets(args.targets)
        if args.workers == 0 and not args.ray:
            raise SystemExit("eval sculpt: --workers 0 (one per cluster CPU) needs --ray; give 1 or more")
        try:
            os.makedirs(os.path.join(args.report, "clouds"), exist_ok=True)
        except OSError as exc:
            raise SystemExit(f"eval sculpt: --report {args.report}: cannot make it ({exc.strerror or exc})") from None
    # One job per folder: the settings check, the runs and the report under one lock (a report-only rebuild
    # writes nothing a run needs, and takes none).
    try:
        with nullcontext() if args.report_only else OutputLock(args.report, "eval sculpt"):
            return _eval_sculpt(args, weights)
    except OutputBusy as exc:
        raise SystemExit(f"eval sculpt: --report {exc}") from None


def _eval_sculpt(args, weights: dict) -> int:
    from sculptbot.apps.cell_pool import run_jobs
    from sculptbot.apps.commands.eval_sculpt_report import write_report
    runs_path = os.path.join(args.report, "runs.jsonl")
    if not args.report_only:
        check_writable(args.report, runs_path)
    runs = load_runs(runs_path)
    if args.report_only and not runs:
        raise SystemExit(f"eval sculpt: --report-only: no runs in {runs_path} to report")
    os.makedirs(os.path.join(args.report, "clouds"), exist_ok=True)
    if not args.report_only:   # under the folder's lock: the temp files of cloud writes a kill cut short
        remove_leftovers(os.path.join(args.report, "clouds"), every=True)
    mixed = mixed_settings(runs)
    if mixed:   # one table, one setting: never averaged together
        raise SystemExit(f"eval sculpt: {runs_path} holds runs of different settings: {'; '.join(mixed)}; a report "
                         "holds one setting of each: move the runs of the others into another folder")
    for key in SETTINGS if not args.report_only else ():
        other = sorted({r.get(key) for r in runs.values()} - {getattr(args, key)}, key=str)
        if other:
            raise SystemExit(f"eval sculpt: {runs_path} holds runs with {key} {other}, not {getattr(args, key)!r}: "
                             f"{_setting_hint(key, other[0])} to extend it, or another --report folder")
    needed = {parse_method(m)[1] for m in args.methods}
    missing = [f"{d} ({weights.get(d, 'no file given')})" for d in needed   # "a.pt+b.pt": an ensemble (model service)
               if not all(os.path.exists(part) for part in weights.get(d, "").split("+"))]
    if missing and not args.report_only:
        raise SystemExit(f"eval sculpt: no weights for {', '.join(missing)}; pass --weights DATA=FILE")
    if not args.report_only:
        check_weights_files(sorted({p for d in needed for p in weights[d].split("+")}))
    hashes = {} if args.report_only else _check_resume_models(args, runs, runs_path, weights, needed)
    # Seed-major order: an interrupted evaluation has whole seeds of every target and method.
    jobs = [{"target": t, "method": m, "seed": s, "max_grasps": args.max_grasps, "oracle_keep": args.oracle_keep,
             "patience": args.patience, "keep_going": args.keep_going, "planner_options": args.planner_options}
            for s in args.seeds for t in args.targets for m in args.methods if run_key(t, m, s) not in runs]
    print(f"eval sculpt: {len(runs)} runs in {runs_path}" + ("" if args.report_only else f"; {len(jobs)} to run"),
          flush=True)
    failures = 0
    if not args.report_only and jobs:
        end_whole(runs_path)   # the first record starts a line of its own
        cell_kwargs = {"fidelity": args.fidelity, "weights": {d: weights[d] for d in sorted(needed)},
                       "max_grasps": args.max_grasps, "points": args.points}
        t0 = time.monotonic()
        progress = bar(len(jobs), "eval sculpt", wanted(args), unit="run")
        for job, result in run_jobs(jobs, "sculptbot.apps.commands.eval_sculpt:eval_job", args.workers, cell_kwargs,
                                    ray=args.ray):
            progress.update()
            if "error" in result:
                failures += 1
                print(f"eval sculpt: {run_key(**{k: job[k] for k in ('target', 'method', 'seed')})} failed: "
                      f"{result['error']}\n{result.get('traceback', '')}", file=sys.stderr, flush=True)
                continue
            planner, data = parse_method(job["method"])
            # Whole or not at all, and on disk before the record that names it (a power cut left a record
            # pointing at an empty cloud; a kill only makes the run again, as it has no record yet).
            save_cloud(os.path.join(args.report, "clouds", cloud_name(job["target"], job["method"], job["seed"])),
                       np.asarray(result.pop("result"), np.float32))
            record = {"target": job["target"], "method": job["method"], "seed": job["seed"],
                      "max_grasps": job["max_grasps"], "fidelity": args.fidelity, "points": args.points,
                      "patience": args.patience, "keep_going": args.keep_going,
                      "planner_options": args.planner_options,
                      "oracle_keep": job["oracle_keep"] if planner in ORACLES else None,
                      "weights": weights[data], "weights_sha256": hashes[data], **result}
            append_run(runs_path, record)
            runs[run_key(job["target"], job["method"], job["seed"])] = record
            progress.write(f"eval sculpt: {job['target']:20s} {job['method']:22s} seed {job['seed']}: "
                           f"{result['grasps']:2d} grasps, CD {result['initial_cd']:.4f} -> {result['final_cd']:.4f}, "
                           f"IoU {result['iou']:.2f} ({result['seconds']:.0f} s; "
                           f"{time.monotonic() - t0:.0f} s so far)")
        progress.close()
    path = write_report(args.report, runs, " ".join(["sculptbot", "eval", "sculpt"] + sys.argv[3:]))
    print(f"eval sculpt: report {path} [{CD_NAME}]", flush=True)
    return 1 if failures else 0


def _check_resume_models(args, runs: dict, runs_path: str, weights: dict, needed) -> dict[str, str]:
    """A resume's --oracle-keep and weights are those of the folder's runs, or the command ends naming what
    differs. Returns {data: sha256 of its weights} (each file hashed once). A run recorded before the hash
    existed is known by its path only: the same file given again extends it (its content then unknown)."""
    if any(is_oracle(m) for m in args.methods):
        keeps = sorted({r["oracle_keep"] for r in runs.values() if is_oracle(r["method"])
                        and r.get("oracle_keep") is not None} - {args.oracle_keep})
        if keeps:
            raise SystemExit(f"eval sculpt: {runs_path} holds oracle runs with oracle_keep {keeps}, not "
                             f"{args.oracle_keep}: pass --oracle-keep {keeps[0]} to extend it, or another --report "
                             "folder")
    cache, hashes = {}, {}
    for data in sorted(needed):
        hashes[data] = weights_sha256(weights[data], cache)
        for r in runs.values():
            if run_data(r) != data or not r.get("weights"):
                continue
            if r.get("weights_sha256"):
                differs = r["weights_sha256"] != hashes[data]
                was = f"{r['weights']} (sha256 {r['weights_sha256'][:12]})"
                now = f"{weights[data]} (sha256 {hashes[data][:12]})"
            else:
                differs = same_file(r["weights"]) != same_file(weights[data])
                was, now = f"{r['weights']} (no sha256 recorded)", weights[data]
            if differs:
                raise SystemExit(f"eval sculpt: {runs_path} holds runs of {data} with weights {was}, not {now}"
                                 f"{' (the file changed since)' if r['weights'] == weights[data] else ''}: pass "
                                 f"--weights {data}=FILE with the weights of those runs to extend it, or another "
                                 "--report folder")
    return hashes


def save_cloud(path: str, cloud: np.ndarray) -> None:
    """A result cloud as .npy, written atomically (sculptbot/runtime/files.py atomic_write: fsynced, then
    renamed; a kill leaves a hidden temp file, which the next run's start removes)."""
    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:   # a file object: np.save given a name would add ".npy" to the temp name
            np.save(f, cloud)
    atomic_write(path, write)
