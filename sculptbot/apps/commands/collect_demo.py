"""`sculptbot collect demo`: the demonstration dataset (Table III's second dataset), made by the oracle.

The paper's demonstrations were a human teleoperating the arm toward cone, cylinder, line, pyramid, T and
X. Here the oracle planner stands in for the human: it plans with the simulated world itself (each of
--samples candidates, half from Algorithm 1 and half random, simulated on a copy of the true clay; no
learned model is involved, so the demonstrations owe nothing to the model they will train), and each trajectory runs from the start cylinder toward one shape
for --max-grasps grasps, each the best of the oracle's candidates. Like a demonstrator it keeps working when
no candidate lowers the CD (it takes the least bad one): with the MPC's stop rule most trajectories would
end at the first step, since from the cylinder few single grasps of the oracle's candidates lower the CD
(measured: 0 of 10 toward X and cone at step 0). --stop restores the rule.

Trajectory t aims at shapes[t % len(shapes)] with planning seed --seed x 100003 + t. Trajectories run on in-process
simulated cells (sculptbot/apps/local_cell.py: the world, four cameras and fusion of the simulated system, no
arm), spread over --workers processes. Every transition is stored like the random dataset (fused clouds
before and after, executed action, true surfaces) plus its target; the file is rewritten after each
finished trajectory, so an interrupted collection resumes with the next unfinished one.

On-policy data (DAgger-style aggregation, issue 11): `--planner cem --weights MODEL --stop` runs the learned
planner itself instead of the oracle, with its own stop rule, so the transitions are the states that planner
visits; `--first-trajectory` numbers them after another dataset's, and `train dynamics --data A,B` trains on
both (services/model/dataset.py load).

Demonstrations that reach their targets (issue 11, Table III retest): `--planner sequence` replays, toward
`reachable/<shape>`, the stored grasp sequence that made that reachable target (services/planner/reachable.npz,
`sculptbot targets reachable`): a demonstrator who knows a way to the shape. The first trajectory of each
shape replays it exactly; the others jitter every action by --jitter standard deviations (--jitter 1 = 1.5 mm
in x and y, 1 mm in z and d, 4 degrees in rz), so the set is not one path repeated. Collect at the fidelity the
sequences were found at (the file records it), or the replay does not make the same clay.
"""
from __future__ import annotations

import os
import sys
import time
from contextlib import ExitStack

import numpy as np

from sculptbot.apps import REPO_ROOT as ROOT
from sculptbot.apps.dataset_file import FIELDS, DatasetFile, check_existing, check_writable
from sculptbot.apps.arg_types import RayAddress, grasp_budget, int_in, json_object
from sculptbot.apps.progress import add_progress_arg, bar, wanted
from sculptbot.interfaces.planner import MAX_SEED, MAX_STEPS
from sculptbot.runtime.files import file_sha256
from sculptbot.runtime.output_lock import OutputBusy, OutputLock
from services.world.clay import FIDELITIES

SHAPES = ("cone", "cylinder", "line", "pyramid", "T", "X")
JITTER_SD = np.array([0.0015, 0.0015, 0.001, 4.0, 0.001])   # --jitter 1: x, y, z, d in m, rz in degrees
DEMO_FIELDS = FIELDS + ("target",)
# Trajectory t of a collection plans with seed --seed * SEED_STRIDE + t, one plan request's seed (MAX_SEED at most)
SEED_STRIDE = 100003


DEFAULT_GRASPS = 6   # a demonstration's grasps (--max-grasps) unless it replays a stored sequence


def register_demo(csub) -> None:
    d = csub.add_parser("demo", help="oracle demonstrations toward target shapes (Table III's demo data)")
    d.add_argument("--shapes", nargs="+", default=list(SHAPES), help=f"targets (default {' '.join(SHAPES)})")
    d.add_argument("--per-shape", type=int_in(1, 100000), default=3, help="trajectories per shape")
    d.add_argument("--max-grasps", type=grasp_budget, default=None,
                   help=f"grasps per trajectory (default {DEFAULT_GRASPS}; with --planner sequence: at most this many "
                        "of each stored sequence, default all of it)")
    d.add_argument("--stop", action="store_true", help="end a trajectory when no candidate improves the CD")
    d.add_argument("--samples", type=int_in(2, 64), default=10,
                   help="oracle candidates per step, half Algorithm 1's, half random, all simulated (>= 2)")
    d.add_argument("--seed", type=int_in(0, MAX_SEED // SEED_STRIDE - 1), default=0)
    d.add_argument("--planner", default="oracle",
                   help="the demonstrator: the oracle (default); 'sequence': replay each reachable target's stored "
                        "grasps toward it; or a learned planner (cem, random, ...: on-policy data)")
    d.add_argument("--jitter", type=float, default=1.0,
                   help="with --planner sequence: action noise of every trajectory but each shape's first, in "
                        "units of 1.5 mm (x, y), 1 mm (z, d), 4 degrees (rz)")
    d.add_argument("--planner-options", default=None, help="the planner's options as JSON (default: its own)")
    d.add_argument("--weights", default=None, help="the dynamics model a learned planner scores with")
    d.add_argument("--first-trajectory", type=int_in(0, 2**31 - 1), default=0,
                   help="number trajectories from here (to aggregate with a dataset whose ids are below it)")
    d.add_argument("--workers", type=int_in(0, 64), default=1,
                   help="simulated cells in parallel (one process each; 0 only with --ray)")
    d.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS", action=RayAddress,
                   help="run the cells as Ray actors: no ADDRESS starts Ray here, 'auto' joins this machine's "
                        "cluster, ray://HEAD:10001 connects to one (--workers: actors, 0 = one per cluster CPU)")
    add_progress_arg(d)
    d.add_argument("--fidelity", default="default", choices=sorted(FIDELITIES), help="clay fidelity of the simulated world")
    d.add_argument("--out", default=os.path.join(ROOT, "out", "demo.npz"),
                   help="dataset file (default out/demo.npz; data/ holds the committed datasets, data/README.md)")
    d.set_defaults(func=cmd_collect_demo)


def jittered(actions: np.ndarray, scale: float, rng: np.random.Generator) -> np.ndarray:
    """The stored actions (K, 5) with Gaussian noise of `scale` x JITTER_SD, kept inside the paper's ranges."""
    from services.model.dataset import ACTION_HI, ACTION_LO
    a = np.asarray(actions, np.float64) + rng.standard_normal((len(actions), 5)) * JITTER_SD * scale
    return np.clip(a, ACTION_LO, ACTION_HI)


def sequence_job(cell, job: dict) -> dict:
    """One replay of a reachable target's stored grasps (jittered unless job["jitter"] is 0), from the start
    cylinder; the transitions are recorded as the oracle's are (runs in a cell worker)."""
    from sculptbot.interfaces.chamfer import chamfer_scaled
    from services.planner.targets import REACHABLE, REACHABLE_PREFIX, load_reachable_file
    shape = job["target"][len(REACHABLE_PREFIX):]
    stored = load_reachable_file(REACHABLE)[shape]
    actions = stored["actions"][:job.get("max_grasps")]   # --max-grasps; None: the whole sequence
    if job["jitter"] > 0:
        actions = jittered(actions, job["jitter"], np.random.default_rng([job["seed"], job["trajectory"]]))
    target = stored["cloud"]
    t0 = time.monotonic()
    cell.reset()
    cloud, _ = cell.observe()
    gt = cell.ground_truth(2048, 0).surface
    initial = chamfer_scaled(cloud.points, target)
    transitions = []
    for step, action in enumerate(actions):
        result = cell.grasp(action, grasp_id=f"sequence:{job['trajectory']}:{step}")
        if not result.ok:
            raise RuntimeError(f"{job['target']} grasp {step}: {result.status}: {result.error}")
        after, _ = cell.observe()
        gt_next = cell.ground_truth(2048, 0).surface
        transitions.append({"states": np.asarray(cloud.points, np.float32),
                            "next_states": np.asarray(after.points, np.float32),
                            "actions": np.asarray(result.executed, np.float64),
                            "requested": np.asarray(action, np.float64),
                            "trajectory": np.int32(job["trajectory"]), "step": np.int32(step),
                            "gt_states": np.asarray(gt, np.float32), "gt_next": np.asarray(gt_next, np.float32),
                            "target": job["target"]})
        cloud, gt = after, gt_next
    return {"transitions": transitions, "grasps": len(actions), "initial_cd": initial,
            "final_cd": chamfer_scaled(cloud.points, target), "stop": "sequence_done",
            "seconds": time.monotonic() - t0}


def demo_job(cell, job: dict) -> dict:
    """One oracle trajectory from the start cylinder toward job["target"] (runs in a cell worker)."""
    from sculptbot.apps.episode import run_episode
    from services.planner.targets import load_target
    if job.get("planner") == "sequence":
        return sequence_job(cell, job)
    cell.reset()
    if job.get("planner", "oracle") == "oracle" and job.get("options") is None:
        n = int(job["samples"])
        # Every candidate simulated (keep 0: no learned model involved), as the demonstrations were made.
        cell.use_planner("oracle", options={"geometric": n - round(n / 2), "samples": round(n / 2), "keep": 0})
    else:  # on-policy: the planner under study, with the model the cell loaded
        cell.use_planner(job["planner"], options=job.get("options"))
    transitions = []
    gt = [cell.ground_truth(2048, 0).surface]

    def on_grasp(step, before, result, after):
        gt.append(cell.ground_truth(2048, 0).surface)
        transitions.append({"states": np.asarray(before.points, np.float32),
                            "next_states": np.asarray(after.points, np.float32),
                            "actions": np.asarray(result.executed, np.float64),
                            "requested": np.asarray(result.requested, np.float64),
                            "trajectory": np.int32(job["trajectory"]), "step": np.int32(step),
                            "gt_states": np.asarray(gt[-2], np.float32), "gt_next": np.asarray(gt[-1], np.float32),
                            "target": job["target"]})

    episode = run_episode(cell, load_target(job["target"]), job["max_grasps"], job["seed"], log=lambda _: None,
                          on_grasp=on_grasp, keep_going=not job.get("stop", False))
    return {"transitions": transitions, "grasps": episode["grasps"], "initial_cd": episode["initial_cd"],
            "final_cd": episode["final_cd"], "stop": episode["stop"] or "max_grasps", "seconds": episode["seconds"]}


def _check_planner_and_shapes(planner: str, options: dict | None, shapes: list[str]) -> None:
    """The demonstrator and every target exist, and the options are the planner's: before any cell is built."""
    from services.planner.planners import installed_planners, load_planner
    from services.planner.targets import load_target
    if planner not in installed_planners():
        raise SystemExit(f"collect demo: --planner {planner!r}: no such planner (installed: "
                         f"{', '.join(sorted(installed_planners()))}, or sequence)")
    try:
        load_planner(planner).resolve_options(options or {})
        for shape in shapes:
            load_target(shape)
    except (ValueError, KeyError) as exc:
        raise SystemExit(f"collect demo: {exc.args[0] if exc.args else exc}") from None


def cmd_collect_demo(args) -> int:
    options = json_object(args.planner_options, "collect demo: --planner-options") if args.planner_options else None
    if args.workers == 0 and not args.ray:
        raise SystemExit("collect demo: --workers 0 (one per cluster CPU) needs --ray; give 1 or more")
    if args.planner == "sequence":
        from services.planner.targets import REACHABLE, REACHABLE_PREFIX, load_reachable_file
        known = load_reachable_file(REACHABLE)
        args.shapes = [s if s.startswith(REACHABLE_PREFIX) else REACHABLE_PREFIX + s for s in args.shapes]
        missing = [s for s in args.shapes if s[len(REACHABLE_PREFIX):] not in known]
        if missing:
            raise SystemExit(f"collect demo: --planner sequence replays stored sequences; none for {missing} "
                             f"(there are: {', '.join(known)})")
        made_at = {known[s[len(REACHABLE_PREFIX):]]["fidelity"] for s in args.shapes}
        if made_at != {args.fidelity}:
            raise SystemExit(f"collect demo: the sequences were found at clay fidelity {sorted(made_at)}; "
                             f"replaying them at --fidelity {args.fidelity} would not make the same clay")
    else:
        if args.max_grasps is None:
            args.max_grasps = DEFAULT_GRASPS
        _check_planner_and_shapes(args.planner, options, args.shapes)
        if args.planner != "oracle" and not args.weights:
            raise SystemExit(f"collect demo: --planner {args.planner} scores with a learned model: pass --weights FILE")
    total = args.per_shape * len(args.shapes)
    if total > SEED_STRIDE:   # trajectory seeds would repeat across --seed values, and pass MAX_SEED
        raise SystemExit(f"collect demo: --per-shape x shapes is {total} trajectories, more than one collection's "
                         f"{SEED_STRIDE}")
    settings = demo_settings(args, options)
    try:   # a --out that is not this collection's: a usage error of this subcommand, before anything is written
        if os.path.exists(args.out):   # a wrong --out is refused before anything is written
            settings = _known_by_path(args.out, settings)
            check_existing(args.out, None, DEMO_FIELDS, settings)
        check_writable(args.out)
    except ValueError as exc:
        raise SystemExit(f"collect demo: {exc}") from None
    with ExitStack() as held:
        try:
            held.enter_context(OutputLock(args.out, "collect demo"))
        except OutputBusy as exc:
            raise SystemExit(f"collect demo: {exc}") from None
        try:
            dataset = DatasetFile(args.out, None, DEMO_FIELDS, settings=settings)
        except ValueError as exc:
            raise SystemExit(f"collect demo: {exc}") from None
        return _collect(args, options, total, dataset)


def demo_settings(args, options: dict | None) -> dict:
    """What makes a demonstration collection's trajectories what they are, stored in its file: a resume with
    others is refused (sculptbot/apps/dataset_file.py). --per-shape only extends; --shapes is checked per
    trajectory (_check_targets). --first-trajectory is one: trajectory t's seed and target follow from
    t - first, so another --first-trajectory would collect the file's trajectories again under new ids."""
    oracle = args.planner == "oracle" and options is None
    return {"planner": args.planner, "planner_options": options, "weights": args.weights,
            "weights_sha256": weights_sha256(args.weights), "stop": args.stop,
            "seed": args.seed, "fidelity": args.fidelity, "max_grasps": args.max_grasps,
            "samples": args.samples if oracle else None,   # what the oracle's candidates are; others' options say
            "jitter": args.jitter if args.planner == "sequence" else None, "first_trajectory": args.first_trajectory}


def weights_sha256(weights: str | None) -> str | None:
    """The sha256 of the --weights file (an ensemble "a.pt+b.pt": each member's, joined by +), found as the
    model service finds it (a bare name is a shipped file): the model is known by its content, so the same
    path retrained in place between a run and its resume is another model. A file that is not there is
    refused now, before any cell is built."""
    if not weights:
        return None
    from services.model.configs import resolve_weights
    try:
        return "+".join(file_sha256(resolve_weights(part)) for part in weights.split("+"))
    except OSError as exc:   # resolve_weights' FileNotFoundError names the file; a folder or unreadable file too
        raise SystemExit(f"collect demo: --weights: {exc}") from None


def _known_by_path(path: str, settings: dict) -> dict:
    """`settings` without the weights' sha256 when the file at `path` was collected before collections stored
    it: its weights are known by their path alone, as they were then (a resume naming them extends it)."""
    try:
        stored = check_existing(path, None, DEMO_FIELDS)
    except ValueError:   # refused by the check that follows, with the same words
        return settings
    if stored is not None and "weights_sha256" not in stored:
        return {k: v for k, v in settings.items() if k != "weights_sha256"}
    return settings


def _check_targets(args, dataset: DatasetFile, total: int) -> None:
    """Each trajectory the file holds aims where these --shapes would aim it."""
    first, shapes = args.first_trajectory, args.shapes
    for t, shape in zip(dataset.finished.get("trajectory", []), dataset.finished.get("target", [])):
        t, shape, rel = int(t), str(shape), int(t) - first
        if 0 <= rel < total and shapes[rel % len(shapes)] != shape:
            raise SystemExit(f"collect demo: {args.out} has trajectory {t} toward {shape!r}, but these --shapes "
                             f"would aim it at {shapes[rel % len(shapes)]!r}: use the same --shapes or another --out")


def demo_jobs(args, options: dict | None, total: int, done: set[int]) -> list[dict]:
    """The jobs of the trajectories not `done` (numbered from 0 at --first-trajectory)."""
    first = args.first_trajectory
    targets = [args.shapes[t % len(args.shapes)] for t in range(total)]
    return [{"trajectory": first + t, "target": targets[t], "seed": args.seed * SEED_STRIDE + t,
             "max_grasps": args.max_grasps, "samples": args.samples, "stop": args.stop, "planner": args.planner,
             # the first trajectory toward each target is its stored sequence as it is: decided by the targets,
             # not by how --shapes spells them ("T line" x2 and "T line T line" x1 collect the same file)
             "options": options, "jitter": 0.0 if targets.index(targets[t]) == t else args.jitter}
            for t in range(total) if t not in done]


def _collect(args, options: dict | None, total: int, dataset: DatasetFile) -> int:
    from sculptbot.apps.cell_pool import run_jobs
    dataset.remove_leftovers()
    _check_targets(args, dataset, total)
    first = args.first_trajectory
    jobs = demo_jobs(args, options, total, {int(t) - first for t in dataset.done()})
    print(f"collect demo: {total - len(jobs)} of {total} trajectories already in {args.out}", flush=True)
    failures = 0
    t0 = time.monotonic()
    progress = bar(len(jobs), "collect demo", wanted(args), unit="trajectory")
    for job, result in run_jobs(jobs, "sculptbot.apps.commands.collect_demo:demo_job", args.workers,
                                {"fidelity": args.fidelity, "max_grasps": args.max_grasps or MAX_STEPS,
                                 "weights": {"model": args.weights} if args.weights else {}}, ray=args.ray):
        progress.update()
        if "error" in result:
            failures += 1
            print(f"collect demo: trajectory {job['trajectory']} ({job['target']}) failed: {result['error']}\n"
                  f"{result.get('traceback', '')}", file=sys.stderr, flush=True)
            continue
        dataset.add(result["transitions"], {"trajectory": job["trajectory"], "target": job["target"],
                                            "grasps": result["grasps"], "initial_cd": result["initial_cd"],
                                            "final_cd": result["final_cd"], "stop": result["stop"],
                                            "seconds": result["seconds"]})
        progress.write(f"collect demo: trajectory {job['trajectory']} -> {job['target']}: {result['grasps']} grasps, "
                       f"CD {result['initial_cd']:.4f} -> {result['final_cd']:.4f} ({result['stop']}, "
                       f"{result['seconds']:.0f} s; {time.monotonic() - t0:.0f} s so far)")
    progress.close()
    n = len(dataset.data["trajectory"])
    done = dataset.done() & set(range(first, first + total))
    print(f"collect demo: {len(done)} of {total} trajectories, {n} transitions in {args.out}", flush=True)
    return 1 if failures else 0
