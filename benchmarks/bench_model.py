"""Model service benchmark: scoring 35 (geometric sampler) and 2500 (random shooting) actions.

    python -m benchmarks.bench_model [--threads 1] [--weights PATH]

Prints a Markdown section. The service's `model/score` handler is timed through the test Harness (codec
included), one thread, best of a few repeats (the machine is shared). Baseline measured in the same run: the
straightforward pipeline (the reference approximator, every decoded point, geometry.chamfer_l2 against the
full target); at 2500 it (and the service at 2048 points) is timed on 250 actions and scaled by 10 (labelled). A per-stage breakdown at 2500
shows where the time goes. Targets: <= 0.3 s for 35, <= 5 s for 2500.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from benchmarks import best_time

TARGETS = {35: 0.3, 2500: 5.0}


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
    return t


def main(argv: list[str] | None = None) -> None:
    from sculptbot.schemas import ScoreReply, ScoreRequest
    from sculptbot.service import Harness
    from services.model import dataset as ds
    from services.model.dynamics import DEFAULT_WEIGHTS
    from services.model.service import ModelService

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--weights", default=str(DEFAULT_WEIGHTS))
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    svc = ModelService(ModelService.Config(weights=args.weights, threads=args.threads))
    h = Harness(svc)
    state, target, source = _clouds()
    rng = np.random.default_rng(0)
    rows, results = [], {}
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
        results[n] = ours
        note = f" ({sample} timed, x{n // sample})" if sample < n else ""
        ok = "meets" if ours <= TARGETS[n] else "MISSES"
        rows.append(f"| {n} | {ours:.3f} s | {ours_full:.3f} s{note} | {ref:.3f} s{note} | x{ref / ours:.1f} | "
                    f"{TARGETS[n]} s: {ok} |")
    parts = breakdown(svc.model, torch.from_numpy(state), torch.from_numpy(target),
                      torch.from_numpy(ds.random_actions(rng, 2500)))
    out = ["## Model service (latent dynamics, `model/score`)", "",
           f"torch {torch.__version__}, {args.threads} thread(s); weights `{args.weights}`; state and target: {source}. "
           "Best of repeats, through the service handler and the codec. CD: pytorch3d Chamfer, scaled frame.", "",
           "| actions | score, 512-point CD (default) | score, 2048-point CD | baseline: reference approximator, "
           "2048 points, chamfer_l2 | speed-up | target |", "|---|---|---|---|---|---|", *rows, "",
           "Stages at 2500 actions (one encoded state):", "", "| stage | s |", "|---|---|",
           *[f"| {k} | {v:.3f} |" for k, v in parts.items()], ""]
    print("\n".join(out))


if __name__ == "__main__":
    main()
