"""Table I of the paper, reproduced (`sculptbot eval dynamics`): next-state prediction error on held-out
trajectories.

Every CD here is pytorch3d's Chamfer (squared nearest-neighbour distances, mean each way, the two added; the
SculptBot code's number) in the paper's scaled frame (p - [0.6, 0, 0.24]) * 10, i.e. dm^2. Full clouds are
2048 vs 2048 points; centroids 64 vs the true next state's 64 FPS centres.

Test set: the dataset's trajectories that none of the evaluated models trained on (read from each model
file's `train_trajectories`), so a dataset that grew since training is still tested only on unseen
trajectories. Rows:
- no change: next = current state;
- approximator alone: its centroids; the full cloud moves each state point with its nearest centroid;
- the token predictor(s): with the approximator's centroids (as used in planning) and, for reference, with
  the true next state's centroids (teacher forcing: not available when planning); their centroid CD is that
  of the predictor's corrected centres;
- tokenizer floor: the dVAE's own reconstruction of the true next state (normalised by its own frame).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from sculptbot.runtime.files import atomic_write

from services.model import dataset as ds
from services.model.dynamics import DynamicsModel, load_model, to_scaled
from services.model.geometry import chamfer_l2, farthest_point_sample, gather_points, normalize_unit_sphere


def cd(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Per-pair CD-L2 in the scaled frame, a and b robot frame (B, N, 3); chunked to bound memory."""
    return torch.cat([chamfer_l2(to_scaled(a[i:i + 4]), to_scaled(b[i:i + 4]), reduce=False)
                      for i in range(0, len(a), 4)])


def test_indices(data: ds.GraspData, models: list[DynamicsModel]) -> np.ndarray:
    seen = set()
    for m in models:
        seen |= set(m.meta.get("train_trajectories", []))
    return np.flatnonzero(~np.isin(data.trajectory, sorted(seen)))


@torch.no_grad()
def evaluate(data: ds.GraspData, models: dict[str, DynamicsModel], device=None) -> dict:
    """{row name: {"centroid": per-sample CDs, "full": ..., "full_gt": ... or None}}, plus the test set. The
    models and tensors go to `device` (default: the CPU)."""
    device = torch.device("cpu") if device is None else device
    models = {name: m.to(device) for name, m in models.items()}
    tensor = lambda a: torch.from_numpy(a).to(device)  # noqa: E731
    idx = test_indices(data, list(models.values()))
    if len(idx) == 0:
        raise SystemExit(f"eval dynamics: no held-out trajectories: every trajectory of {data.source} was trained on "
                         "by a model evaluated (give data they did not train on)")
    ref = next(iter(models.values()))
    g = ref.tokenizer.num_group
    rows: dict[str, dict[str, list]] = {}

    def add(name, centroid, full, full_gt):
        r = rows.setdefault(name, {"centroid": [], "full": [], "full_gt": []})
        r["centroid"].append(centroid.cpu())
        r["full"].append(full.cpu())
        if full_gt is not None:
            r["full_gt"].append(full_gt.cpu())

    for i in idx:
        state = tensor(data.states[i]).unsqueeze(0)
        nxt = tensor(data.next_states[i]).unsqueeze(0)
        gt = None if data.gt_next is None else tensor(data.gt_next[i]).unsqueeze(0)
        act = tensor(data.actions[i]).view(1, 5).float()
        true_c = gather_points(nxt, farthest_point_sample(nxt, g))
        full_cd = lambda p: (cd(p, nxt), None if gt is None else cd(p, gt))  # noqa: E731
        code = ref.encode_state(state)
        add("no change (next = current)", cd(code["centroids"], true_c), *full_cd(state))
        approx_u = ref.approximator_centres(code, act)
        approx_c = approx_u * code["r"] + code["c"]
        moved = move_with_centroids(state, code["centroids"], approx_c)
        add("centroid approximator alone", cd(approx_c, true_c), *full_cd(moved))
        for name, m in models.items():
            mc = m.encode_state(state)
            pred, cen = predict_with_centres(m, mc, act, (approx_c - mc["c"]) / mc["r"], True)
            add(f"{name}, approximator centroids", cd(cen, true_c), *full_cd(pred))
            pred, cen = predict_with_centres(m, mc, act, (true_c - mc["c"]) / mc["r"], False)
            add(f"{name}, true next centroids (oracle)", cd(cen, true_c), *full_cd(pred))
        u, c, r = normalize_unit_sphere(nxt)
        add("tokenizer reconstruction of the true next state (floor)", torch.zeros(1, device=device),
            *full_cd(ref.tokenizer.reconstruct(u) * r + c))
    out = {k: {kk: (torch.cat(vv).numpy() if vv else None) for kk, vv in v.items()} for k, v in rows.items()}
    return {"rows": out, "test_transitions": len(idx),
            "test_trajectories": sorted(int(t) for t in np.unique(data.trajectory[idx]))}


def predict_with_centres(m: DynamicsModel, code: dict, act: torch.Tensor, next_u: torch.Tensor, one_to_one: bool):
    """The predicted next cloud and the predictor's corrected centres, robot frame."""
    feats, cen = m.features(code, next_u, act, one_to_one)
    fine = m.decode(feats)[1]
    return (fine + cen.unsqueeze(2)).flatten(1, 2) * code["r"] + code["c"], cen * code["r"] + code["c"]


def move_with_centroids(cloud: torch.Tensor, before: torch.Tensor, after: torch.Tensor) -> torch.Tensor:
    """Each point follows the displacement of its nearest centroid (the approximator's full-cloud guess)."""
    nearest = torch.cdist(cloud, before).argmin(-1)
    return cloud + gather_points(after - before, nearest)


def _ms(x) -> str:
    return "-" if x is None or len(x) == 0 else f"{x.mean():.4f} ± {x.std():.4f}"


def table(res: dict, data: ds.GraspData, models: dict[str, DynamicsModel]) -> str:
    rows = res["rows"]
    has_gt = data.gt_next is not None
    meta = next(iter(models.values())).meta
    lines = [f"Dataset `{data.source}`: {len(data)} transitions in {len(np.unique(data.trajectory))} trajectories; "
             f"test = {res['test_transitions']} transitions of held-out trajectories {res['test_trajectories']} "
             f"(unrotated). Models trained on {meta.get('train_transitions', '?')} transitions x "
             f"{meta.get('train_config', {}).get('rotations', '?')} rotations (the first model's figures).",
             "", "CD: pytorch3d Chamfer (squared NN distance, mean each way, summed), scaled frame "
             "(p - [0.6, 0, 0.24]) x 10, dm^2; mean ± std over test transitions.", "",
             "| prediction | centroid next-state CD | full next-state CD" + (" | full CD vs sim truth |" if has_gt else " |"),
             "|---|---|---|" + ("---|" if has_gt else "")]
    for name, r in rows.items():
        cen = "-" if "floor" in name else _ms(r["centroid"])
        lines.append(f"| {name} | {cen} | {_ms(r['full'])} |" + (f" {_ms(r['full_gt'])} |" if has_gt else ""))
    base = rows["no change (next = current)"]["full"].mean()
    floor = rows["tokenizer reconstruction of the true next state (floor)"]["full"].mean()
    lines.append("")
    for name in models:
        m = rows[f"{name}, approximator centroids"]["full"].mean()
        lines.append(f"- {name} (approximator centroids): x{base / m:.2f} better than no change "
                     f"({'meets' if base / m >= 2 else 'MISSES'} >= 2x), x{m / floor:.2f} the floor "
                     f"({'meets' if m / floor <= 1.5 else 'MISSES'} <= 1.5x).")
    return "\n".join(lines)


def run(data_path: str, weights: dict[str, str], json_out: str | None = None, device=None) -> str:
    data = ds.load(data_path)
    models = {name: load_model(Path(p)) for name, p in weights.items()}
    res = evaluate(data, models, device)
    text = table(res, data, models)
    if json_out:   # atomically: an interrupted write leaves the previous file
        text_json = json.dumps({k: {kk: None if vv is None else {"mean": float(vv.mean()), "std": float(vv.std()),
                                                                 "n": len(vv)}
                                    for kk, vv in v.items()} for k, v in res["rows"].items()}, indent=1)
        atomic_write(json_out, lambda tmp: Path(tmp).write_text(text_json))
    return text
