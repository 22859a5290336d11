"""Pretraining the dVAE tokenizer on the procedural corpus, with Point-BERT's schedule scaled to our
iteration budget.

Point-BERT (cfgs/ShapeNet55_models/dvae.yaml) trains ~196.6k iterations (300 epochs x 655 batches of
64 over ShapeNet-55's 41,952 training clouds). Its schedule, as fractions of that total, is kept:
- Gumbel temperature: cosine 1 -> 0.0625 over 100k iterations (51 % of training), then constant;
- KL weight: 0 for 10k iterations (5.1 %), then cosine 0 -> 0.1 over 100k (51 %), then constant;
- learning rate: linear warm-up from 1e-6 over 10 of 300 epochs (3.3 %), cosine down to 1e-6 at the end
  (timm CosineLRScheduler, stepped here per iteration instead of per epoch).
Soft Gumbel (hard=False) in training, as the official runner. AdamW, weight decay only on >= 2-D weights.

Resumable: `ckpt-last.pth` (official layout + optimizer, step, RNG state, recon EMA) is written atomically
every `ckpt_every_s` seconds (services/model/checkpoints.py). The batch at step i is a pure function of
(seed, i), and the torch RNG state (Gumbel noise) is restored, so a resumed run continues the same sequence.
A resume refuses another model config or run-defining setting (RUN_DEFINING), naming each with both values;
another --steps is allowed (warned on stderr: the schedules rescale), but not one below the step reached.
The run holds the output lock on <out>.
"""
from __future__ import annotations

import json
import math
import time
import dataclasses
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from sculptbot.runtime import config_types
from services.model.configs import MAX_THREADS
from sculptbot.runtime.files import remove_leftovers
from sculptbot.runtime.output_lock import OutputLock
from sculptbot.runtime.signals import DeferredStop
from services.model import corpus as corpus_mod
from services.model.checkpoints import (atomic_write, check_export_dest, check_finite, check_steps, load_checkpoint, refuse_changed,
                                        stderr_and_log, steps_changed, torch_save)
from services.model.device import pick_device
from services.model.dvae import PRESETS, DiscreteVAE, DVAEConfig, save_official
from services.model.geometry import chamfer_l1, chamfer_l2
from services.model.runlog import open_run_log

POINTBERT_ITERS = 196_600          # 300 epochs x 655 iterations
FRACTIONS = {"temp_steps": 100_000 / POINTBERT_ITERS, "kl_start": 10_000 / POINTBERT_ITERS,
             "kl_steps": 100_000 / POINTBERT_ITERS, "warmup": 10 / 300}
# The TrainConfig fields that define a run besides the model config: a resume with another value is refused.
# `steps` may change (warned); val_every only changes what is logged; the rest is the machine's.
RUN_DEFINING = ("batch", "lr", "min_lr", "weight_decay", "temp_start", "temp_end", "kl_target", "seed",
                "corpus_size", "heldout_size")
CKPT_KEYS = ("base_model", "config", "optimizer_state", "step", "train_config", "torch_rng")


@dataclass
class TrainConfig:
    preset: str = "cpu"
    steps: int = 3000
    batch: int = 16
    lr: float = 1e-3
    min_lr: float = 1e-6
    weight_decay: float = 5e-4
    temp_start: float = 1.0
    temp_end: float = 0.0625
    kl_target: float = 0.1
    seed: int = 0
    corpus_size: int = 12_000
    heldout_size: int = 200
    val_every: int = 500
    ckpt_every_s: float = 180.0
    threads: int = 1
    device: str = "auto"                               # auto | cpu | cuda[:N] (services/model/device.py)
    out: str = "out/tokenizer"
    overrides: dict = field(default_factory=dict)     # DVAEConfig field overrides

    def __post_init__(self):
        """Refuse what cannot train, naming it, before the corpus is made (`--steps 0`, `--preset nosuch`)."""
        if self.preset not in PRESETS:
            raise ValueError(f"preset must be one of {', '.join(PRESETS)}, got {self.preset!r}")
        if not isinstance(self.overrides, dict):
            raise ValueError(f"the model overrides (--model-json) must be a JSON object, got {self.overrides!r}")
        unknown = set(self.overrides) - {f.name for f in dataclasses.fields(DVAEConfig)}
        if unknown:
            raise ValueError(f"the model overrides (--model-json) name no DVAEConfig field: {sorted(unknown)} "
                             f"(fields: {', '.join(f.name for f in dataclasses.fields(DVAEConfig))})")
        config_types.finite(self)
        config_types.at_least(self, 1, "steps", "batch", "corpus_size", "heldout_size", "val_every", "threads")
        config_types.at_least(self, 0, "min_lr", "weight_decay", "kl_target", "seed")
        config_types.above(self, 0, "lr", "ckpt_every_s", "temp_start", "temp_end")
        config_types.at_most(self, MAX_THREADS, "threads")
        config_types.at_most(self, self.lr, "min_lr")
        if self.batch > self.corpus_size:   # a batch takes distinct shapes: numpy refused it after the corpus was made
            raise ValueError(f"batch must be at most the corpus size, {self.corpus_size} (a batch holds distinct "
                             f"shapes), got {self.batch}")
        try:
            model = DVAEConfig.from_dict({**PRESETS[self.preset].to_dict(), **self.overrides})
        except TypeError as exc:
            raise ValueError(f"the model overrides (--model-json): {exc}") from None
        if len(model.enc_hidden) != 3:
            raise ValueError(f"the model overrides (--model-json): enc_hidden takes 3 sizes, got {model.enc_hidden}")
        sizes = {f.name: getattr(model, f.name) for f in dataclasses.fields(DVAEConfig)}
        bad = {k: v for k, v in sizes.items() if not all(isinstance(x, int) and not isinstance(x, bool) and x >= 1
                                                          for x in (v if isinstance(v, tuple) else (v,)))}
        if bad:
            raise ValueError(f"the model's sizes (--model-json) must be whole numbers of at least 1: {bad}")


# ---- schedules (step -> value); pure functions of the step and the total, so resume is exact ----
def _cos(start: float, end: float, t: float) -> float:
    t = min(max(t, 0.0), 1.0)
    return end + (start - end) * (1 + math.cos(math.pi * t)) / 2


def temperature(cfg: TrainConfig, step: int) -> float:
    return _cos(cfg.temp_start, cfg.temp_end, step / (FRACTIONS["temp_steps"] * cfg.steps))


def kl_weight(cfg: TrainConfig, step: int) -> float:
    start = FRACTIONS["kl_start"] * cfg.steps
    if step < start:
        return 0.0
    return _cos(0.0, cfg.kl_target, (step - start) / (FRACTIONS["kl_steps"] * cfg.steps))


def learning_rate(cfg: TrainConfig, step: int) -> float:
    warm = max(1, round(FRACTIONS["warmup"] * cfg.steps))
    if step < warm:
        return cfg.min_lr + (cfg.lr - cfg.min_lr) * step / warm
    return _cos(cfg.lr, cfg.min_lr, step / cfg.steps)   # timm counts warm-up inside the cosine period


def param_groups(model: torch.nn.Module, weight_decay: float) -> list[dict]:
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        (no_decay if p.ndim == 1 or name.endswith(".bias") or "token" in name else decay).append(p)
    return [{"params": no_decay, "weight_decay": 0.0}, {"params": decay, "weight_decay": weight_decay}]


# ---- data ----
def load_or_make_corpus(path: Path, count: int, seed: int, log=print) -> np.ndarray:
    if path.exists():
        try:
            data = np.load(path, mmap_mode="r")
        except (ValueError, OSError, EOFError) as exc:   # cut short: made again (it is a function of the seed)
            log(f"warning: corpus {path} does not read ({exc}): making it again")
        else:
            if data.shape[0] >= count:
                return data[:count]
    log(f"generating {count} corpus shapes (seed {seed}) -> {path}")
    data = corpus_mod.make_corpus(count, seed)

    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:   # a file object: np.save would add ".npy" to the temp name
            np.save(f, data)
    atomic_write(path, write)
    return data


def random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.stack([corpus_mod.random_rotation(rng) for _ in range(n)]).astype(np.float32)


def batch_at(data: np.ndarray, cfg: TrainConfig, step: int) -> torch.Tensor:
    """Batch for a step: a function of (seed, step) only. Each cloud gets a fresh random rotation."""
    rng = np.random.default_rng([cfg.seed, step])
    idx = np.sort(rng.choice(len(data), cfg.batch, replace=False))
    pts = np.asarray(data[idx], dtype=np.float32) @ random_rotations(rng, cfg.batch).transpose(0, 2, 1)
    return torch.from_numpy(np.ascontiguousarray(pts))


@torch.no_grad()
def evaluate(model: DiscreteVAE, clouds: torch.Tensor, chunk: int = 8) -> dict[str, float]:
    """Deterministic (argmax) reconstruction error on unit-sphere clouds: CD-L1 and CD-L2 (pytorch3d).
    Small chunks: the Chamfer distance matrix is chunk x 2048 x 2048 floats."""
    was = model.training
    model.eval()
    l1, l2 = [], []
    for i in range(0, len(clouds), chunk):
        x = clouds[i:i + chunk]
        rec = model.reconstruct(x)
        l1.append(chamfer_l1(rec, x, reduce=False))
        l2.append(chamfer_l2(rec, x, reduce=False))
    model.train(was)
    return {"cd_l1": torch.cat(l1).mean().item(), "cd_l2": torch.cat(l2).mean().item()}


# ---- checkpoints ----
def save_checkpoint(path: Path, model, optimizer, cfg: TrainConfig, step: int, metrics: dict,
                    recon_ema: float | None = None) -> None:
    # The Gumbel noise comes from the model's device's generator: save that one too, for an exact resume.
    device = next(model.parameters()).device
    cuda_rng = torch.cuda.get_rng_state(device) if device.type == "cuda" else None
    atomic_write(path, lambda tmp: save_official(
        model, tmp, epoch=step, metrics=metrics, optimizer_state=optimizer.state_dict(), step=step,
        train_config=asdict(cfg), torch_rng=torch.get_rng_state(), cuda_rng=cuda_rng, recon_ema=recon_ema))


def check_resume(ckpt_path: Path, ckpt: dict, cfg: TrainConfig, model_cfg: DVAEConfig) -> None:
    """SystemExit naming every model-config field and run-defining setting that differs from the checkpoint's,
    or saying that the checkpoint is past --steps."""
    was_cfg = DVAEConfig.from_dict(ckpt["config"])
    if was_cfg != model_cfg:
        was, now = dataclasses.asdict(was_cfg), dataclasses.asdict(model_cfg)
        raise SystemExit(f"{ckpt_path} holds a different model config: " + ", ".join(
            f"{k} {was[k]!r} (now {now[k]!r})" for k in now if was[k] != now[k]) +
            " (--preset, --model-json); give the same to resume it, or another --out")
    refuse_changed(ckpt_path, ckpt["train_config"], asdict(cfg), RUN_DEFINING)
    check_steps(ckpt_path, int(ckpt["step"]), cfg.steps)


def train(cfg: TrainConfig, progress: bool = True, stop_at: int | None = None) -> Path:
    """Train to cfg.steps (or pause at `stop_at`), resuming from `<out>/ckpt-last.pth` if present. Holds
    <out>'s output lock throughout (OutputBusy if another job has it).
    `progress`: tqdm bars on stderr, else train.log's lines echoed to stdout; the command decides (a bar only
    on a terminal: sculptbot/apps/progress.py `wanted`, which services do not import)."""
    with OutputLock(str(cfg.out), "train tokenizer"):
        return _train(cfg, progress, stop_at)


def _train(cfg: TrainConfig, progress: bool, stop_at: int | None) -> Path:
    from tqdm import tqdm

    torch.set_num_threads(cfg.threads)
    device = pick_device(cfg.device)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    remove_leftovers(out, every=True)   # a killed run's half-written checkpoint (up to 330 MB each)
    log = open_run_log(out, progress)
    warn = stderr_and_log(log, progress)

    model_cfg = DVAEConfig.from_dict({**PRESETS[cfg.preset].to_dict(), **cfg.overrides})
    ckpt_path = out / "ckpt-last.pth"
    ckpt = None
    if ckpt_path.exists():   # checked before the corpus is made: a refused resume costs nothing
        ckpt = load_checkpoint(ckpt_path, "train tokenizer", CKPT_KEYS)
        check_resume(ckpt_path, ckpt, cfg, model_cfg)

    data = load_or_make_corpus(out / f"corpus_train_{cfg.corpus_size}_s{corpus_mod.TRAIN_SEED}.npy",
                               cfg.corpus_size, corpus_mod.TRAIN_SEED, log)
    heldout = torch.from_numpy(np.array(load_or_make_corpus(
        out / f"corpus_heldout_{cfg.heldout_size}_s{corpus_mod.HELDOUT_SEED}.npy",
        cfg.heldout_size, corpus_mod.HELDOUT_SEED, log)))[:64].to(device)

    torch.manual_seed(cfg.seed)
    model = DiscreteVAE(model_cfg).to(device)
    optimizer = torch.optim.AdamW(param_groups(model, cfg.weight_decay), lr=cfg.lr)
    step, metrics, ema = 0, {}, None
    if ckpt is not None:
        model.load_state_dict(ckpt["base_model"], strict=True)
        optimizer.load_state_dict(ckpt["optimizer_state"])
        torch.set_rng_state(ckpt["torch_rng"])
        if device.type == "cuda" and ckpt.get("cuda_rng") is not None:
            torch.cuda.set_rng_state(ckpt["cuda_rng"], device)
        step, metrics, ema = int(ckpt["step"]), dict(ckpt.get("metrics") or {}), ckpt.get("recon_ema")
        log(f"resumed from {ckpt_path} at step {step}")
        msg = steps_changed(int(ckpt["train_config"]["steps"]), cfg.steps, step)
        if msg:
            warn(msg)
    log(f"config {json.dumps(asdict(cfg))} model {json.dumps(model_cfg.to_dict())} "
        f"params {sum(p.numel() for p in model.parameters())} device {device}")

    model.train()
    last_ckpt = time.monotonic()
    bar = tqdm(total=cfg.steps, initial=step, disable=not progress, desc="tokenizer", dynamic_ncols=True)
    t0 = time.monotonic()
    end = cfg.steps if stop_at is None else min(stop_at, cfg.steps)
    if step >= end:   # the same command rerun after the run ended: the export is of the checkpoint as it is
        log(f"nothing to train: the checkpoint is at step {step} already (--steps {cfg.steps}"
            + (f", --stop-at {stop_at})" if stop_at is not None else ")"))
    # A stop signal is held to the end of the step and saved there (a step half done cannot be resumed).
    with DeferredStop() as stop:
        while step < end:
            lr, tau, beta = learning_rate(cfg, step), temperature(cfg, step), kl_weight(cfg, step)
            for g in optimizer.param_groups:
                g["lr"] = lr
            out_ = model(batch_at(data, cfg, step).to(device), temperature=tau, hard=False)
            recon, kl = model.get_loss(out_)
            loss = recon + beta * kl
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            step += 1
            ema = recon.item() if ema is None else 0.98 * ema + 0.02 * recon.item()
            bar.update(1)
            bar.set_postfix(recon=f"{ema * 1000:.2f}e-3", kl=f"{kl.item():.3f}", tau=f"{tau:.3f}")
            if step % 50 == 0:
                log(f"step {step} recon {recon.item():.5f} recon_ema {ema:.5f} kl {kl.item():.4f} "
                    f"tau {tau:.4f} kl_w {beta:.4f} lr {lr:.2e} s/step {(time.monotonic() - t0) / 50:.3f}")
                t0 = time.monotonic()
            if step % cfg.val_every == 0 or step == cfg.steps:
                metrics = {"step": step, **{f"heldout_{k}": v for k, v in evaluate(model, heldout).items()}}
                log(f"val {json.dumps(metrics)}")
            if time.monotonic() - last_ckpt > cfg.ckpt_every_s or step == end or stop.requested:
                save_checkpoint(ckpt_path, model, optimizer, cfg, step, metrics, ema)
                last_ckpt = time.monotonic()
            if stop.requested:
                log(f"stopped at step {step}: checkpoint saved, the same command resumes from it")
                stop.deliver()
    bar.close()
    log(f"{'done' if step >= cfg.steps else 'paused'} at step {step}")
    log.close()
    return ckpt_path


def export_weights(ckpt_path: Path, dest: Path) -> None:
    """Strip optimizer and RNG state: the shipped file is the official layout plus our config."""
    ckpt = load_checkpoint(ckpt_path, "train tokenizer", CKPT_KEYS + ("epoch", "metrics"))
    check_finite(ckpt["base_model"], str(ckpt_path), ckpt["step"])
    keep = {k: ckpt[k] for k in ("base_model", "epoch", "metrics", "config", "train_config", "step")}
    keep.update(optimizer=None, best_metrics={})
    dest.parent.mkdir(parents=True, exist_ok=True)
    with OutputLock(str(dest), "train tokenizer --export"):   # one export at a time: its leftovers are dead ones
        check_export_dest(dest, "tokenizer")   # again: a file may have come there during the training
        remove_leftovers(dest)   # an export a kill cut short (the weights folder is not the run's)
        torch_save(keep, dest)
