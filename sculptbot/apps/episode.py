"""One sculpting episode: observe, plan, grasp until the planner says stop or the grasp budget is spent.

Shared by `sculptbot sculpt` (over the bus, sculptbot.apps.cell.Cell) and the experiments (`sculptbot eval
sculpt`, in one process, sculptbot.apps.local_cell.LocalCell): a cell is anything with
observe() -> (PointCloud, frames), plan(state, target, step, seed, then) -> PlanReply and grasp(action) ->
GraspResult. Each step logs the chosen action, the CD the planner's scorer predicted for it and the CD
observed before and after (sculptbot/interfaces/chamfer.py). `then` is what the last plan expected to do
next (PlanReply.then), passed on once its grasp is made.
"""
from __future__ import annotations

import time
import uuid

import numpy as np

from sculptbot.interfaces.chamfer import chamfer_scaled
from sculptbot.apps.arg_types import nonnegative_int
from sculptbot.interfaces.planner import MAX_STEPS
from services.model.service import SCORE_POINTS   # the CD resolutions the model scores at (PlanRequest.points)
from services.planner.planners import NOISE_GAIN_ABS, NOISE_GAIN_REL


def add_episode_args(parser) -> None:
    """The episode options `sculpt` and `eval sculpt` share: --patience, --keep-going and --points."""
    parser.add_argument("--patience", type=nonnegative_int, default=0, metavar="N",
                        help="also end an episode once N grasps in a row have not lowered the observed CD below its "
                             "best by more than the observation noise, whatever the model predicts (0: off, the "
                             "paper's loop)")
    parser.add_argument("--keep-going", action="store_true",
                        help="make the planner's best grasp even where it predicts no gain: the observation, not the "
                             "model, ends the episode (needs --patience N; the grasp budget still holds)")
    parser.add_argument("--points", type=int, choices=sorted(SCORE_POINTS), default=512,
                        help="the CD resolution the planners ask of the model (finer: slower; the reported CDs are "
                             "on every observed point either way)")


def check_episode_args(args, command: str) -> None:
    """SystemExit naming the flag where add_episode_args' options do not go together."""
    if args.keep_going and not args.patience:
        raise SystemExit(f"{command}: --keep-going needs --patience N (N >= 1): without it nothing but the grasp "
                         f"budget would end the episode")


def stop_hint(stop: str, keep_going: bool) -> str | None:
    """What a user can do about an episode's stop, or None: where the model, not the observation, ended it,
    the observation can be asked instead (on targets no planner was tuned on this went on lower in five of
    six: reports/unseen/NOTES.md)."""
    if stop == "no_improvement" and not keep_going:
        return ("the model predicted no grasp would beat the clay as it is by more than the observation noise; "
                "--keep-going --patience 2 makes its best grasps anyway and lets the observed CD end the episode")
    return None


def run_episode(cell, target: np.ndarray, max_grasps: int = 16, seed: int = 0, log=print, on_grasp=None,
                keep_going: bool = False, max_failures: int = 6, patience: int = 0) -> dict:
    """Returns {"steps": [...], "start": (N, 3), "result": (N, 3), "grasps", "initial_cd", "final_cd",
    "stop", "seconds"}. The caller resets the clay first if it wants the start cylinder.
    on_grasp(step, cloud_before, result, cloud_after), if given, sees every executed grasp (datasets).
    keep_going: execute the planner's best candidate even when it says no candidate improves (a
    demonstrator that keeps working for the whole budget), unless its prediction is not finite (a grasp
    the simulation could not compute); the grasp budget, or patience, still ends the episode.
    A grasp that did not complete (GraspResult.status) is re-planned from a new observation, at most
    max_failures times per episode; each grasp is named (grasp_id) so that a repeat never runs twice.
    patience > 0: also stop ("no_observed_progress") once that many grasps in a row have not brought the observed
    CD below its best so far by more than the observation noise (the planners' own margin,
    services/planner/planners.py): whatever the model predicts, the clay has stopped getting closer.
    An exception out of the episode (Ctrl-C, a signal, a failure) carries what was done before it as
    `exc.episode_so_far`: this dict, its "stop" "interrupted (KeyboardInterrupt)" and the like, for a
    failure its "error": the exception's text, and where a grasp had been sent and not answered its
    "grasp_under_way": that action (the clay may have been squeezed by it since its last observation)."""
    if not 1 <= max_grasps <= MAX_STEPS or patience < 0:
        raise ValueError(f"an episode needs max_grasps in 1..{MAX_STEPS} and patience >= 0, got {max_grasps} and "
                         f"{patience}")
    target = np.asarray(target, np.float32)
    cloud, _ = cell.observe()
    start = np.asarray(cloud.points)
    start_cd = chamfer_scaled(start, target)   # the start's, even when a grasp that failed changed the clay
    steps: list[dict] = []
    t0 = time.monotonic()
    episode_id = uuid.uuid4().hex[:8]
    failures: list[str] = []
    best, since_best = None, 0   # the lowest observed CD so far, and grasps since it last fell by more than noise
    step = -1
    then = None   # what the last plan expected to do next (PlanReply.then), once its grasp is made
    under_way = None   # the action of a grasp sent and not yet answered
    planned_with = None   # (planner, options) of the last plan: a change is said in the log
    try:
        while step < max_grasps:
            step += 1
            observed = chamfer_scaled(cloud.points, target)
            if step == max_grasps:  # the grasp budget: observe the result, plan nothing more
                steps.append({"step": step, "observed_cd": observed, "planner": "", "candidates": 0, "action": None,
                              "predicted_cd": None, "executed": None, "observed_cd_after": None, "stop": "max_grasps"})
                log(f"step {step}: observed CD {observed:.4f}; {max_grasps} grasps done")
                break
            if best is None:
                best = observed
            if patience and since_best >= patience:
                steps.append({"step": step, "observed_cd": observed, "planner": "", "candidates": 0, "action": None,
                              "predicted_cd": None, "executed": None, "observed_cd_after": None,
                              "stop": "no_observed_progress"})
                log(f"step {step}: observed CD {observed:.4f}; the last {since_best} grasps did not lower it below "
                    f"{best:.4f} by more than the observation noise: stopping")
                break
            plan = cell.plan(np.asarray(cloud.points, np.float32), target, step, seed, then=then)
            used = (plan.planner, dict(plan.options or {}))
            if used != planned_with:   # the first plan, or `planner use` from another terminal mid-episode
                log(f"step {step}: planning with {plan.planner}"
                    + (f" ({', '.join(f'{k}={v}' for k, v in sorted(used[1].items()))})" if used[1] else "")
                    + ("" if planned_with is None else f", until now {planned_with[0]}"))
                planned_with = used
            entry = {"step": step, "observed_cd": observed, "planner": plan.planner, "candidates": plan.candidates,
                     "planner_options": used[1],
                     "action": np.asarray(plan.action).tolist(),
                     "predicted_cd": None if np.isnan(plan.predicted_cd) else float(plan.predicted_cd),
                     "baseline_cd": None if np.isnan(plan.baseline_cd) else float(plan.baseline_cd),
                     "sent_then": None if then is None else np.asarray(then).tolist(),
                     "then": None if plan.then is None else np.asarray(plan.then).tolist(),
                     "executed": None, "observed_cd_after": None, "stop": plan.reason if plan.stop else ""}
            steps.append(entry)
            if plan.stop and not (keep_going and plan.reason == "no_improvement" and np.isfinite(plan.predicted_cd)):
                log(f"step {step}: observed CD {observed:.4f}; planner {plan.planner} stops ({plan.reason})")
                break
            under_way = plan.action   # an interruption now may leave the clay squeezed by it, unobserved
            result = cell.grasp(plan.action, grasp_id=f"{episode_id}:{step}:{len(failures)}")
            under_way = None
            if not result.ok:
                # The robot faulted, or the arm or the world restarted under the grasp before it squeezed (or
                # while: GraspResult.status says which). The step is planned again from a fresh observation, with
                # a new grasp id: nothing is sent twice. (A grasp interrupted after its squeeze is ok: it counts.)
                failures.append(f"step {step}: {result.status}: {result.error}")
                log(f"step {step}: the grasp did not complete ({result.status}: {result.error}); observing again "
                    "and re-planning this step")
                if len(failures) > max_failures:
                    raise RuntimeError(f"{len(failures)} grasps did not complete, the last: {failures[-1]}")
                steps.pop()
                cloud, _ = cell.observe()
                step -= 1  # the same step again
                then = None   # planned for a clay the failed grasp may have left otherwise
                continue
            then = plan.then
            entry["executed"] = np.asarray(result.executed).tolist()   # made: counted whatever comes next
            if result.error:   # made, but something failed after the squeeze (arm/grasp's failed_after_squeeze)
                entry["error"] = result.error
                log(f"step {step}: the grasp squeezed the clay, then: {result.error}")
            before = cloud
            cloud, _ = cell.observe()
            entry["observed_cd_after"] = chamfer_scaled(cloud.points, target)
            if on_grasp is not None:
                on_grasp(step, before, result, cloud)
            if best - entry["observed_cd_after"] > max(NOISE_GAIN_REL * best, NOISE_GAIN_ABS):
                best, since_best = entry["observed_cd_after"], 0
            else:
                since_best += 1
            log(f"step {step}: observed CD {observed:.4f} -> grasp {np.round(plan.action, 4).tolist()} "
                f"({plan.planner}, {plan.candidates} candidates), predicted CD {plan.predicted_cd:.4f}, "
                f"observed after {entry['observed_cd_after']:.4f}")
    except BaseException as exc:   # Ctrl-C, a signal, a failure: what was done so far goes with it
        if steps:   # its result and final CD are the clay as last observed, whatever step it stopped in
            exc.episode_so_far = _summary(steps, start, start_cd, cloud, failures, t0,
                                          stop=f"interrupted ({type(exc).__name__})",
                                          final=chamfer_scaled(cloud.points, target))
            if not isinstance(exc, KeyboardInterrupt) and str(exc):   # a failure: why, in the log too
                exc.episode_so_far["error"] = " ".join(str(exc).split())[:500]
            if under_way is not None:
                exc.episode_so_far["grasp_under_way"] = np.asarray(under_way, float).tolist()
        raise
    return _summary(steps, start, start_cd, cloud, failures, t0)


def _summary(steps: list[dict], start, start_cd: float, cloud, failures: list[str], t0: float,
             stop: str | None = None, final: float | None = None) -> dict:
    """run_episode's result from its steps; `stop` and `final` override the last step's reason and CD (an
    interrupted episode's)."""
    grasps = sum(1 for s in steps if s["executed"])
    if final is None:
        final = steps[-1]["observed_cd"] if not steps[-1]["executed"] else steps[-1]["observed_cd_after"]
    return {"steps": steps, "start": start, "result": np.asarray(cloud.points), "grasps": grasps,
            "failed_grasps": failures,
            "initial_cd": start_cd, "final_cd": final, "stop": stop or steps[-1]["stop"],
            "seconds": time.monotonic() - t0}
