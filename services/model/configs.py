"""The dynamics model's configurations, without torch: the command line builds its flags from these fields
(sculptbot/apps/commands/train.py), so `sculptbot train --help` does not load torch."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from sculptbot.runtime import config_types

ROTATIONS = 60  # augmentation copies per transition (services/model/dataset.py)


@dataclass(frozen=True)
class DynamicsConfig:
    width: int = 48       # edge-conv width
    layers: int = 3
    hidden: int = 96      # head
    k: int = 4            # graph on the next centres, self included (the paper's k)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class TrainConfig:
    data: str = "data/random.npz"
    trajectories: int = 0               # > 0: only the file's first this many trajectories (data-size curves)
    centroids: str = "approximator"     # next centres in training: "approximator" or "gt" (teacher forcing)
    steps: int = 2500
    batch: int = 16
    lr: float = 1e-3
    min_lr: float = 1e-5
    clip: float = 20.0                  # the paper's gradient clip
    whole_weight: float = 1.0           # whole-cloud CD-L1 term (0: the paper's patch loss only)
    centre_weight: float = 1.0          # corrected centres vs the true next centres
    seed: int = 0
    split_seed: int = 0
    test_fraction: float = 0.2
    rotations: int = ROTATIONS
    width: int = DynamicsConfig.width
    layers: int = DynamicsConfig.layers
    hidden: int = DynamicsConfig.hidden
    tokenizer: str = ""                 # default: the committed tokenizer, else the pretraining checkpoint
    ckpt_every_s: float = 120.0
    threads: int = 1
    device: str = "auto"                # auto | cpu | cuda[:N] (services/model/device.py)
    out: str = "out/dynamics/approximator"

    def __post_init__(self):
        """Refuse what cannot train, naming it, before any data is read (`train dynamics --steps 0`, ...)."""
        if self.centroids not in ("approximator", "gt"):
            raise ValueError(f"centroids must be approximator or gt, got {self.centroids!r}")
        if not 0 < self.test_fraction < 1:
            raise ValueError(f"test_fraction must be in (0, 1), got {self.test_fraction}")
        config_types.at_least(self, 1, "steps", "batch", "rotations", "width", "layers", "hidden", "threads")
        config_types.at_least(self, 0, "trajectories", "min_lr", "whole_weight", "centre_weight")
        config_types.above(self, 0, "lr", "clip", "ckpt_every_s")
