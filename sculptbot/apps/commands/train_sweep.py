"""`sculptbot train dynamics --sweep KEY=V1,V2 [--sweep ...] [--ray [ADDRESS]]`: a hyper-parameter sweep.

Every combination of the swept values is one training, in its own folder `<--out>/<KEY>=<V>,...` (so each
resumes from its own checkpoint: rerun the same command after an interruption). Without --ray they run here
one after another; with --ray each is a Ray task of `--threads` CPUs on the cluster (sculptbot/apps/
ray_pool.py says how to join one). Training is seeded and single-threaded by default, so where a run ran does
not change its result. Prints one line per run: its settings, steps and final loss (EMA).
"""
from __future__ import annotations

import dataclasses
import itertools
import json


def sweep_configs(base, sweeps: list[str]) -> list:
    """TrainConfigs for the product of `sweeps` ("lr=1e-3,3e-4"), each with its own out folder."""
    fields = {f.name: f for f in dataclasses.fields(base)}
    axes = []
    for item in sweeps:
        key, _, values = item.partition("=")
        key = key.replace("-", "_")
        if key not in fields or key in ("out", "data"):
            known = sorted(k for k in fields if k not in ("out", "data"))
            raise ValueError(f"--sweep {item!r}: {key!r} is not a training setting one can sweep ({', '.join(known)})")
        kind = type(getattr(base, key))
        try:
            parsed = [kind(v) for v in values.split(",") if v != ""]
        except ValueError:
            raise ValueError(f"--sweep {item!r}: values must be {kind.__name__}s") from None
        if not parsed:
            raise ValueError(f"--sweep {item!r}: no values")
        twice = sorted({str(v) for v in parsed if parsed.count(v) > 1})
        if twice:   # the same run twice, in one folder
            raise ValueError(f"--sweep {item!r}: {', '.join(twice)} given twice")
        if key in (a[0][0] for a in axes):
            raise ValueError(f"--sweep {item!r}: {key} is swept twice; give its values in one --sweep")
        axes.append([(key, v) for v in parsed])
    out, folders = [], {}
    for combo in itertools.product(*axes):
        # A value's "/" (a --tokenizer path) made folders in folders: each run's folder is one name.
        name = ",".join(f"{k}={str(v).replace('/', '_')}" for k, v in combo)
        if name in folders:
            raise ValueError(f"--sweep: the runs {folders[name]} and {dict(combo)} would share the folder "
                             f"{base.out}/{name}")
        folders[name] = dict(combo)
        out.append(dataclasses.replace(base, **dict(combo), out=f"{base.out}/{name}"))
    return out


def check_runs(configs: list, on_ray: bool) -> None:
    """Refuse, before the first run trains, what a later one would stop at: a --tokenizer that is not there,
    a device this machine lacks (on Ray the cluster's count: gpus_for), data that cannot give a run's --batch
    or --trajectories (check_data_fits)."""
    import os

    from services.model import dataset as ds
    from services.model.device import device_or_exit
    from services.model.train_dynamics import check_data_fits
    data = {}
    for cfg in configs:
        if cfg.tokenizer and not os.path.isfile(cfg.tokenizer):
            raise SystemExit(f"train dynamics: --sweep: tokenizer weights {cfg.tokenizer}: no such file")
        if not on_ray:
            device_or_exit(cfg.device, "train dynamics: --sweep")
        try:
            if cfg.data not in data:
                data[cfg.data] = ds.load(cfg.data)
            check_data_fits(cfg, data[cfg.data])
        except (ValueError, FileNotFoundError) as exc:
            raise SystemExit(f"train dynamics: --sweep: {cfg.out}: {exc}") from None


def train_one(cfg_dict: dict) -> dict:
    """One training (resumed if its checkpoint exists); runs in this process or in a Ray task."""
    import torch

    from services.model.train_dynamics import TrainConfig, train
    cfg = TrainConfig(**cfg_dict)
    ckpt = train(cfg, progress=False)
    state = torch.load(ckpt, map_location="cpu", weights_only=False)
    return {"out": cfg.out, "steps": int(state["step"]), "loss_ema": state["loss_ema"]}


def run_sweep(configs: list, ray_address: str | None) -> list[dict]:
    dicts = [dataclasses.asdict(c) for c in configs]
    if ray_address is None:
        return [train_one(d) for d in dicts]
    from sculptbot.apps.ray_pool import ray_session
    with ray_session(ray_address) as ray:
        task = ray.remote(train_one)
        return ray.get([task.options(num_cpus=d["threads"], num_gpus=gpus_for(d["device"], ray)).remote(d)
                        for d in dicts])


def gpus_for(device: str, ray) -> int:
    """GPUs a Ray task asks for: Ray hides the GPUs from a task that asks for none, so `cuda` needs one and
    `auto` takes one where the cluster has any."""
    cluster_gpus = ray.cluster_resources().get("GPU", 0)
    if device.startswith("cuda"):
        if cluster_gpus < 1:
            raise SystemExit(f"train dynamics --ray: --device {device}, but the Ray cluster has no GPU")
        return 1
    return 1 if device == "auto" and cluster_gpus >= 1 else 0


def cmd_sweep(base, sweeps: list[str], ray_address: str | None) -> int:
    configs = sweep_configs(base, sweeps)
    check_runs(configs, ray_address is not None)
    print(f"train dynamics: sweep of {len(configs)} runs under {base.out}"
          + (f" on Ray ({ray_address})" if ray_address else ""), flush=True)
    for result in run_sweep(configs, ray_address):
        print(json.dumps(result), flush=True)
    return 0
