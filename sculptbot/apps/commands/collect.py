"""`sculptbot collect random`: the paper's random-action dataset, collected over the running system.

Per trajectory: the world resets to the start cylinder, the cell observes (capture round -> fusion's clay
cloud), then `--grasps` times: a uniformly random grasp in the paper's ranges (or, with `--sampler rim`, one
on the observed clay's outline; with `--sampler extent`, a full-height squeeze of the observed clay toward
the trajectory's own target footprint) through the arm, observe again. Every transition (cloud before,
executed action, cloud after, and in simulation the true surfaces) goes to the dataset file, rewritten
atomically after each finished trajectory: an interrupted collection resumes with the first unfinished
trajectory. A recorder logs the conversation (clouds, grasps, world commands; camera frames with
--record-frames) to MCAP, one file per cell and run.

With `--launch FILE --cells N` it starts N simulated cells itself (one robot namespace and one simulated
robot address each, one shared router) and spreads the trajectories over them.

With `--in-process --workers N` (data at scale) the trajectories run on in-process simulated cells
(sculptbot/apps/local_cell.py: world, cameras and fusion, grasps by the world's squeeze, no arm and no bus),
one per worker process, at the fast clay fidelity by default. `--warmup K` starts every odd trajectory
from an already sculpted state: K unrecorded random grasps after the reset. `--shard-trajectories S`
writes trajectories t to `OUT/shard-{t // S:03d}.npz` (OUT a folder), so each rewrite stays small and
every file stays under 20 MB with `--half` (float16 clouds: 0.3 mm steps at these coordinates, below
the fused clouds' noise); services/model/dataset.py reads such a folder as one dataset.
"""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import threading
import time
from contextlib import ExitStack

import numpy as np
import yaml

from sculptbot.runtime.files import make_writable_folder
from sculptbot.runtime.bus import BusConfig
from sculptbot.runtime.session import add_bus_args, config_from_args
from sculptbot.apps.cell import spawn_sculptbot, stop_process, waiting_notice
from sculptbot.apps.arg_types import RayAddress, grasp_budget, int_in
from sculptbot.apps.progress import add_progress_arg, bar, wanted
from services.world.clay import FIDELITIES

from sculptbot.apps import REPO_ROOT as ROOT  # noqa: E402
from sculptbot.interfaces.action import ACTION_HIGH, ACTION_LOW  # noqa: E402  (the paper's ranges)
# The world's commands are traced; its renders and ground-truth replies are not (images, every particle).
RECORDED_TOPICS = ["fusion/**", "world/**", "arm/state", "_trace/arm/**", "_trace/world/reset", "_trace/world/squeeze",
                   "_trace/world/snapshot/**", "_trace/world/calibration_object/**", "_info/**", "_heartbeat/**"]
from sculptbot.apps.dataset_file import FIELDS, DatasetFile, check_existing, check_writable  # noqa: E402,F401
from sculptbot.runtime.output_lock import OutputBusy, OutputLock  # noqa: E402

PROGRESS_LINE_S = 60.0   # without a bar (a log file, a pipe): a count line at most this often


def register(sub) -> None:
    p = sub.add_parser("collect", help="collect a dataset over the running system")
    csub = p.add_subparsers(dest="what", required=True, metavar="DATASET")
    r = csub.add_parser("random", help="uniformly random grasps from the start shape (the paper's random data; "
                                        "--sampler rim: grasps on the clay's outline)")
    r.add_argument("--trajectories", type=int_in(1, 10**6), default=15)
    r.add_argument("--grasps", type=grasp_budget, default=10, help="grasps per trajectory")
    # out/, not data/: the committed data/random.npz predates stored run settings and is never extended.
    r.add_argument("--out", default=os.path.join(ROOT, "out", "random.npz"),
                   help="dataset file, or folder of shards with --shard-trajectories (default out/random.npz; "
                        "data/ holds the committed datasets, data/README.md)")
    r.add_argument("--seed", type=int_in(0, 2**31), default=0, help="trajectory t draws its actions from seed (seed, t)")
    r.add_argument("--launch", default=None, help="start simulated cells from this launch file first")
    r.add_argument("--cells", type=int_in(1, 64), default=1, help="with --launch: how many cells to run in parallel")
    r.add_argument("--recordings", default=os.path.join(ROOT, "recordings"), help="folder for the MCAP files")
    r.add_argument("--record-frames", action="store_true", help="also record camera frames (1.5 MB each)")
    add_progress_arg(r)
    r.add_argument("--in-process", action="store_true", help="in-process simulated cells, no bus (data at scale)")
    r.add_argument("--workers", type=int_in(0, 64), default=1,
                   help="with --in-process: cells in parallel, one process each (0 only with --ray)")
    r.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS", action=RayAddress,
                   help="run the cells as Ray actors: no ADDRESS starts Ray here, 'auto' joins this machine's "
                        "cluster, ray://HEAD:10001 connects to one (--workers: actors, 0 = one per cluster CPU)")
    r.add_argument("--fidelity", default="fast", choices=sorted(FIDELITIES), help="with --in-process: the clay fidelity")
    r.add_argument("--warmup", type=int_in(0, 1000), default=0,
                   help="odd trajectories start after this many unrecorded random grasps (sculpted states)")
    r.add_argument("--shard-trajectories", type=int_in(0, 10**6), default=0,
                   help="with --in-process: OUT is a folder of shards of this many trajectories each")
    r.add_argument("--half", action="store_true", help="store the clouds as float16")
    r.add_argument("--sampler", choices=SAMPLERS, default="uniform",
                   help="where the recorded grasps come from: uniform in the action ranges (the paper's random "
                        "data), or rim: on the observed clay's outline (services/planner/samplers.py, the grasps "
                        "cem-rim proposes), or extent: full-height squeezes to the widths of a library footprint "
                        "turned and shrunk at random, one per trajectory (samplers.extent); warm-up grasps stay "
                        "uniform")
    r.add_argument("--first-trajectory", type=int_in(0, 10**6), default=0,
                   help="with --in-process: collect trajectories first..trajectories-1 only (another process "
                        "may do the others into the same sharded folder, on whole shards)")
    add_bus_args(r)
    r.set_defaults(func=cmd_collect_random)
    from sculptbot.apps.commands.collect_demo import register_demo
    register_demo(csub)


SAMPLERS = ("uniform", "rim", "extent")


SQUEEZE_SCALE = (0.5, 0.8)   # footprint scales: the library's narrowest widths run 2.6-7.1 cm, the start's 6.2


def squeeze_target(rng: np.random.Generator) -> np.ndarray:
    """The footprint `--sampler extent` squeezes toward for one trajectory: a library shape (any of them,
    services/planner/targets.py) turned about the stage centre by a uniform yaw and shrunk across by a
    uniform factor in SQUEEZE_SCALE (the narrowest footprint widths then run 1.3-5.7 cm, and extent closes
    to 0.9-1.05 of the footprint's width along its chosen direction, at most d's 5 cm), so the squeezes
    close along every direction and to many widths, not only toward the evaluated targets as placed; every
    shrunk footprint is narrower than the start cylinder along some direction. Unshrunk, five of the eight
    footprints (X, T, triangle, cone, pyramid) are at least as wide as the start cylinder in every
    direction, and samplers.extent would fall back to uniform draws from the first grasp."""
    from services.planner.targets import STAGE_CENTRE, library_names, load_target
    pts = load_target(library_names()[rng.integers(len(library_names()))]).astype(np.float64)
    yaw, scale = rng.uniform(-np.pi, np.pi), rng.uniform(*SQUEEZE_SCALE)
    turn = scale * np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    pts[:, :2] = (pts[:, :2] - STAGE_CENTRE) @ turn.T + STAGE_CENTRE
    return pts.astype(np.float32)


def sample_action(rng: np.random.Generator, cloud=None, sampler: str = "uniform", target=None) -> np.ndarray:
    """One grasp: uniform in the action ranges, or (sampler "rim") on the outline of the observed cloud, or
    (sampler "extent") a squeeze of the observed cloud toward `target`'s widths."""
    if sampler == "rim":
        from services.planner.samplers import rim
        return rim(np.asarray(cloud.points, np.float32), rng, 1)[0]
    if sampler == "extent":
        from services.planner.samplers import extent
        return extent(np.asarray(cloud.points, np.float32), target, rng, 1)[0]
    return rng.uniform(ACTION_LOW, ACTION_HIGH)


def collect_trajectory(cell, traj: int, grasps: int, seed: int, on_grasp=None, warmup: int = 0,
                       sampler: str = "uniform") -> list[dict]:
    """Reset, `warmup` unrecorded random grasps, observe, then `grasps` grasps from `sampler` each followed
    by an observation."""
    rng = np.random.default_rng([seed, traj])
    target = squeeze_target(rng) if sampler == "extent" else None
    cell.reset()
    for _ in range(warmup):
        result = cell.grasp(sample_action(rng))
        if not result.ok:
            raise RuntimeError(f"trajectory {traj} warm-up grasp: the arm reported {result.error}")
    cloud, _ = cell.observe()
    gt = cell.ground_truth(surface_points=2048, seed=0).surface
    out = []
    for step in range(grasps):
        requested = sample_action(rng, cloud, sampler, target)
        result = cell.grasp(requested)
        if not result.ok or result.error:   # a grasp made but faulted after its squeeze is no clean transition
            raise RuntimeError(f"trajectory {traj} grasp {step}: the arm reported {result.error}")
        next_cloud, _ = cell.observe()
        next_gt = cell.ground_truth(surface_points=2048, seed=0).surface
        out.append({"states": np.asarray(cloud.points, np.float32),
                    "next_states": np.asarray(next_cloud.points, np.float32),
                    "actions": np.asarray(result.executed, np.float64), "requested": requested,
                    "trajectory": np.int32(traj), "step": np.int32(step),
                    "gt_states": np.asarray(gt, np.float32), "gt_next": np.asarray(next_gt, np.float32)})
        cloud, gt = next_cloud, next_gt
        if on_grasp:
            on_grasp()
    return out


def _with_retries(run, what: str, attempts: int = 3):
    """A trajectory that fails (a robot error, a lost frame) is collected again from the reset: its
    actions come from its own seed, so the retry is the same trajectory."""
    for attempt in range(1, attempts + 1):
        try:
            return run()
        except (RuntimeError, TimeoutError) as exc:
            if attempt == attempts:
                raise
            print(f"collect: {what} failed ({exc}); attempt {attempt + 1} of {attempts}", file=sys.stderr,
                  flush=True)


def _free_robot_hosts(count: int) -> list[str]:
    """`count` loopback addresses (127.0.K.2, K from 10) on which libfranka's fixed ports are free now: a
    simulated robot serves there. Fixed ones (127.0.10+i.2) collided when two collections from copies of one
    launch file ran side by side."""
    import socket

    from sculptbot.interfaces.cell import LIBFRANKA_PORTS
    found = []
    for k in range(10, 256):
        host = f"127.0.{k}.2"
        try:
            for port in LIBFRANKA_PORTS:
                with socket.socket() as probe:
                    probe.bind((host, port))
        except OSError:   # taken (another cell's robot), or no such loopback address here
            continue
        found.append(host)
        if len(found) == count:
            return found
    raise SystemExit(f"collect: no {count} loopback addresses 127.0.K.2 with libfranka's ports "
                     f"{LIBFRANKA_PORTS} free (found {len(found)})")


def _cell_launch_files(launch: str, cells: int, folder: str) -> list[tuple[str, str]]:
    """(robot namespace, launch file) per cell: own namespace and simulated robot address, one router."""
    with open(launch) as fh:
        base = yaml.safe_load(fh)
    files = []
    for i, host in enumerate(_free_robot_hosts(cells)):
        spec = yaml.safe_load(yaml.safe_dump(base))
        spec["robot"] = f"{base.get('robot', 'sim')}-{i}"
        if i > 0:
            spec["router"] = False
        for entry in spec["services"]:
            if entry["kind"] == "world":
                entry.setdefault("config", {})["robot_host"] = host
            if entry["kind"] == "arm":
                entry.setdefault("config", {})["host"] = host
        path = os.path.join(folder, f"cell{i}.yaml")
        with open(path, "w") as fh:
            yaml.safe_dump(spec, fh)
        files.append((spec["robot"], path))
    return files


def random_job(cell, job: dict) -> dict:
    """One random trajectory on an in-process cell (a cell_pool worker)."""
    trs = collect_trajectory(cell, job["trajectory"], job["grasps"], job["seed"], warmup=job["warmup"],
                             sampler=job["sampler"])
    if job["half"]:
        for tr in trs:
            for k in ("states", "next_states", "gt_states", "gt_next"):
                tr[k] = tr[k].astype(np.float16)
    return {"transitions": trs}


def run_settings(args, in_process: bool) -> dict:
    """What makes a random collection's trajectories what they are, stored in its files: a resume with
    others is refused (sculptbot/apps/dataset_file.py). Not the number of trajectories nor
    --first-trajectory (trajectory t is the same whichever run collects it), nor --workers / --ray / --cells."""
    return {"in_process": in_process, "grasps": args.grasps, "seed": args.seed, "sampler": args.sampler,
            "warmup": args.warmup, "half": args.half, "shard_trajectories": args.shard_trajectories,
            "fidelity": args.fidelity if in_process else "the cell's own"}


def _refused(exc: Exception) -> SystemExit:
    """A --out that is not this collection's to extend (dataset_file.py says why), or that another job holds
    (OutputBusy): a usage error, named as this subcommand's (`collect random: ...`) with the usage above it."""
    return SystemExit(f"collect random: {exc}")


def _folder_datasets(folder: str) -> list[str]:
    """The dataset files services/model/dataset.py reads from a folder (not hidden temporary or lock files)."""
    if not os.path.isdir(folder):
        return []
    return sorted(os.path.join(folder, n) for n in os.listdir(folder) if n.endswith(".npz") and not n.startswith("."))


def _in_process(args) -> int:
    from sculptbot.apps.cell_pool import run_jobs
    if not (0 if args.ray else 1) <= args.workers <= 64 or args.warmup < 0 or args.shard_trajectories < 0:
        raise SystemExit("collect: --workers must be in 1..64, --warmup and --shard-trajectories >= 0")
    shard = args.shard_trajectories
    if args.first_trajectory and shard and args.first_trajectory % shard:
        raise SystemExit(f"collect: --first-trajectory must start a shard (a multiple of {shard})")
    settings = run_settings(args, True)

    def file_of(t: int) -> str:
        return os.path.join(args.out, f"shard-{t // shard:03d}.npz") if shard else args.out
    span = range(args.first_trajectory, args.trajectories)
    mine = list(dict.fromkeys(file_of(t) for t in (range(span.start, span.stop, shard) if shard else span[:1])))
    # Every dataset file of a sharded folder is one dataset: its shards outside this run's span (another
    # process's, an earlier run's) must have been made with these settings too, --shard-trajectories included.
    checked = mine + [p for p in _folder_datasets(args.out) if p not in mine] if shard else mine
    try:
        for path in checked:   # before anything is written: a wrong --out is refused as it is
            if os.path.exists(path):
                check_existing(path, args.grasps, FIELDS, settings)
        check_writable(args.out, folder=bool(shard))
    except ValueError as exc:
        raise _refused(exc) from None
    with ExitStack() as held:
        try:   # one job per file: another process may collect other shards of the folder meanwhile
            for path in mine:
                held.enter_context(OutputLock(path, "collect random"))
        except OutputBusy as exc:
            raise _refused(exc) from None
        try:
            for path in checked:   # again, now that nobody else writes them
                if path not in mine and os.path.exists(path):
                    check_existing(path, args.grasps, FIELDS, settings)
            files = {path: DatasetFile(path, args.grasps, settings=settings) for path in mine}
        except ValueError as exc:
            raise _refused(exc) from None
        for f in files.values():
            f.remove_leftovers()
        todo = [t for t in span if t not in files[file_of(t)].done()]
        print(f"collect: {len(span) - len(todo)} of {len(span)} trajectories already in {args.out}", flush=True)
        jobs = [{"trajectory": t, "grasps": args.grasps, "seed": args.seed, "half": args.half,
                 "warmup": args.warmup if t % 2 else 0, "sampler": args.sampler} for t in todo]
        failures = 0
        with bar(len(jobs), "trajectories", wanted(args), unit="trajectory", every_s=PROGRESS_LINE_S) as progress:
            for job, result in run_jobs(jobs, "sculptbot.apps.commands.collect:random_job", args.workers,
                                        {"fidelity": args.fidelity, "weights": {}}, ray=args.ray):
                if "error" in result:
                    failures += 1
                    progress.write(f"collect: trajectory {job['trajectory']} failed: {result['error']}",
                                   file=sys.stderr)
                else:
                    files[file_of(job["trajectory"])].add(result["transitions"])
                progress.update(1)
    done = sum(len(f.done() & set(span)) for f in files.values())
    print(f"collect: {done} of {len(span)} trajectories ({done * args.grasps} transitions) in {args.out}",
          flush=True)
    return 1 if failures else 0


def cmd_collect_random(args) -> int:
    if args.first_trajectory >= args.trajectories:
        raise SystemExit(f"collect random: --first-trajectory {args.first_trajectory} is not below --trajectories "
                         f"{args.trajectories}: nothing to collect")
    if args.in_process:
        return _in_process(args)
    if args.ray:
        raise SystemExit("collect random: --ray runs in-process cells on Ray actors: add --in-process")
    only_in_process = [flag for flag, given in (("--workers", args.workers != 1), ("--warmup", args.warmup),
                                                ("--shard-trajectories", args.shard_trajectories), ("--half", args.half),
                                                ("--first-trajectory", args.first_trajectory))
                       if given]
    if only_in_process:
        raise SystemExit(f"collect random: {', '.join(only_in_process)} "
                         f"{'takes' if len(only_in_process) == 1 else 'take'} effect only with --in-process (a cell "
                         f"over the bus is set by its launch file)")

    settings = run_settings(args, False)
    try:
        if os.path.exists(args.out):   # a wrong --out is refused before anything is written
            check_existing(args.out, args.grasps, FIELDS, settings)
        check_writable(args.out)
    except ValueError as exc:
        raise _refused(exc) from None
    try:   # its recorder refused it only after the cell was up, and collect waited 60 s for a recorder never there
        make_writable_folder(args.recordings)
    except OSError as exc:
        raise SystemExit(f"collect random: --recordings {args.recordings}: cannot write the recordings there "
                         f"({exc.strerror or exc}); give a writable folder") from None
    with ExitStack() as held:
        try:
            held.enter_context(OutputLock(args.out, "collect random"))
        except OutputBusy as exc:
            raise _refused(exc) from None
        try:
            dataset = DatasetFile(args.out, args.grasps, settings=settings)
        except ValueError as exc:
            raise _refused(exc) from None
        return _over_the_bus(args, dataset)


def _over_the_bus(args, dataset: DatasetFile) -> int:
    from sculptbot.apps.cell import Cell
    dataset.remove_leftovers()
    todo = [t for t in range(args.trajectories) if t not in dataset.done()]
    print(f"collect: {args.trajectories - len(todo)} of {args.trajectories} trajectories already in {args.out}",
          flush=True)
    if not todo:
        return 0
    base_cfg = config_from_args(args)
    procs: list[subprocess.Popen] = []
    tmpdir = tempfile.mkdtemp(prefix="sculptbot-collect-")
    if args.launch:
        cells = [(robot, path) for robot, path in _cell_launch_files(args.launch, args.cells, tmpdir)]
        for _, path in cells:
            procs.append(spawn_sculptbot("up", path))
            time.sleep(2.0)  # the first file's router comes up before the others connect
        robots = [robot for robot, _ in cells]
    else:
        robots = [base_cfg.robot]
    os.makedirs(args.recordings, exist_ok=True)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    errors: list[str] = []
    progress = bar(len(todo) * args.grasps, "grasps", wanted(args), unit="grasp", every_s=PROGRESS_LINE_S)
    bar_lock = threading.Lock()

    def tick():
        with bar_lock:
            progress.update(1)

    def work(i: int, robot: str):
        cfg = BusConfig(**{**base_cfg.__dict__, "robot": robot})
        recorder = None
        try:
            with Cell(cfg) as cell:
                if args.launch:   # its `up` exiting (a refused file, a taken port) ends the wait, and the retries
                    cell.supervisor = procs[i]
                cell.wait_for(["world", "arm", "fusion", *cell.cameras], timeout=600,
                              notice=waiting_notice("collect", robot, launched=bool(args.launch)))
                topics = RECORDED_TOPICS + (["camera/**"] if args.record_frames else [])
                mcap = os.path.join(args.recordings, f"collect-random-{robot}-{stamp}.mcap")
                recorder = spawn_sculptbot("record", "-o", mcap,
                                           "--topics", *topics, *cfg.to_args())
                cell.wait_for(["recorder"], timeout=60)
                for traj in todo[i::len(robots)]:
                    dataset.add(_with_retries(lambda: collect_trajectory(cell, traj, args.grasps, args.seed, tick,
                                                                      sampler=args.sampler),
                                              f"{robot} trajectory {traj}"))
        except Exception as exc:  # the other cells go on; what finished is saved
            errors.append(f"{robot}: {type(exc).__name__}: {exc}")
        finally:
            if recorder is not None:
                stop_process(recorder)

    threads = [threading.Thread(target=work, args=(i, r)) for i, r in enumerate(robots)]
    try:
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        progress.close()
        for p in procs:
            stop_process(p, timeout=60)
    done = dataset.done() & set(range(args.trajectories))
    print(f"collect: {len(done)} of {args.trajectories} trajectories ({len(done) * args.grasps} transitions) "
          f"in {args.out}", flush=True)
    for e in errors:
        print(f"collect: error: {e}", file=sys.stderr, flush=True)
    return 1 if errors else 0
