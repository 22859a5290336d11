"""`sculptbot targets ...`: the target sets.

`sculptbot targets reachable` builds the *reachable* targets (services/planner/reachable.npz): for each
library shape, a stored sequence of at most --grasps grasps that the simulator turns the start cylinder
into something close to that shape, and the clay that sequence leaves. A planner that reaches such a
target has done all a planner can; one that does not has failed, not met an impossible shape (a library
solid may have sharp corners the clay cannot take, so its best CD is unknown).

Search (greedy, on the simulated clay itself): at each step the candidates of both paper samplers
(Algorithm 1's 35 toward the library shape, random shooting's 2500) are ranked by the learned model; the
best --shortlist of them and --explore random others are simulated from the present clay, and the grasp
whose result has the lowest CD to the library shape is kept. The search ends after --grasps grasps or when
no simulated candidate lowers that CD. The stored target is the final clay's surface (2048 points, seed 0).

Its observation floor is measured too: the sequence is replayed in an in-process cell (sculptbot/
local_cell.py: the same world, cameras and fusion as an evaluation) and the fused cloud's CD to the target
is taken over --floor-rounds capture rounds. That is what a perfect planner would score, since every
evaluation CD is observed through the cameras.

Resumable: the file is rewritten (atomically) after each finished shape, and a shape already in it is
skipped. Each shape records the settings it was made with (SETTINGS: --grasps, --shortlist, --explore,
--seed, --fidelity, --floor-rounds and the sha256 of the shortlisting model's weights); a resume with other
settings is refused naming them, so one file holds one setting. A shape made before the settings were
stored (the committed reachable.npz) records only its fidelity: that is checked, the rest is unknown and
accepted. One job per file: a run holds the file's lock (sculptbot/runtime/output_lock.py).
"""
from __future__ import annotations

import os
import time

import numpy as np

from sculptbot.apps import REPO_ROOT as ROOT
from sculptbot.apps.arg_types import int_in
from sculptbot.runtime.files import file_sha256
from services.world.clay import FIDELITIES

# What makes a reachable target, recorded with each shape and compared on a resume ("model": the weights file
# that shortlists, for the eye; its sha256 is what is compared).
SETTINGS = ("grasps", "shortlist", "explore", "seed", "fidelity", "floor_rounds", "model_sha256")


def register(sub) -> None:
    from services.planner.targets import LIBRARY, NAMES, REACHABLE
    p = sub.add_parser("targets", help="build the target sets (the library's solids, the reachable targets)")
    tsub = p.add_subparsers(dest="what", required=True, metavar="SET")
    lib = tsub.add_parser("library", help="the library's ideal solids (X, T, ...), volume-matched to the clay: "
                                          "deterministic, in seconds")
    lib.add_argument("--out", default=LIBRARY, help="the .npz file to write (default: the shipped %(default)s)")
    lib.set_defaults(func=cmd_library)
    r = tsub.add_parser("reachable", help="targets made by the simulator from the start cylinder (minutes per "
                                          "shape; resumable)")
    r.add_argument("--shapes", nargs="+", default=list(NAMES),
                   help="library shapes to make reachable versions of (default: all)")
    r.add_argument("--grasps", type=int_in(1, 16), default=8, help="at most this many grasps per target "
                                                                   "(1..16, default %(default)s)")
    r.add_argument("--shortlist", type=int_in(1, 63), default=6,
                   help="model-ranked candidates simulated per step (default %(default)s)")
    r.add_argument("--explore", type=int_in(0, 62), default=2,
                   help="random further candidates simulated per step (default %(default)s)")
    r.add_argument("--fidelity", default="fast", choices=sorted(FIDELITIES),
                   help="clay fidelity (default %(default)s: as the evaluations run)")
    r.add_argument("--floor-rounds", type=int_in(1, 20), default=3,
                   help="capture rounds for the observation floor (default %(default)s)")
    r.add_argument("--seed", type=int_in(0, 2 ** 32 - 1), default=0,
                   help="search seed (each shape's random candidates come from it; default %(default)s)")
    r.add_argument("--out", default=REACHABLE, help="the .npz file to write or resume (default: the shipped "
                                                     "%(default)s)")
    r.set_defaults(func=cmd_reachable)


def out_problem(path: str) -> str | None:
    """Why a target set could not be written to `path`, or None (asked before any work)."""
    folder = os.path.dirname(os.path.abspath(path))
    if os.path.isdir(path):
        return f"{path} is a folder; give a .npz file in it"
    if not os.path.isdir(folder):
        return f"{folder}: no such folder"
    if not os.access(folder, os.W_OK):
        return f"{folder}: not writable"
    return None


def cmd_library(args) -> int:
    from services.planner.targets import NAMES, build_library
    problem = out_problem(args.out)
    if problem:
        raise SystemExit(f"targets library: --out {problem}")
    build_library(args.out)
    print(f"targets library: {', '.join(NAMES)} -> {args.out}", flush=True)
    return 0


def search_sequence(sim, ideal: np.ndarray, score, rng: np.random.Generator, grasps: int, shortlist: int,
                    explore: int, log=print) -> dict:
    """Greedy search on `sim` (a ClaySim, reset here) toward `ideal` (N, 3). score(state, target, actions)
    -> predicted CD per action. Returns {"actions" (K, 5), "cd_ideal" (K + 1,), "cloud" (2048, 3)}."""
    from sculptbot.interfaces.chamfer import chamfer_scaled
    from services.planner.samplers import geometric, random_shooting
    sim.reset()
    state = sim.surface_points(2048, seed=0)
    cds, actions = [chamfer_scaled(state, ideal)], []
    for step in range(grasps):
        cands = np.concatenate([geometric(state, ideal, rng, 35), random_shooting(rng, 2500)])
        ranked = np.argsort(score(state, ideal, cands), kind="stable")
        pick = np.concatenate([ranked[:shortlist], rng.choice(ranked[shortlist:], explore, replace=False)])
        outcomes = sim.try_actions(cands[pick])
        cd = np.array([chamfer_scaled(o, ideal) if np.isfinite(o).all() else np.inf for o in outcomes])
        best = int(np.argmin(cd))
        if not cd[best] < cds[-1]:
            log(f"  step {step}: no simulated candidate lowers the CD ({cd[best]:.4f} >= {cds[-1]:.4f}); done")
            break
        sim.grasp(cands[pick[best]])
        state = sim.surface_points(2048, seed=0)
        actions.append(cands[pick[best]])
        cds.append(chamfer_scaled(state, ideal))
        log(f"  step {step}: grasp {np.round(cands[pick[best]], 4).tolist()} -> CD to the shape {cds[-1]:.4f}")
    return {"actions": np.asarray(actions, np.float64).reshape(-1, 5), "cd_ideal": np.asarray(cds),
            "cloud": state.astype(np.float32)}


def observation_floor(cell, actions: np.ndarray, target: np.ndarray, rounds: int) -> np.ndarray:
    """CDs of `rounds` fused observations of the clay `actions` leave to `target` (the cell is reset)."""
    from sculptbot.interfaces.chamfer import chamfer_scaled
    cell.reset()
    for a in actions:
        cell.grasp(a)
    return np.array([chamfer_scaled(cell.observe()[0].points, target) for _ in range(rounds)])


def run_settings(args, model: str) -> dict:
    """The settings a shape made by this run records (SETTINGS, and the model's file)."""
    return {"grasps": args.grasps, "shortlist": args.shortlist, "explore": args.explore, "seed": args.seed,
            "fidelity": args.fidelity, "floor_rounds": args.floor_rounds, "model": os.path.relpath(model, ROOT),
            "model_sha256": file_sha256(model)}


def check_resume(out: str, done: dict, settings: dict) -> list[str]:
    """The shapes in `out` were made with `settings`, or the command ends naming each setting that differs
    (a setting a shape does not record is unknown, and accepted). Returns the shapes that record only part."""
    differ, partial = {}, []
    for shape, stored in done.items():
        recorded = stored.get("settings") or {"fidelity": stored["fidelity"]}
        for key in SETTINGS:
            if key in recorded and recorded[key] != settings[key]:
                differ.setdefault(key, {}).setdefault(recorded[key], []).append(shape)
        if any(key not in recorded for key in SETTINGS):
            partial.append(shape)
    if differ:
        flag = {"model_sha256": "the model (its sha256)", "floor_rounds": "--floor-rounds"}
        said = "; ".join(f"{flag.get(k, '--' + k)} " + ", ".join(f"{str(v)[:12] if k == 'model_sha256' else v} "
                                                             f"({', '.join(shapes)})" for v, shapes in vals.items())
                         + f", not {str(settings[k])[:12] if k == 'model_sha256' else settings[k]}"
                         for k, vals in differ.items())
        raise SystemExit(f"targets reachable: {out} holds shapes made with other settings: {said}: give the "
                         "settings of its shapes to add to it, or another --out")
    return partial


def cmd_reachable(args) -> int:
    from sculptbot.runtime.output_lock import OutputBusy, OutputLock
    from services.planner.targets import NAMES
    problem = out_problem(args.out)
    if problem:
        raise SystemExit(f"targets reachable: --out {problem}")
    if args.shortlist + args.explore > 64:   # one world/score query simulates at most 64
        raise SystemExit(f"targets reachable: --shortlist + --explore must be at most 64, got "
                         f"{args.shortlist + args.explore}")
    unknown = [s for s in args.shapes if s not in NAMES]
    if unknown:
        raise SystemExit(f"targets reachable: --shapes {unknown}: not library shapes ({', '.join(NAMES)})")
    if os.path.exists(args.out):
        read_out(args.out)   # not such a file: said before a lock file is made beside it
    try:
        with OutputLock(args.out, "targets reachable"):   # one job per file: the check and the writes under it
            from sculptbot.runtime.files import remove_leftovers
            remove_leftovers(args.out)   # a killed run's half-written file (atomic_write's `.NAME.<hex>.tmp`)
            return _reachable(args)
    except OutputBusy as exc:
        raise SystemExit(f"targets reachable: --out {exc}") from None


def read_out(path: str) -> dict:
    """The shapes of the target set at `path`; one that is damaged or not a target set is refused in one line
    naming it as --out of `targets reachable` (a usage error, with the usage above it)."""
    from services.planner.targets import load_reachable_file
    try:
        return load_reachable_file(path)
    except ValueError as exc:
        raise SystemExit(f"targets reachable: --out {exc}") from None


def _reachable(args) -> int:
    from sculptbot.apps.commands.eval_sculpt_setup import WEIGHTS
    from sculptbot.apps.local_cell import LocalCell
    from sculptbot.interfaces import ScoreRequest
    from sculptbot.runtime.service import Harness
    from services.model.service import ModelService
    from services.planner.targets import make_target, save_reachable_file
    from services.world.clay import ClaySim
    done = read_out(args.out) if os.path.exists(args.out) else {}
    weights = WEIGHTS["random-data"]   # the model service's default (dynamics_approx.pt), given by name
    settings = run_settings(args, weights)
    partial = check_resume(args.out, done, settings)
    todo = [s for s in args.shapes if s not in done]
    print(f"targets reachable: {len(done)} in {args.out}; to make: {', '.join(todo) or 'none'}", flush=True)
    if partial and todo:
        print(f"targets reachable: {', '.join(partial)} in {args.out} record only some settings (made before "
              f"they were stored); the rest unknown, taken as this run's", flush=True)
    if not todo:
        return 0
    model = Harness(ModelService(ModelService.Config(weights=weights)))

    def score(state, target, actions):
        reply = model.query("score", ScoreRequest(state=np.asarray(state, np.float32),
                                                  target=np.asarray(target, np.float32), actions=actions, points=512))
        if not hasattr(reply, "cd"):
            raise RuntimeError(f"model/score: {reply.error}")
        return np.asarray(reply.cd)

    sim = ClaySim(fidelity=args.fidelity)
    with LocalCell(weights={}, fidelity=args.fidelity) as cell:
        for shape in todo:
            t0 = time.monotonic()
            print(f"targets reachable: {shape}", flush=True)
            rng = np.random.default_rng([args.seed, sum(map(ord, shape))])
            found = search_sequence(sim, make_target(shape), score, rng, args.grasps, args.shortlist, args.explore)
            floor = observation_floor(cell, found["actions"], found["cloud"], args.floor_rounds)
            done[shape] = {**found, "floor_cd": floor, "fidelity": args.fidelity, "settings": settings}
            save_reachable_file(args.out, done)
            print(f"targets reachable: {shape}: {len(found['actions'])} grasps, CD to the library shape "
                  f"{found['cd_ideal'][0]:.4f} -> {found['cd_ideal'][-1]:.4f}, observation floor "
                  f"{floor.mean():.5f} ({time.monotonic() - t0:.0f} s)", flush=True)
    model.service.stop(model.runner.ctx)
    return 0
