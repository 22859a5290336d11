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
skipped.
"""
from __future__ import annotations

import os
import time

import numpy as np

from sculptbot.apps.arg_types import int_in
from services.world.clay import FIDELITIES


def register(sub) -> None:
    from services.planner.targets import NAMES, REACHABLE
    p = sub.add_parser("targets", help="build the target sets")
    tsub = p.add_subparsers(dest="what", required=True, metavar="SET")
    r = tsub.add_parser("reachable", help="targets made by the simulator from the start cylinder")
    r.add_argument("--shapes", nargs="+", default=list(NAMES), help="library shapes to make reachable versions of")
    r.add_argument("--grasps", type=int, default=8, help="at most this many grasps per target")
    r.add_argument("--shortlist", type=int_in(1, 63), default=6, help="model-ranked candidates simulated per step")
    r.add_argument("--explore", type=int_in(0, 62), default=2, help="random further candidates simulated per step")
    r.add_argument("--fidelity", default="fast", choices=sorted(FIDELITIES),
                   help="clay fidelity (fast: as the evaluations run)")
    r.add_argument("--floor-rounds", type=int_in(1, 20), default=3, help="capture rounds for the observation floor")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--out", default=REACHABLE)
    r.set_defaults(func=cmd_reachable)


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


def cmd_reachable(args) -> int:
    from sculptbot.apps.local_cell import LocalCell
    from sculptbot.interfaces import ScoreRequest
    from sculptbot.runtime.service import Harness
    from services.model.service import ModelService
    from services.planner.targets import NAMES, load_reachable_file, make_target, save_reachable_file
    from services.world.clay import ClaySim
    if not 1 <= args.grasps <= 16:
        raise SystemExit(f"targets reachable: --grasps must be in 1..16, got {args.grasps}")
    if args.shortlist + args.explore > 64:   # one world/score query simulates at most 64
        raise SystemExit(f"targets reachable: --shortlist + --explore must be at most 64, got "
                         f"{args.shortlist + args.explore}")
    unknown = [s for s in args.shapes if s not in NAMES]
    if unknown:
        raise SystemExit(f"targets reachable: --shapes {unknown}: not library shapes ({', '.join(NAMES)})")
    done = load_reachable_file(args.out) if os.path.exists(args.out) else {}
    todo = [s for s in args.shapes if s not in done]
    print(f"targets reachable: {len(done)} in {args.out}; to make: {', '.join(todo) or 'none'}", flush=True)
    if not todo:
        return 0
    model = Harness(ModelService(ModelService.Config()))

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
            done[shape] = {**found, "floor_cd": floor, "fidelity": args.fidelity}
            save_reachable_file(args.out, done)
            print(f"targets reachable: {shape}: {len(found['actions'])} grasps, CD to the library shape "
                  f"{found['cd_ideal'][0]:.4f} -> {found['cd_ideal'][-1]:.4f}, observation floor "
                  f"{floor.mean():.5f} ({time.monotonic() - t0:.0f} s)", flush=True)
    model.service.stop(model.runner.ctx)
    return 0
