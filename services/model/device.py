"""Which torch device a model job runs on: `--device auto|cpu|cuda` (or `cuda:N`).

`auto` takes CUDA when torch sees a GPU, else the CPU. Training defaults to `auto` (speed); the model
service and `eval dynamics` default to `cpu`, because their replies and tables are compared byte for byte
against recordings and committed reports, and CUDA's scatter-adds (index_add_) are not deterministic.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

CHOICES = ("auto", "cpu", "cuda")


def is_cuda(name: str) -> bool:
    return name == "cuda" or (name.startswith("cuda:") and name[5:].isdigit())


def unavailable(name: str) -> str | None:
    """Why CUDA device `name` ('cuda' or 'cuda:N') cannot be used on this machine, saying what it has; None
    when it can. torch is imported here (seconds), so callers ask only for a CUDA name."""
    import torch
    if not torch.cuda.is_available():
        build = (f"torch {torch.__version__} is built without CUDA" if torch.version.cuda is None
                 else f"torch {torch.__version__}, built with CUDA {torch.version.cuda}, finds no GPU or driver")
        return f"torch sees no CUDA GPU here ({build}): this machine has its CPU only; use cpu or auto"
    index, count = int(name[5:]) if ":" in name else 0, torch.cuda.device_count()
    if index >= count:
        return f"this machine has {count} CUDA device(s): {', '.join(_described(torch, i) for i in range(count))}"
    return None


_PROBE = ("import sys\nfrom services.model.device import unavailable\n"
          "print(unavailable(sys.argv[1]) or '', end='')")


def unavailable_here(name: str) -> str | None:
    """unavailable(name), asked of a child Python where this process has not imported torch: `up` checks a
    CUDA model's device before it starts it, and a supervisor that imported torch for that would carry it
    for as long as the cell runs (a Python that imports torch 2.13 peaks at 219 MB resident: measured with
    resource.getrusage on this project's CPU host, 2026-12-25). None where the child cannot tell (no usable
    torch there): the model's start then says why."""
    if "torch" in sys.modules:
        return unavailable(name)
    root = str(Path(__file__).resolve().parents[2])   # this checkout's `services`, wherever `up` runs from
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, (root, os.environ.get("PYTHONPATH"))))}
    try:
        done = subprocess.run([sys.executable, "-c", _PROBE, name], capture_output=True, text=True, env=env,
                              timeout=120)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return (done.stdout or None) if done.returncode == 0 else None


def _described(torch, index: int) -> str:
    try:
        return f"cuda:{index} ({torch.cuda.get_device_name(index)})"
    except Exception:   # a driver that lists the device but will not name it: the index alone says enough
        return f"cuda:{index}"


def pick_device(name: str, what: str = "--device"):
    """'auto' | 'cpu' | 'cuda' | 'cuda:N' -> torch.device; a clear ValueError for anything else, or for CUDA
    asked of a machine where torch sees no GPU. `what` names the setting in the message."""
    import torch
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cpu":
        return torch.device("cpu")
    if is_cuda(name):
        problem = unavailable(name)
        if problem:
            raise ValueError(f"{what} {name}: {problem}")
        return torch.device(name)
    raise ValueError(f"{what} {name!r}: expected one of {', '.join(CHOICES)} or cuda:N")


def device_or_exit(name: str, command: str):
    """pick_device() for a command line: a bad or unavailable --device ends the command with its reason."""
    try:
        return pick_device(name)
    except ValueError as exc:
        raise SystemExit(f"{command}: {exc}") from None
