"""Which torch device a model job runs on: `--device auto|cpu|cuda` (or `cuda:N`).

`auto` takes CUDA when torch sees a GPU, else the CPU. Training defaults to `auto` (speed); the model
service and `eval dynamics` default to `cpu`, because their replies and tables are compared byte for byte
against recordings and committed reports, and CUDA's scatter-adds (index_add_) are not deterministic.
"""
from __future__ import annotations

CHOICES = ("auto", "cpu", "cuda")


def pick_device(name: str, what: str = "--device"):
    """'auto' | 'cpu' | 'cuda' | 'cuda:N' -> torch.device; a clear ValueError for anything else, or for CUDA
    asked of a machine where torch sees no GPU. `what` names the setting in the message."""
    import torch
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cpu":
        return torch.device("cpu")
    if name == "cuda" or (name.startswith("cuda:") and name[5:].isdigit()):
        if not torch.cuda.is_available():
            raise ValueError(f"{what} {name}: torch sees no CUDA GPU here (torch {torch.__version__}, "
                             f"built with CUDA {torch.version.cuda}); use cpu or auto")
        index = int(name[5:]) if ":" in name else 0
        if index >= torch.cuda.device_count():
            raise ValueError(f"{what} {name}: this machine has {torch.cuda.device_count()} CUDA device(s)")
        return torch.device(name)
    raise ValueError(f"{what} {name!r}: expected one of {', '.join(CHOICES)} or cuda:N")


def device_or_exit(name: str, command: str):
    """pick_device() for a command line: a bad or unavailable --device ends the command with its reason."""
    try:
        return pick_device(name)
    except ValueError as exc:
        raise SystemExit(f"{command}: {exc}") from None
