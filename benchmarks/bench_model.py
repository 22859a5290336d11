"""Model service benchmark: scoring 35 (geometric sampler) and 2500 (random shooting) actions.

    python -m benchmarks.bench_model [--threads 1] [--weights PATH]

Prints a Markdown section. The service's `model/score` handler is timed through the test Harness (codec
included), one thread, best of a few repeats (the machine is shared). Baseline measured in the same run: the
straightforward pipeline (the reference approximator, every decoded point, geometry.chamfer_l2 against the
full target); at 2500 it (and the service at 2048 points) is timed on 250 actions and scaled by 10 (labelled). A per-stage breakdown at 2500
shows where the time goes, with the all-pairs CD of an untiled block (the previous cd_to_target) as the CD's
own baseline, one step each of the `cem` and `cem-rim` planners through the planner service, and a cem-rim step
on each model the best planner was measured with (PLANNING_MODELS), on one thread and on launch/sim.yaml's two,
against the default's. Targets (issue 11): <= 0.3 s
for 35; for 2500, <= 1.0 s at the 512-point CD and <= 5 s at 2048 points; a cem (or cem-rim) step <= 3 s.
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
import torch

from benchmarks import best_time

TARGETS = {35: 0.3, 2500: 1.0}
TARGET_2048 = 5.0
TARGET_CEM = 3.0


def untiled_cd(clouds: torch.Tensor, target: torch.Tensor, chunk: int = 2) -> torch.Tensor:
    """The previous cd_to_target: the whole (chunk, N, M) block per GEMM, then both min reductions."""
    ones = torch.ones(len(target), 1, dtype=target.dtype)
    tt = torch.cat([-2 * target, ones, (target * target).sum(-1, keepdim=True)], 1).t().contiguous()
    out = []
    for i in range(0, len(clouds), chunk):
        a = clouds[i:i + chunk]
        b, n, _ = a.shape
        aa = torch.cat([a, (a * a).sum(-1, keepdim=True), torch.ones(b, n, 1, dtype=a.dtype)], -1)
        d = (aa.reshape(-1, 5) @ tt).view(b, n, -1)
        out.append(d.amin(2).clamp_min(0).mean(1) + d.amin(1).clamp_min(0).mean(1))
    return torch.cat(out)


def _clouds():
    """A state and a target: the dataset's first transition if there is one, else the start cylinder."""
    from services.model import dataset as ds
    path = Path("data/random.npz")
    if path.exists():
        d = ds.load(path)
        return d.states[0], d.next_states[0], f"{path} transition 0"
    from services.model.approximator import ApproximatorConfig, push_by_fingers
    rng = np.random.default_rng(0)
    th, z = rng.uniform(0, 2 * np.pi, 2048), rng.uniform(0.2275, 0.2525, 2048)
    s = np.stack([0.6 + 0.03 * np.cos(th), 0.03 * np.sin(th), z], 1).astype(np.float32)
    t = push_by_fingers(torch.from_numpy(s), torch.tensor([[0.6, 0.0, 0.23, 0.0, 0.03]]), ApproximatorConfig())[0]
    return s, t[0].numpy(), "synthetic cylinder side, squeezed by pushing alone"


@torch.no_grad()
def reference_score(model, state: torch.Tensor, target: torch.Tensor, actions: torch.Tensor, chunk: int = 50):
    from services.model.approximator import approximate_next_centroids
    from services.model.dynamics import to_scaled
    from services.model.geometry import chamfer_l2
    code = model.encode_state(state)
    next_u = (approximate_next_centroids(code["centroids"][0], actions) - code["c"]) / code["r"]
    out = []
    for i in range(0, len(actions), chunk):
        feats, cen = model.features(code, next_u[i:i + chunk], actions[i:i + chunk].float(), one_to_one=True)
        cloud = (model.decode(feats)[1] + cen.unsqueeze(2)).flatten(1, 2) * code["r"] + code["c"]
        tgt = to_scaled(target).unsqueeze(0).expand(len(cloud), -1, -1)
        out.append(chamfer_l2(to_scaled(cloud), tgt, reduce=False))
    return torch.cat(out)


@torch.no_grad()
def breakdown(model, state, target, actions) -> dict[str, float]:
    from services.model.approximator import approximate_next_centroids
    from services.model.dynamics import cd_to_target, fast_next_centroids, to_scaled
    code = model.encode_state(state)
    cen = code["centroids"][0]
    t = {"encode state": best_time(lambda: model.encode_state(state), 3),
         "approximator (fast)": best_time(lambda: fast_next_centroids(cen, actions), 2),
         "approximator (reference)": best_time(lambda: approximate_next_centroids(cen, actions), 1)}
    next_u = model.approximator_centres(code, actions)
    feats = []

    def pred():
        feats.clear()
        feats.extend(model.features(code, next_u[i:i + 250], actions[i:i + 250].float(), True)
                     for i in range(0, len(actions), 250))
    t["predictor"] = best_time(pred, 2)
    fine = []

    def dec():
        fine.clear()
        fine.extend((model.decode_fine(f, 4) + c.unsqueeze(2)).flatten(1, 2) for f, c in feats)
    t["decoder (512 points)"] = best_time(dec, 2)
    t["decoder (2048 points)"] = best_time(lambda: [model.decode_fine(f, 1) for f, _ in feats], 1)
    tgt = to_scaled(target[:512])
    t["CD 512 x 512"] = best_time(lambda: [cd_to_target(to_scaled(p * code["r"] + code["c"]), tgt) for p in fine], 2)
    t["CD 512 x 512, untiled (baseline)"] = best_time(
        lambda: [untiled_cd(to_scaled(p * code["r"] + code["c"]), tgt) for p in fine], 2)
    full = [to_scaled((model.decode_fine(f, 1) + c.unsqueeze(2)).flatten(1, 2) * code["r"] + code["c"])
            for f, c in feats[:1]]                                   # 250 clouds of 2048 points, scaled by 10
    tgt = to_scaled(target)
    t["CD 2048 x 2048 (250 timed, x10)"] = 10 * best_time(lambda: [cd_to_target(p, tgt) for p in full], 1)
    t["CD 2048 x 2048, untiled (baseline; 250 timed, x10)"] = 10 * best_time(
        lambda: [untiled_cd(p, tgt) for p in full], 1)
    return t


def planning_step(svc, state, target, planner: str = "cem") -> tuple[float, int]:
    """Seconds of one planning step of `planner` (planner service and model service through harnesses)."""
    from sculptbot.interfaces import PlanRequest
    from sculptbot.runtime.service import Harness
    from services.planner.service import PlannerService
    model = Harness(svc)
    service = Harness(PlannerService(PlannerService.Config(planner=planner)),
                      {"model/score": lambda r: model.query("score", r),
                       "model/predict": lambda r: model.query("predict", r)})
    req = PlanRequest(state=np.asarray(state, np.float32), target=np.asarray(target, np.float32))
    reply = service.query("plan", req)
    return best_time(lambda: service.query("plan", req), 2), int(reply.candidates)


def main(argv: list[str] | None = None) -> None:
    from sculptbot.interfaces import ScoreReply, ScoreRequest
    from sculptbot.runtime.service import Harness
    from services.model import dataset as ds
    from services.model.dynamics import DEFAULT_WEIGHTS
    from services.model.service import ModelService

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--weights", default=str(DEFAULT_WEIGHTS))
    args = p.parse_args(argv)
    load0 = os.getloadavg()[0]
    torch.set_num_threads(args.threads)
    svc = ModelService(ModelService.Config(weights=args.weights, threads=args.threads))
    h = Harness(svc)
    state, target, source = _clouds()
    rng = np.random.default_rng(0)
    rows, results, results_full = [], {}, {}
    for n in (35, 2500):
        acts = ds.random_actions(rng, n)
        req = ScoreRequest(state=state, target=target, actions=acts, points=512)
        assert isinstance(h.query("score", req), ScoreReply)
        ours = best_time(lambda: h.query("score", req), 5 if n == 35 else 2)
        sample = min(n, 250)
        full = ScoreRequest(state=state, target=target, actions=acts[:sample], points=2048)
        ours_full = best_time(lambda: h.query("score", full), 3 if n == 35 else 1) * n / sample
        ta = torch.from_numpy(acts[:sample])
        st, tg = torch.from_numpy(state), torch.from_numpy(target)
        ref = best_time(lambda: reference_score(svc.model, st, tg, ta), 3 if n == 35 else 1) * n / sample
        results[n], results_full[n] = ours, ours_full
        note = f" ({sample} timed, x{n // sample})" if sample < n else ""
        ok = "meets" if ours <= TARGETS[n] else "MISSES"
        goal = f"{TARGETS[n]} s: {ok}" if n < 2500 else "on 2 cores: the table below"
        rows.append(f"| {n} | {ours:.3f} s | {ours_full:.3f} s{note} | {ref:.3f} s{note} | x{ref / ours:.1f} | {goal} |")
    # The targets are for the 2 cores of the reference machine: the same 2500-action queries on both of them
    # (the other services wait on this reply while it is computed). The service's own way: `threads` workers
    # each scoring whole chunks; baseline in the same run: one worker on that many torch intra-op threads.
    cores = min(2, os.cpu_count() or 1)
    req = ScoreRequest(state=state, target=target, actions=acts, points=512)   # the loop's last: 2500
    req_full = ScoreRequest(state=state, target=target, actions=acts, points=2048)
    workers = Harness(ModelService(ModelService.Config(weights=args.weights, threads=cores)))
    on_cores = best_time(lambda: workers.query("score", req), 2)
    full_on_cores = best_time(lambda: workers.query("score", req_full), 1)
    torch.set_num_threads(cores)
    intra_op = best_time(lambda: h.query("score", req), 2)
    torch.set_num_threads(args.threads)
    parts = breakdown(svc.model, torch.from_numpy(state), torch.from_numpy(target),
                      torch.from_numpy(ds.random_actions(rng, 2500)))
    out = ["## Model service (latent dynamics, `model/score`)", "",
           f"torch {torch.__version__}, {args.threads} thread(s); weights `{os.path.relpath(args.weights)}`; state and target: {source}. "
           "Best of repeats, through the service handler and the codec. CD: pytorch3d Chamfer, scaled frame. "
           f"Load average (1 min) {load0:.1f} before, {os.getloadavg()[0]:.1f} after, {os.cpu_count()} CPUs.", "",
           "| actions | score, 512-point CD (default) | score, 2048-point CD | baseline: reference approximator, "
           "2048 points, chamfer_l2 | speed-up | target |", "|---|---|---|---|---|---|", *rows, "",
           f"2500 actions on {cores} cores, the service with `threads: {cores}` ({cores} workers scoring whole chunks):",
           "", "| CD | on 1 thread | one worker, {0} intra-op threads (baseline) | {0} workers | target |".format(cores),
           "|---|---|---|---|---|",
           f"| 512 points | {results[2500]:.3f} s | {intra_op:.3f} s | {on_cores:.3f} s (x{intra_op / on_cores:.2f} the "
           f"baseline) | {TARGETS[2500]} s: {'meets' if on_cores <= TARGETS[2500] else 'MISSES'} |",
           f"| 2048 points | {results_full[2500]:.3f} s (250 timed, x10) | | {full_on_cores:.3f} s | {TARGET_2048} s: "
           f"{'meets' if full_on_cores <= TARGET_2048 else 'MISSES'} |", "",
           "Stages at 2500 actions (one encoded state):", "", "| stage | s |", "|---|---|",
           *[f"| {k} | {v:.3f} |" for k, v in parts.items()], ""]
    for name in ("cem", "cem-rim"):   # cem-rim: cem, then its 48 best scored again from 3 turned views
        seconds, scored = planning_step(svc, state, target, name)
        out += [f"One `{name}` planning step ({scored} candidates scored, planner + model services in harnesses): "
                f"{seconds:.2f} s; target {TARGET_CEM} s: {'meets' if seconds <= TARGET_CEM else 'MISSES'}.", ""]
    out += planning_models_section(args.weights, args.threads, state, target)
    out += gpu_section(args, state, target, results)
    print("\n".join(out))


# The models the best planner was measured with (reports/sculpt/NOTES.md, "A sharper model"); launch/sim.yaml
# names the second. Wider predictors plan better and cost more per candidate.
PLANNING_MODELS = ("dynamics_rim_w96.pt", "dynamics_rim_w128.pt")


def planning_models_section(default: str, threads: int, state: np.ndarray, target: np.ndarray) -> list[str]:
    """One cem-rim step on each of PLANNING_MODELS, the model service with `threads`, and again with
    `threads: 2`, launch/sim.yaml's setting (while the planner searches, the world and the cameras wait for
    its reply, so the model may take both cores); baseline in the same run: `default` with `threads`,
    measured first and again last, the ratio against their mean, so that a change of the machine's load
    shows."""
    from services.model.service import ModelService

    def step(name, n):
        svc = ModelService(ModelService.Config(weights=name, threads=n))
        seconds = planning_step(svc, state, target, "cem-rim")[0]
        svc.stop(None)
        return seconds, sum(p.numel() for p in svc.model.predictor.parameters())
    first = step(default, threads)
    rows = [(name, *step(name, threads), step(name, 2)[0]) for name in PLANNING_MODELS]
    last = step(default, threads)
    base = (first[0] + last[0]) / 2

    def cell(t):
        return f"{t:.2f} s | x{t / base:.2f}"
    return [f"One `cem-rim` step per model (baseline: `{os.path.basename(default)}`, {first[1] / 1e3:.0f} k predictor "
            f"parameters, the service with `threads: {threads}`, {first[0]:.2f} s before and {last[0]:.2f} s after):", "",
            f"| model | predictor parameters | `threads: {threads}` | against the baseline | `threads: 2` "
            "(launch/sim.yaml) | against the baseline | target, at `threads: 2` |", "|---|---|---|---|---|---|---|",
            *[f"| `{os.path.basename(name)}` | {n / 1e3:.0f} k | {cell(t1)} | {cell(t2)} | {TARGET_CEM} s: "
              f"{'meets' if t2 <= TARGET_CEM else 'MISSES'} |" for name, t1, n, t2 in rows], ""]


def gpu_section(args, state: np.ndarray, target: np.ndarray, cpu_seconds: dict[int, float]) -> list[str]:
    """The same score queries with the service on CUDA (`device: cuda`), against the CPU timings above, only
    where torch sees a GPU."""
    from sculptbot.interfaces import ScoreRequest
    from sculptbot.runtime.service import Harness
    from services.model import dataset as ds
    from services.model.service import ModelService

    if not torch.cuda.is_available():
        return [f"GPU: none here (torch {torch.__version__}: torch.cuda.is_available() is False), so no GPU "
                "section; on a machine with one, this section times the service with `device: cuda`.", ""]
    h = Harness(ModelService(ModelService.Config(weights=args.weights, threads=args.threads, device="cuda")))
    rng = np.random.default_rng(0)
    rows = []
    for n in (35, 2500):
        req = ScoreRequest(state=state, target=target, actions=ds.random_actions(rng, n), points=512)
        h.query("score", req)                                  # warm-up: CUDA context, kernels
        seconds = best_time(lambda: h.query("score", req), 5)  # each reply copies back, so it is synchronised
        rows.append(f"| {n} | {cpu_seconds[n]:.3f} s | {seconds:.3f} s | x{cpu_seconds[n] / seconds:.1f} |")
    return [f"### On the GPU ({torch.cuda.get_device_name(0)})", "",
            "| actions | score on CPU (above) | score on CUDA | speed-up |", "|---|---|---|---|", *rows, ""]


if __name__ == "__main__":
    main()
