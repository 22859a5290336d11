"""Tokenizer quality: reconstruction on held-out corpus shapes and on clay clouds it never saw.

Clay clouds come from the simulated world (services/world/clay.py, ClaySim) when it imports and runs:
the start cylinder and a few squeezed states, 2048 surface particles each (bottom face included). If the
sim is unavailable, analytic stand-ins are used (the start cylinder and pinched-neck variants) and the
report says so. Every number names its Chamfer variant and frame:
- unit sphere: each cloud normalised by its own centroid and max radius (what the dVAE sees);
- robot frame, mm: the reconstruction denormalised with the input's centroid and radius, then the mean
  nearest-neighbour distance both ways, (mean a->b + mean b->a) / 2, in millimetres.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from services.model import corpus as corpus_mod
from services.model.dvae import DiscreteVAE, load_official
from services.model.geometry import chamfer_l1, chamfer_l2, normalize_unit_sphere

import services.model  # noqa: E402

WEIGHTS = Path(services.model.__file__).parent / "weights" / "tokenizer_cpu.pth"
CLAY_CACHE = Path(services.model.__file__).parent / "weights" / "clay_eval_clouds.npz"
STAGE_TOP, CLAY_R, CLAY_H = 0.2275, 0.03, 0.025

# Executed grasps [x, y, z, rz_deg, d] from the start shape (z = fingertip bottoms, robot frame).
CLAY_GRASPS = {
    "squeeze_x_30mm": [[0.6, 0.0, 0.23, 0.0, 0.03]],
    "squeeze_45deg_20mm": [[0.6, 0.0, 0.232, 45.0, 0.02]],
    "offcentre_-30deg_35mm": [[0.59, 0.01, 0.235, -30.0, 0.035]],
    "two_grasps": [[0.6, 0.0, 0.23, 0.0, 0.03], [0.6, 0.0, 0.23, 90.0, 0.03]],
    "high_pinch_15mm": [[0.605, -0.005, 0.24, 20.0, 0.015]],
}
SEEDS = (0, 1)   # two independent surface samplings per state: their mutual error is the sampling floor


def load_tokenizer(path: Path = WEIGHTS) -> DiscreteVAE:
    return load_official(path)


# ---- clay clouds ----
def sim_clay_clouds() -> dict[str, np.ndarray]:
    """{state: (len(SEEDS), 2048, 3) robot frame} from ClaySim (fast fidelity, one thread)."""
    from services.world.clay import ClaySim
    sim = ClaySim(fidelity="fast", threads=1)
    out = {}
    for name, grasps in [("start", [])] + list(CLAY_GRASPS.items()):
        sim.reset()
        for g in grasps:
            info = sim.squeeze(*g)
            if not info["finite"]:
                raise RuntimeError(f"clay sim diverged on {name}")
        out[name] = np.stack([sim.surface_points(2048, seed=s) for s in SEEDS])
    return out


def _revolution_cloud(profile, n: int, rng: np.random.Generator) -> np.ndarray:
    """Surface of revolution about the stage axis, radius profile(z) for z in [0, H] above the stage top,
    both caps included (fusion closes the base). Uniform in area by resampling a dense grid."""
    zs = np.linspace(0, CLAY_H, 2001)
    r = profile(zs)
    side_w = r * np.sqrt(1 + np.gradient(r, zs) ** 2)
    areas = np.array([2 * np.pi * np.trapezoid(side_w, zs), np.pi * r[0] ** 2, np.pi * r[-1] ** 2])
    k_side, k_bot, k_top = rng.multinomial(n, areas / areas.sum())
    z = rng.choice(zs, size=k_side, p=side_w / side_w.sum()) + rng.uniform(-0.5, 0.5, k_side) * (zs[1] - zs[0])
    z = np.clip(z, 0, CLAY_H)
    th = rng.uniform(0, 2 * np.pi, k_side)
    side = np.stack([profile(z) * np.cos(th), profile(z) * np.sin(th), z], 1)
    caps = []
    for k, zc, rc in ((k_bot, 0.0, r[0]), (k_top, CLAY_H, r[-1])):
        rr, t = rc * np.sqrt(rng.uniform(0, 1, k)), rng.uniform(0, 2 * np.pi, k)
        caps.append(np.stack([rr * np.cos(t), rr * np.sin(t), np.full(k, zc)], 1))
    pts = np.concatenate([side] + caps)[rng.permutation(n)]
    return (pts + [0.6, 0.0, STAGE_TOP]).astype(np.float32)


def analytic_clay_clouds() -> dict[str, np.ndarray]:
    """Fallback when the sim is unavailable: start cylinder and pinched-neck cylinders."""
    shapes = {"start": lambda z: np.full_like(z, CLAY_R)}
    for depth in (0.2, 0.35, 0.5):
        shapes[f"neck_{int(depth * 100)}pct"] = (
            lambda z, d=depth: CLAY_R * (1 - d * np.exp(-((z - CLAY_H / 2) / 0.005) ** 2)))
    return {name: np.stack([_revolution_cloud(f, 2048, np.random.default_rng(s)) for s in SEEDS])
            for name, f in shapes.items()}


def clay_clouds(cache: Path = CLAY_CACHE, regenerate: bool = False) -> tuple[dict[str, np.ndarray], str]:
    """Clay evaluation clouds and where they came from. Uses the committed cache unless told to rebuild."""
    if cache.exists() and not regenerate:
        data = np.load(cache)
        return {k: data[k] for k in data.files if k != "source"}, str(data["source"])
    try:
        clouds, source = sim_clay_clouds(), "ClaySim (services/world/clay.py, fidelity fast), surface particles"
    except Exception as exc:   # the sim is optional: fall back to analytic shapes and say so
        clouds, source = analytic_clay_clouds(), f"analytic stand-ins (ClaySim unavailable: {exc!r})"
    cache.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(cache, source=np.array(source), **clouds)
    return clouds, source


# ---- metrics ----
def _nn_mean_both_ways(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Per cloud (mean_a min_b |a-b| + mean_b min_a |a-b|) / 2 (= Point-BERT CD-L1)."""
    return chamfer_l1(a, b, reduce=False)


@torch.no_grad()
def reconstruction_errors(model: DiscreteVAE, clouds_world: torch.Tensor, chunk: int = 8) -> dict[str, np.ndarray]:
    """Per-cloud errors. Input in any frame; normalised per cloud, reconstructed, denormalised."""
    model.eval()
    l1, l2, mm = [], [], []
    for i in range(0, len(clouds_world), chunk):
        x = clouds_world[i:i + chunk].float()
        xn, centroid, radius = normalize_unit_sphere(x)
        rec = model.reconstruct(xn)
        l1.append(chamfer_l1(rec, xn, reduce=False))
        l2.append(chamfer_l2(rec, xn, reduce=False))
        mm.append(_nn_mean_both_ways(rec * radius + centroid, x) * 1000.0)
    return {"cd_l1": torch.cat(l1).numpy(), "cd_l2": torch.cat(l2).numpy(), "mm": torch.cat(mm).numpy()}


def sampling_floor_mm(clouds: dict[str, np.ndarray]) -> float:
    """Mean NN distance (mm, both ways) between two independent samplings of the same clay state:
    no reconstruction can be expected to beat this against a single sampling."""
    a = torch.from_numpy(np.stack([c[0] for c in clouds.values()]))
    b = torch.from_numpy(np.stack([c[1] for c in clouds.values()]))
    return float(_nn_mean_both_ways(a, b).mean() * 1000.0)


def quality_report(model: DiscreteVAE, heldout_count: int = 200, regenerate_clay: bool = False) -> dict:
    heldout = torch.from_numpy(corpus_mod.make_corpus(heldout_count, corpus_mod.HELDOUT_SEED))
    held = reconstruction_errors(model, heldout)
    clouds, source = clay_clouds(regenerate=regenerate_clay)
    names = list(clouds)
    stacked = torch.from_numpy(np.concatenate([clouds[k] for k in names]))
    clay = reconstruction_errors(model, stacked)
    per_state = {k: {m: float(v.reshape(len(names), -1)[i].mean()) for m, v in clay.items()}
                 for i, k in enumerate(names)}
    radius_mm = float(np.mean([np.linalg.norm(c - c.mean(1, keepdims=True), axis=2).max(1).mean()
                               for c in clouds.values()]) * 1000)
    return {
        "heldout": {m: float(v.mean()) for m, v in held.items() if m != "mm"}, "heldout_count": heldout_count,
        "clay": {m: float(v.mean()) for m, v in clay.items()}, "clay_max_mm": float(clay["mm"].max()),
        "clay_count": len(stacked), "clay_source": source, "clay_states": per_state,
        "clay_radius_mm": radius_mm, "sampling_floor_mm": sampling_floor_mm(clouds),
        "ratio_l1": float(clay["cd_l1"].mean() / held["cd_l1"].mean()),
        "ratio_l2": float(clay["cd_l2"].mean() / held["cd_l2"].mean()),
    }
