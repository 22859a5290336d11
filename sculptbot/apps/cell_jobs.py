"""A job of the cell pools (sculptbot/apps/cell_pool.py, sculptbot/apps/ray_pool.py): a "module:function"
called as fn(cell, job) -> dict, whose failure becomes a result instead of ending the pool."""
from __future__ import annotations

import importlib
import traceback

TRIES = 2   # runs of a job whose worker (cell_pool) or actor (ray_pool) died under it, before it is given up
LOCAL_CELL = "sculptbot.apps.local_cell:LocalCell"   # the cell a worker builds ("module:class"; tests give a light one)


def notice(line: str) -> None:
    """A line on stderr above a progress bar if the caller shows one (sculptbot/apps/progress.py)."""
    import sys

    from tqdm import tqdm
    tqdm.write(line, file=sys.stderr)


def resolve_job(spec: str):
    module, name = spec.split(":")
    return getattr(importlib.import_module(module), name)


def run_job(fn, cell, job: dict):
    """(job, result); an exception gives {"error", "traceback"}: the pool goes on, the caller records it."""
    try:
        return job, fn(cell, job)
    except Exception as exc:
        return job, {"error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc(limit=5)}


def describe_job(job: dict) -> str:
    """A job in a line about it: its trajectory (collect, with its target for demos), or its target, method
    and seed (eval sculpt)."""
    if "trajectory" in job:
        return f"trajectory {job['trajectory']}" + (f" ({job['target']})" if "target" in job else "")
    return ", ".join(f"{k} {job[k]}" for k in ("target", "method", "seed") if k in job) or "a job"
