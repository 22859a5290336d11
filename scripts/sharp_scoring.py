"""Does the decoder's blur hide the gains where the learned planner stops? At the state where `cem-rim` stopped
on each library target (reports/cem-rim-widths/runs.jsonl, seed 0, its executed grasps replayed on the
in-process simulated cell, fast clay), 150 candidate grasps (outline, width pinches, uniform) are simulated
by the world (the true CD after each) and scored by the planning model three ways:

- whole: the predicted next cloud as decoded (what the model service scores), its gain over the model's own
  rendition of the state;
- sharp: the observed cloud, with only the patches whose centre the grasp moves replaced by decoded points,
  its gain over the same cloud with those patches replaced by the model's own rendition of them;
- warped: every observed point moved as the decoder moves its counterpart (the nearest point of its patch in
  the model's own rendition; the folding decoder draws point j of a patch from the same seed in every
  decoding), its gain over the observed cloud itself.

Printed per target: the Spearman correlation of predicted and true gains, the true gain of each scoring's
best pick and mean true gain of its best five, and how many candidates each predicts to gain more than the
planner's 1 % stop margin; then, per group of candidates, how many truly gain over 1 %, their median true
gain, and the true gain of the decoded scoring's pick among that group alone.

    .venv/bin/python -m scripts.sharp_scoring [WEIGHTS]     # 4 minutes on a quiet 2-core host (simulations cached in out/)
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import torch

from sculptbot.apps.local_cell import LocalCell
from sculptbot.interfaces import ScoreRequest
from sculptbot.interfaces.action import sample_uniform
from services.model.dynamics import load_model, predict_batch, to_scaled
from services.model.geometry import farthest_point_sample, gather_points
from services.planner import samplers
from services.planner.targets import load_target

RUNS, METHOD = "reports/cem-rim-widths/runs.jsonl", "cem-rim/random2k-rim-w128"
TARGETS = ("X", "T", "square", "line", "cylinder", "triangle")
CACHE = Path("out/sharp_scoring.npz")
WEIGHTS = "services/model/weights/dynamics_rim_w128.pt"
GROUPS = {"outline": slice(0, 70), "width pinch": slice(70, 110), "uniform": slice(110, 150)}   # the candidates


def fps(points: np.ndarray, n: int) -> torch.Tensor:
    p = torch.as_tensor(points, dtype=torch.float32).unsqueeze(0)
    return gather_points(p, farthest_point_sample(p, n))[0]


def masked_cd(clouds: torch.Tensor, keep: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """CD-L2 (squared, mean each way, summed) of each cloud (B, N, 3) counting only its points where keep."""
    d = torch.cdist(clouds, target.unsqueeze(0).expand(len(clouds), -1, -1)) ** 2     # B N M
    d = d.masked_fill(~keep.unsqueeze(2), float("inf"))
    to_target = (d.amin(2).nan_to_num(posinf=0.0) * keep).sum(1) / keep.sum(1)
    return to_target + d.amin(1).mean(1)


def scores(model, state: np.ndarray, target: np.ndarray, actions: np.ndarray, eps: float, stride: int = 4):
    """{scoring: gain per action}, each 1 - CD after / its like-for-like no-grasp CD."""
    code = model.encode_state(torch.as_tensor(state, dtype=torch.float32))
    a = torch.as_tensor(actions, dtype=torch.float32)
    tgt = to_scaled(fps(target, 512))
    pred, _ = predict_batch(model, code, a, 125, stride)                        # B, 64 k, 3
    own = (model.decode_fine(code["feat"], stride) + code["u"].unsqueeze(2)) * code["r"].unsqueeze(1) + code["c"].unsqueeze(1)
    own = own.flatten(1, 2)                                                        # 1, 64 k, 3
    k = own.shape[1] // 64
    whole = masked_cd(to_scaled(pred), torch.ones(pred.shape[:2], dtype=torch.bool), tgt)
    whole_base = masked_cd(to_scaled(own), torch.ones(own.shape[:2], dtype=torch.bool), tgt)
    moved = (model.approximator_centres(code, a) - code["u"]).norm(dim=-1) * code["r"][..., 0] > eps   # B, 64
    seen = fps(state, 512)
    owner = torch.cdist(seen, code["centroids"][0]).argmin(1)                    # patch of each observed point
    keep_seen = ~moved[:, owner]                                                   # B, 512
    keep_dec = moved.repeat_interleave(k, 1)                                       # B, 64 k
    keep = torch.cat([keep_seen, keep_dec], 1)
    sharp = masked_cd(to_scaled(torch.cat([seen.expand(len(a), -1, -1), pred], 1)), keep, tgt)
    base = masked_cd(to_scaled(torch.cat([seen.expand(len(a), -1, -1), own.expand(len(a), -1, -1)], 1)), keep, tgt)
    # warped: each observed point displaced as its counterpart in its own patch is by the grasp
    patches, own_patches = pred.view(len(a), 64, k, 3), own.view(64, k, 3)
    j = ((own_patches[owner] - seen[:, None]) ** 2).sum(-1).argmin(1)
    warped = seen + patches[:, owner, j] - own_patches[owner, j]
    every = torch.ones(warped.shape[:2], dtype=torch.bool)
    warp = masked_cd(to_scaled(warped), every, tgt) / masked_cd(to_scaled(seen[None]), every[:1], tgt)
    return {"whole": (1 - whole / whole_base).numpy(), "sharp": (1 - sharp / base).numpy(),
            "warped": (1 - warp).numpy()}


def collect() -> dict:
    runs = [json.loads(line) for line in open(RUNS) if line.strip()]
    out = {}
    with LocalCell(weights={}, fidelity="fast") as cell:
        for name in TARGETS:
            run = next(r for r in runs if r["target"] == name and r["method"] == METHOD and r["seed"] == 0)
            target = load_target(name)
            cell.reset()
            for s in run["steps"]:
                if s.get("executed") is not None:
                    cell.grasp(s["executed"])
            state = cell.observe()[0].points
            rng = np.random.default_rng(0)
            size = {g: rows.stop - rows.start for g, rows in GROUPS.items()}
            actions = np.concatenate([samplers.rim(state, rng, size["outline"]),
                                      samplers.widths(state, target, rng, size["width pinch"]),
                                      sample_uniform(rng, size["uniform"])])
            replies = [cell.world.query("score", ScoreRequest(state=state, target=target, actions=actions[i:i + 50],
                                                              points=2048)) for i in range(0, len(actions), 50)]
            cd = np.concatenate([r.cd for r in replies])
            out[name] = {"state": np.asarray(state), "actions": actions, "true_gain": 1 - cd / replies[0].current_cd}
            print(f"{name}: simulated {len(actions)}, best true gain {out[name]['true_gain'].max():.3f}", flush=True)
    return out


def spearman(a, b) -> float:
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def main(weights: str = WEIGHTS) -> None:
    if CACHE.exists():
        data = {k: v.item() for k, v in np.load(CACHE, allow_pickle=True).items()}
    else:
        data = collect()
        CACHE.parent.mkdir(exist_ok=True)
        np.savez(CACHE, **{k: np.array(v, dtype=object) for k, v in data.items()})
    model = load_model(Path(weights))
    kinds = ("whole", "sharp", "warped")
    names = " / ".join(kinds)
    print(f"| target | best true gain | true > 1 % | spearman {names} | pick's true gain {names} |"
          f" best five's {names} | predicted > 1 % {names} |")
    print("|---" * 7 + "|")
    for name, d in data.items():
        gains, t = scores(model, d["state"], load_target(name), d["actions"], eps=0.0003), d["true_gain"]
        cells = [[spearman(gains[k], t) for k in kinds], [t[gains[k].argmax()] for k in kinds],
                 [t[np.argsort(-gains[k])[:5]].mean() for k in kinds]]
        text = [" / ".join(f"{v:.2f}" if i == 0 else f"{v:+.3f}" for v in c) for i, c in enumerate(cells)]
        print(f"| {name} | {t.max():.3f} | {(t > 0.01).sum()} | {' | '.join(text)} | "
              f"{' / '.join(str((gains[k] > 0.01).sum()) for k in kinds)} |", flush=True)
        for group, rows in GROUPS.items():   # where the real gains are, and whether the model finds them there
            g, tg = gains["whole"][rows], t[rows]
            print(f"|   {group}: true > 1 % {(tg > 0.01).sum()}, median true gain {np.median(tg):+.3f}, "
                  f"decoded scoring's pick among them {tg[g.argmax()]:+.3f} |")


if __name__ == "__main__":
    main(*sys.argv[1:])
