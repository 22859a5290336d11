"""Training the token predictor (`sculptbot train dynamics`): frozen tokenizer, CD-L1 on patches.

Each training sample is (transition, rotation k of 60): the state, next state and action rotated by 6k degrees
about the stage axis. The state code (tokens, centres, centroid and radius of the rotated state) and both
kinds of next centres (the approximator's and FPS of the true next state) are computed once per sample
before training; the next cloud is rotated and normalised per step (cheap, and keeps memory small).

Loss (Point-BERT's, as in the paper's code): CD-L1 of the decoded coarse and fine patches against the true
next-state points grouped around the same next centres (32-NN, patch-relative), in the state's unit-sphere
frame; plus (ours, weights configurable, 0 turns them off) CD-L1 of the whole cloud and of the corrected
centres, which the approximator's misplaced centres need (see loss_terms). Adam, cosine decay, gradient clip. Test trajectories are never read here (split by trajectory).

Resumable: `<out>/ckpt-last.pth` (predictor, optimizer, step, RNG, loss EMA) every ckpt_every_s seconds,
written atomically (services/model/checkpoints.py); the batch at step i is a function of (seed, i) only. A
resume refuses other run-defining settings, and other data: the checkpoint holds a fingerprint of what was
loaded (a hash per trajectory and of the whole) and the train/test split, and a resume that finds trajectories
added, gone or changed, or another split, names them and stops (the held-out set must stay held out). The
run holds the output lock on <out> (sculptbot/runtime/output_lock.py): a second run on it is refused.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from sculptbot.runtime.output_lock import OutputLock
from sculptbot.runtime.signals import DeferredStop
from services.model import dataset as ds
from services.model.checkpoints import (check_export_dest, check_finite, check_steps, load_cache, load_checkpoint,
                                        load_error, refuse_changed, shared_file, stderr_and_log, steps_changed,
                                        torch_save)
from services.model.device import pick_device
from services.model.dvae import DiscreteVAE, DVAEConfig, load_official
from services.model.dynamics import (DynamicsConfig, DynamicsModel, default_tokenizer_path,
                                     save_model)
from services.model.approximator import approximate_next_centroids
from services.model.geometry import chamfer_l1, farthest_point_sample, gather_points, knn
from services.model.runlog import open_run_log
from sculptbot.runtime.files import file_sha256, remove_leftovers


from services.model.configs import TrainConfig  # noqa: E402,F401  (torch-free: the CLI builds its flags from it)


# The TrainConfig fields that define a run: a resume with any other value would not be the same run (the
# learning-rate schedule's length, `steps`, may grow; threads, device and checkpointing are the machine's).
# The data is checked by its content (data_fingerprint), not by the --data path: the same files under another
# name resume, a changed file under the same name does not. So is the tokenizer (check_same_tokenizer).
RUN_DEFINING = ("trajectories", "centroids", "batch", "lr", "min_lr", "clip", "whole_weight", "centre_weight",
                "seed", "split_seed", "test_fraction", "rotations", "width", "layers", "hidden", "tokenizer")
CKPT_KEYS = ("predictor", "optimizer", "step", "tokenizer", "tokenizer_config", "train_config", "torch_rng",
             "tokenizer_sha256", "meta")
CACHE_KEYS = ("tokens", "u", "c", "r", "approx_u", "gt_u")
ENCODING_LINE_S = 60.0   # without a bar, a count line of the encoding at most this often


def learning_rate(cfg: TrainConfig, step: int) -> float:
    t = min(step / max(cfg.steps, 1), 1.0)
    return cfg.min_lr + (cfg.lr - cfg.min_lr) * (1 + math.cos(math.pi * t)) / 2


@torch.no_grad()
def precompute(model: DynamicsModel, data: ds.GraspData, rotations: int, progress: bool = True,
               log=None) -> dict:
    """Per (transition, rotation): tokens, state-frame centres, c, r, and both kinds of next centres.
    `progress`: a bar (the command's choice: sculptbot/apps/progress.py); without one, `log` gets a count line
    every ENCODING_LINE_S seconds (thousands of transitions take minutes)."""
    from tqdm import tqdm
    out = {k: [] for k in ("tokens", "u", "c", "r", "approx_u", "gt_u")}
    t0 = last = time.monotonic()
    for i in tqdm(range(len(data)), desc="encoding", disable=not progress, dynamic_ncols=True):
        if not progress and log is not None and time.monotonic() - last >= ENCODING_LINE_S:
            last = time.monotonic()
            log(f"encoding: {i}/{len(data)} transitions after {last - t0:.0f} s")
        degs = [ds.rotation_deg(k) for k in range(rotations)]
        states = torch.from_numpy(np.stack([ds.rotate_points(data.states[i], d) for d in degs]))
        nexts = torch.from_numpy(np.stack([ds.rotate_points(data.next_states[i], d) for d in degs]))
        acts = torch.from_numpy(np.stack([ds.rotate_actions(data.actions[i], d) for d in degs]))
        code = model.encode_state(states)
        nxt_u = (nexts - code["c"]) / code["r"]
        gt_u = gather_points(nxt_u, farthest_point_sample(nxt_u, model.tokenizer.num_group))
        approx = approximate_rotations(model, code, acts, degs)
        for k, v in (("tokens", code["tokens"]), ("u", code["u"]), ("c", code["c"]), ("r", code["r"]),
                     ("approx_u", approx), ("gt_u", gt_u)):
            out[k].append(v)
    return {k: torch.stack(v) for k, v in out.items()}   # (T, R, ...)


def _hash_arrays(h, *arrays: np.ndarray) -> None:
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str} {a.shape}".encode())
        h.update(memoryview(a).cast("B"))


def cache_key(data: ds.GraspData, rotations: int, tok_sha: str) -> str:
    """Everything precompute() reads: the tokenizer, the rotations, and the whole states, next states and
    actions arrays (a cache keyed on part of them was reused for other data)."""
    h = hashlib.sha256(f"codes-v2 {tok_sha} {rotations} {len(data)}".encode())
    _hash_arrays(h, data.states, data.next_states, data.actions)
    return h.hexdigest()[:16]


def cached_precompute(model, data: ds.GraspData, cfg: TrainConfig, tok_sha: str, progress: bool, log,
                      warn=None) -> dict:
    """precompute(), kept in out/dynamics/cache-<key>.pt: the two centroid modes share it, and so does a resume.
    A cache that does not read (cut short, damaged) or does not fit the data is warned about and rebuilt.
    Read and written holding the cache's lock (checkpoints.shared_file): runs of a sweep side by side make it
    once, and a write a kill cut short leaves no temp file behind for long."""
    path = Path(cfg.out).parent / f"cache-{cache_key(data, cfg.rotations, tok_sha)}.pt"
    with shared_file(path, log):
        return _cached_precompute(path, model, data, cfg, progress, log, warn)


def _cached_precompute(path: Path, model, data: ds.GraspData, cfg: TrainConfig, progress: bool, log, warn) -> dict:
    def fault(obj) -> str | None:
        if not isinstance(obj, dict) or any(not isinstance(obj.get(k), torch.Tensor) for k in CACHE_KEYS):
            return f"does not hold the arrays {', '.join(CACHE_KEYS)}"
        bad = [k for k in CACHE_KEYS if tuple(obj[k].shape[:2]) != (len(data), cfg.rotations)]
        return f"has arrays {bad} not of {len(data)} transitions x {cfg.rotations} rotations" if bad else None

    cache = load_cache(path, fault, warn or log)
    if cache is not None:
        log(f"precomputed codes from {path}")
        return {k: cache[k] for k in CACHE_KEYS}
    cache = precompute(model, data, cfg.rotations, progress, log)
    torch_save(cache, path)   # atomic: a run that dies mid-write leaves the old cache, or none
    log(f"precomputed codes -> {path}")
    return cache


def data_fingerprint(data: ds.GraspData) -> dict:
    """What a resume must find unchanged in the data it trains on: per trajectory id, a hash of its
    transitions' states, next states and actions (in file order), and a hash of the whole (the order of the
    transitions included). Hashing 2000 transitions takes a fraction of a second."""
    order = np.argsort(data.trajectory, kind="stable")
    ids, starts = np.unique(data.trajectory[order], return_index=True)
    per = {}
    for t, rows in zip(ids, np.split(order, starts[1:])):
        h = hashlib.sha256()
        _hash_arrays(h, data.states[rows], data.next_states[rows], data.actions[rows])
        per[int(t)] = h.hexdigest()[:16]
    whole = hashlib.sha256()
    _hash_arrays(whole, data.trajectory)
    whole.update(" ".join(per[int(t)] for t in ids).encode())
    return {"transitions": len(data), "sha256": whole.hexdigest(), "trajectories": per}


def _ids(ids: list) -> str:
    return str(ids) if len(ids) <= 12 else f"[{', '.join(map(str, ids[:12]))}, ...] ({len(ids)})"


def data_changes(was: dict, now: dict) -> list[str]:
    """How the data a checkpoint was trained on differs from `now` (both data_fingerprint()s); [] if not."""
    a, b = was["trajectories"], now["trajectories"]
    out = [f"trajectories {_ids(ids)} {what}" for what, ids in (
        ("added", sorted(set(b) - set(a))), ("gone", sorted(set(a) - set(b))),
        ("changed", sorted(t for t in set(a) & set(b) if a[t] != b[t]))) if ids]
    if not out and was["sha256"] != now["sha256"]:
        out.append("the same trajectories' transitions in another order")
    return out


def check_same_data(ckpt_path: Path, ck: dict, fingerprint: dict, meta: dict, cfg: TrainConfig, warn) -> None:
    """Refuse a resume on other data than the checkpoint's, or with another train/test split, naming what
    changed. A checkpoint from before fingerprints: the transition count and the split are checked (warned)."""
    was_meta, was_fp = ck["meta"], ck.get("data_fingerprint")
    changes = data_changes(was_fp, fingerprint) if was_fp else (
        [f"{meta['transitions']} transitions (were {was_meta['transitions']})"]
        if was_meta.get("transitions") != meta["transitions"] else [])
    for side in ("test", "train"):
        key = f"{side}_trajectories"
        if key in was_meta and was_meta[key] != meta[key]:
            changes.append(f"{'held-out ' if side == 'test' else ''}{side} trajectories {_ids(meta[key])} (were "
                           f"{_ids(was_meta[key])})")
    if changes:
        raise SystemExit(f"{ckpt_path} was trained on other data than {cfg.data} holds now: " + "; ".join(changes) +
                         ". Resuming would train on changed data and move trajectories between the training and "
                         "the test set: give the data it was trained on, or another --out")
    if not was_fp:
        warn(f"warning: {ckpt_path} predates data fingerprints: only its transition count and train/test split "
             "were checked against the data")
    was_data = ck["train_config"].get("data", "")
    if _norm_paths(was_data) != _norm_paths(cfg.data):
        warn(f"note: resuming with the data from {cfg.data} (the run began with {was_data}): the same content")


def _norm_paths(paths: str) -> str:
    """--data / --tokenizer as a comparable name: each comma-separated path normalised (`data1/` is `data1`)."""
    return ",".join(os.path.normpath(p.strip()) for p in str(paths).split(",") if p.strip())


def check_same_tokenizer(ckpt_path: Path, ck: dict, cfg: TrainConfig, warn) -> None:
    """Refuse a resume with another tokenizer than the run's, naming both. The same one however it is named
    resumes: the name the last run gave (--tokenizer left out both times included), the same file under
    another path (the default named explicitly), or a file of the same content (a copy). The checkpoint
    carries the tokenizer the run began with, and the run goes on with it (the default may be a pretraining
    that moves on)."""
    was, now = ck["train_config"].get("tokenizer", ""), cfg.tokenizer
    now_path = Path(now) if now else default_tokenizer_path()
    now_sha = file_sha256(now_path) if now_path.is_file() else None
    if _norm_paths(was) == _norm_paths(now):
        if now_sha and now_sha != ck["tokenizer_sha256"]:
            warn(f"note: the tokenizer {now_path} is not the one the run began with (another sha256): the run "
                 "goes on with the one it began with, kept in its checkpoint")
        return
    began = Path(ck["meta"]["tokenizer_path"])   # as the first run named it (relative to where it ran)
    if now_sha == ck["tokenizer_sha256"] or any(now_path.is_file() and p.is_file() and os.path.samefile(now_path, p)
                                                for p in (began, Path(was or began))):
        return
    raise SystemExit(f"{ckpt_path} was trained with the tokenizer {began} (sha256 {ck['tokenizer_sha256'][:16]}), "
                     f"not {now or f'the default, {_shown(now_path)}'} ("
                     + (f"sha256 {now_sha[:16]}" if now_sha else "no such file") +
                     "): give the run's tokenizer to resume it, or another --out")


def approximate_rotations(model: DynamicsModel, code: dict, acts: torch.Tensor, degs: list[float]) -> torch.Tensor:
    """Approximator centres (R, G, 3), state frame, for the R rotated copies of one transition. The
    approximator is rotation-equivariant about the stage axis (finger boxes and the kNN graph both rotate),
    so copy 0's result is rotated; a copy whose FPS centres are not copy 0's rotated (a float tie picked
    another point) is computed directly."""
    one = lambda j: {k: v[j:j + 1] for k, v in code.items()}  # noqa: E731
    base = approximate_next_centroids(code["centroids"][0], acts[0:1].float())[0].numpy()
    out = []
    for j, deg in enumerate(degs):
        cen = code["centroids"][j].numpy()
        if np.abs(ds.rotate_points(code["centroids"][0].numpy(), deg) - cen).max() < 1e-5:
            nxt = torch.from_numpy(ds.rotate_points(base, deg)).unsqueeze(0)
        else:
            nxt = approximate_next_centroids(code["centroids"][j], acts[j:j + 1].float())
        out.append(((nxt - one(j)["c"]) / one(j)["r"])[0])
    return torch.stack(out)


def batch_at(cfg: TrainConfig, n: int, step: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng([cfg.seed, step])
    return rng.integers(0, n, cfg.batch), rng.integers(0, cfg.rotations, cfg.batch)


def loss_terms(model: DynamicsModel, data: ds.GraspData, cache: dict, ti: np.ndarray, rk: np.ndarray,
               centroids: str, step_seed) -> dict[str, torch.Tensor]:
    """CD-L1 terms, state unit-sphere frame: coarse and fine patches against the true next-state points
    grouped around the same (corrected) centres; the whole cloud (512 of the decoded points vs 512 random
    true ones: the patch loss alone does not see patches that crowd one place and leave another bare); and
    the corrected centres against the true next state's FPS centres."""
    dev = cache["c"].device
    t, r = torch.from_numpy(ti).to(dev), torch.from_numpy(rk).to(dev)
    c, rad = cache["c"][t, r], cache["r"][t, r]
    code = model.code_from_tokens(cache["tokens"][t, r], cache["u"][t, r], c, rad)
    next_u = cache["approx_u" if centroids == "approximator" else "gt_u"][t, r]
    acts = torch.from_numpy(np.stack([ds.rotate_actions(data.actions[i], ds.rotation_deg(k))
                                      for i, k in zip(ti, rk)])).float().to(dev)
    nxt = torch.from_numpy(np.stack([ds.rotate_points(data.next_states[i], ds.rotation_deg(k))
                                     for i, k in zip(ti, rk)])).to(dev)
    nxt_u = (nxt - c) / rad
    feats, centres = model.features(code, next_u, acts, one_to_one=centroids == "approximator")
    coarse, fine = model.decode(feats)
    gs = model.tokenizer.group_size
    with torch.no_grad():
        nbr = knn(centres, nxt_u, gs)
    gt = gather_points(nxt_u, nbr) - centres.unsqueeze(2)                              # B G M 3
    bg = coarse.shape[0] * coarse.shape[1]
    gt = gt.reshape(bg, gs, 3)
    pick = torch.from_numpy(np.random.default_rng(step_seed).choice(nxt_u.shape[1], 512, replace=False)).to(dev)
    whole = (fine[:, :, ::4] + centres.unsqueeze(2)).flatten(1, 2)                      # B 512 3
    return {"coarse": chamfer_l1(coarse.reshape(bg, -1, 3), gt), "fine": chamfer_l1(fine.reshape(bg, -1, 3), gt),
            "whole": chamfer_l1(whole, nxt_u[:, pick]), "centres": chamfer_l1(centres, cache["gt_u"][t, r])}


def train(cfg: TrainConfig, progress: bool = True, stop_at: int | None = None) -> Path:
    """Train to cfg.steps (or pause at stop_at), resuming from <out>/ckpt-last.pth. Returns that path.
    Holds <out>'s output lock throughout (OutputBusy if another job has it).
    `progress`: tqdm bars on stderr, else train.log's lines echoed to stdout; the command decides (a bar only
    on a terminal: sculptbot/apps/progress.py `wanted`, which services do not import)."""
    torch.set_num_threads(cfg.threads)
    device = pick_device(cfg.device)
    out = Path(cfg.out)
    data = ds.load(cfg.data)   # a missing or bad dataset or tokenizer is refused before anything is written
    check_data_fits(cfg, data)
    ckpt_path = out / "ckpt-last.pth"
    tok_path = Path(cfg.tokenizer) if cfg.tokenizer else default_tokenizer_path()
    tokenizer = tok_sha = None
    if not ckpt_path.exists():
        tokenizer, tok_sha = _load_tokenizer(tok_path)
    with OutputLock(str(out), "train dynamics"):
        return _train(cfg, device, data, ckpt_path, tok_path, tokenizer, tok_sha, progress, stop_at)


MIN_CLOUD_POINTS = 512   # the whole-cloud loss draws this many points of each next state (_train)


def check_data_fits(cfg: TrainConfig, data: ds.GraspData) -> None:
    """A ValueError naming the flag when the data cannot give what the settings ask: more --trajectories than
    it holds (it trained on fewer without a word), or a --batch over its training samples (transitions x
    rotations; a batch of 1000 drawn from 80 took minutes a step, each sample many times over)."""
    points = data.states.shape[1]
    if points < MIN_CLOUD_POINTS:   # fewer failed deep in the training ("selected index k out of range")
        raise ValueError(f"{cfg.data}: its clouds have {points} points, fewer than the {MIN_CLOUD_POINTS} the "
                         f"training draws of each (fusion's clouds have 2048)")
    ids = np.unique(data.trajectory)
    if cfg.trajectories > len(ids):
        raise ValueError(f"--trajectories {cfg.trajectories}: {cfg.data} holds {len(ids)} trajectories")
    kept = data.trajectory[np.isin(data.trajectory, ids[:cfg.trajectories] if cfg.trajectories else ids)]
    train_idx, _ = ds.split_by_trajectory(kept, cfg.test_fraction, cfg.split_seed)
    samples = len(train_idx) * cfg.rotations
    if cfg.batch > samples:
        raise ValueError(f"--batch {cfg.batch} is more than the {samples} training samples of {cfg.data} "
                         f"({len(train_idx)} transitions x {cfg.rotations} rotations): give a smaller --batch, "
                         "or more data or --rotations")


def _load_tokenizer(tok_path: Path):
    if not tok_path.is_file():
        raise FileNotFoundError(f"tokenizer weights {tok_path}: no such file (--tokenizer names another)")
    try:
        return load_official(tok_path), file_sha256(tok_path)
    except ValueError:   # dvae.load_official's own: not a torch file, or cut short
        raise
    except Exception as exc:   # a torch file of another kind: a KeyError of a config field, a state dict's mismatch
        why = "a dynamics model's weights" if _is_dynamics_weights(tok_path) else f"{load_error(exc)}"
        raise ValueError(f"tokenizer weights {tok_path}: not a tokenizer of services/model/dvae.py ({why}); give "
                         "one `train tokenizer --export` wrote, or leave --tokenizer out for the shipped one") from None


def _is_dynamics_weights(path: Path) -> bool:
    try:
        obj = torch.load(path, map_location="cpu", weights_only=False)
    except Exception:
        return False
    return isinstance(obj, dict) and "predictor" in obj


def _train(cfg, device, data, ckpt_path, tok_path, tokenizer, tok_sha, progress, stop_at) -> Path:
    from tqdm import tqdm

    out = ckpt_path.parent
    ck = load_checkpoint(ckpt_path, "train dynamics", CKPT_KEYS) if ckpt_path.exists() else None
    if ck is None and tokenizer is None:   # the checkpoint was moved away since we looked: a fresh start
        tokenizer, tok_sha = _load_tokenizer(tok_path)
    out.mkdir(parents=True, exist_ok=True)
    remove_leftovers(ckpt_path)   # a killed run's half-written checkpoint (the cache beside <out> is shared)
    log = open_run_log(out, progress)
    warn = stderr_and_log(log, progress)

    if cfg.trajectories > 0:
        kept = np.unique(data.trajectory)[:cfg.trajectories]
        data = data.subset(np.flatnonzero(np.isin(data.trajectory, kept)))
    train_idx, test_idx = ds.split_by_trajectory(data.trajectory, cfg.test_fraction, cfg.split_seed)
    train_data = data.subset(train_idx)
    meta = {"dataset": str(cfg.data), "transitions": len(data), "trajectories": int(len(np.unique(data.trajectory))),
            "train_transitions": len(train_idx), "test_transitions": len(test_idx),
            "test_trajectories": sorted(int(t) for t in np.unique(data.trajectory[test_idx])),
            "train_trajectories": sorted(int(t) for t in np.unique(data.trajectory[train_idx]))}
    fingerprint = data_fingerprint(data)
    if ck is not None:
        # The tokenizer a run started with stays its tokenizer (the pretraining checkpoint may move on).
        was = ck["train_config"]
        refuse_changed(ckpt_path, was, asdict(cfg), [k for k in RUN_DEFINING if k != "tokenizer"])
        check_same_tokenizer(ckpt_path, ck, cfg, warn)
        check_same_data(ckpt_path, ck, fingerprint, meta, cfg, warn)
        check_steps(ckpt_path, int(ck["step"]), cfg.steps)
        tokenizer = DiscreteVAE(DVAEConfig.from_dict(ck["tokenizer_config"]))
        tokenizer.load_state_dict(ck["tokenizer"], strict=True)
        tok_path, tok_sha = Path(ck["meta"]["tokenizer_path"]), ck["tokenizer_sha256"]
    torch.manual_seed(cfg.seed)
    model = DynamicsModel(tokenizer, DynamicsConfig(cfg.width, cfg.layers, cfg.hidden), cfg.centroids)
    step, ema = 0, None
    if ck is not None:
        model.predictor.load_state_dict(ck["predictor"])
        torch.set_rng_state(ck["torch_rng"])
        step, ema = int(ck["step"]), ck.get("loss_ema")
        log(f"resumed from {ckpt_path} at step {step}")
        msg = steps_changed(int(ck["train_config"]["steps"]), cfg.steps, step)
        if msg:
            warn(msg)
    model.meta = {**meta, "tokenizer_path": _shown(tok_path), "tokenizer_sha256": tok_sha, "train_config": asdict(cfg)}
    log(f"config {json.dumps(asdict(cfg))} data {len(data)} transitions ({len(train_idx)} train, "
        f"{len(test_idx)} test, test trajectories {model.meta['test_trajectories']}) data sha256 "
        f"{fingerprint['sha256'][:16]} tokenizer {tok_path} params {sum(p.numel() for p in model.predictor.parameters())}")
    cache = cached_precompute(model, train_data, cfg, tok_sha, progress, log, warn)   # on the CPU (numpy inside)
    model.to(device)
    cache = {k: v.to(device) for k, v in cache.items()}
    opt = torch.optim.Adam(model.predictor.parameters(), lr=cfg.lr)   # after the move: its state follows
    if ck is not None:
        opt.load_state_dict(ck["optimizer"])
    log(f"training on {device}")
    model.train()
    bar = tqdm(total=cfg.steps, initial=step, disable=not progress, desc=f"dynamics[{cfg.centroids}]",
               dynamic_ncols=True)
    last_ckpt, t0 = time.monotonic(), time.monotonic()
    end = cfg.steps if stop_at is None else min(stop_at, cfg.steps)
    if step >= end:   # the same command rerun after the run ended: the export is of the checkpoint as it is
        log(f"nothing to train: the checkpoint is at step {step} already (--steps {cfg.steps}"
            + (f", --stop-at {stop_at})" if stop_at is not None else ")"))
    save = lambda: _checkpoint(ckpt_path, model, opt, cfg, step, tok_sha, ema, fingerprint)  # noqa: E731
    # A stop signal is held to the end of the step and saved there (a step half done cannot be resumed).
    with DeferredStop() as stop:
        while step < end:
            lr = learning_rate(cfg, step)
            for g in opt.param_groups:
                g["lr"] = lr
            terms = loss_terms(model, train_data, cache, *batch_at(cfg, len(train_data), step), cfg.centroids,
                               [cfg.seed, step, 1])
            loss = terms["coarse"] + terms["fine"] + cfg.whole_weight * terms["whole"] + cfg.centre_weight * terms["centres"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.predictor.parameters(), cfg.clip)
            opt.step()
            step += 1
            ema = loss.item() if ema is None else 0.98 * ema + 0.02 * loss.item()
            bar.update(1)
            bar.set_postfix(loss=f"{ema:.4f}")
            if step % 50 == 0:
                parts = " ".join(f"{k} {v.item():.4f}" for k, v in terms.items())
                log(f"step {step} loss {loss.item():.5f} ema {ema:.5f} ({parts}) lr {lr:.2e} "
                    f"s/step {(time.monotonic() - t0) / 50:.3f}")
                t0 = time.monotonic()
            if time.monotonic() - last_ckpt > cfg.ckpt_every_s or step == end or stop.requested:
                save()
                last_ckpt = time.monotonic()
            if stop.requested:
                log(f"stopped at step {step}: checkpoint saved, the same command resumes from it")
                stop.deliver()
    bar.close()
    if step == 0:   # nothing to train (already done): still leave a checkpoint to export
        save()
    log(f"{'done' if step >= cfg.steps else 'paused'} at step {step}")
    log.close()
    return ckpt_path


def _shown(path: Path) -> str:
    """A path relative to the working directory when it lies inside it (no machine paths in shipped files)."""
    try:
        return str(Path(path).resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def _checkpoint(path: Path, model, opt, cfg, step, tok_sha, ema, fingerprint: dict) -> None:
    torch_save({"predictor": model.predictor.state_dict(), "optimizer": opt.state_dict(), "step": step,
                "tokenizer": model.tokenizer.state_dict(), "tokenizer_config": model.tokenizer.config.to_dict(),
                "train_config": asdict(cfg), "torch_rng": torch.get_rng_state(), "tokenizer_sha256": tok_sha,
                "meta": model.meta, "loss_ema": ema, "data_fingerprint": fingerprint}, path)


def export(ckpt_path: Path, dest: Path) -> Path:
    """Weights file for the service: predictor + the tokenizer it was trained against + metadata."""
    ck = load_checkpoint(ckpt_path, "train dynamics", CKPT_KEYS + ("loss_ema",))
    check_finite(ck["predictor"], str(ckpt_path), ck["step"])
    cfg = TrainConfig(**ck["train_config"])
    tokenizer = DiscreteVAE(DVAEConfig.from_dict(ck["tokenizer_config"]))
    tokenizer.load_state_dict(ck["tokenizer"], strict=True)
    model = DynamicsModel(tokenizer, DynamicsConfig(cfg.width, cfg.layers, cfg.hidden), cfg.centroids)
    model.predictor.load_state_dict(ck["predictor"])
    dest.parent.mkdir(parents=True, exist_ok=True)
    meta = {**ck["meta"], "tokenizer_path": _shown(ck["meta"]["tokenizer_path"])}
    with OutputLock(str(dest), "train dynamics --export"):   # one export at a time: its leftovers are dead ones
        check_export_dest(dest, "dynamics")   # again: a file may have come there during the training
        remove_leftovers(dest)   # an export a kill cut short (the weights folder is not the run's)
        save_model(model, dest, **meta, steps=ck["step"], final_loss_ema=ck["loss_ema"])
    return dest
