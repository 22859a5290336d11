"""The dynamics model's configurations, without torch: the command line builds its flags from these fields
(sculptbot/apps/commands/train.py), so `sculptbot train --help` does not load torch."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

from sculptbot.runtime import config_types

ROTATIONS = 60  # augmentation copies per transition (services/model/dataset.py)
WEIGHTS_DIR = Path(__file__).parent / "weights"
DEFAULT_WEIGHTS = WEIGHTS_DIR / "dynamics_approx.pt"


def resolve_weights(weights: str) -> Path:
    """The weights file a model config names, as an absolute path: "" is DEFAULT_WEIGHTS; a bare file name
    of a shipped file in services/model/weights/ is that file, so a launch file can name
    `dynamics_rim_w128.pt` whatever directory the cell starts in (a file of that name in the working
    directory does not shadow it); any other name is a path, taken as given. A name that is none of these
    is refused by name."""
    if not weights:
        return DEFAULT_WEIGHTS
    path = Path(weights)
    bare = path.name == weights
    if bare and (WEIGHTS_DIR / weights).is_file():
        return WEIGHTS_DIR / weights
    if path.is_file():
        return path.resolve()
    if path.is_dir():   # there, but not a file: say so, or a user looks for a typo in the name
        raise FileNotFoundError(f"model weights {weights!r}: no such file ({path} is a folder)")
    if not bare:
        raise FileNotFoundError(f"model weights {weights!r}: no such file")
    shipped = sorted(p.name for p in WEIGHTS_DIR.glob("dynamics_*.pt"))
    raise FileNotFoundError(f"model weights {weights!r}: no such file here, nor a shipped one in {WEIGHTS_DIR} "
                            f"(shipped: {', '.join(shipped)})")


@dataclass(frozen=True)
class DynamicsConfig:
    width: int = 48       # edge-conv width
    layers: int = 3
    hidden: int = 96      # head
    k: int = 4            # graph on the next centres, self included (the paper's k)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


MAX_THREADS = 256   # torch's thread pool with 100000 threads ends in a segmentation fault, not an error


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
        config_types.finite(self)
        config_types.at_least(self, 1, "steps", "batch", "rotations", "width", "layers", "hidden", "threads")
        config_types.at_least(self, 0, "trajectories", "min_lr", "whole_weight", "centre_weight", "seed", "split_seed")
        config_types.above(self, 0, "lr", "clip", "ckpt_every_s")
        config_types.at_most(self, MAX_THREADS, "threads")
        config_types.at_most(self, self.lr, "min_lr")   # the cosine schedule falls from lr to min_lr
