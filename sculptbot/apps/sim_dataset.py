"""A grasp dataset from the clay simulator alone (no cameras, no bus), in the collection's file format
(services/model/dataset.py reads it): `python -m sculptbot.apps.sim_dataset PATH`."""
from __future__ import annotations

import json
import sys
import zipfile
from pathlib import Path

import numpy as np

from sculptbot.runtime.files import atomic_write, remove_leftovers
from sculptbot.runtime.output_lock import OutputBusy, OutputLock
from services.model.dataset import executed, random_actions


def _savez(path: str, arrays: dict) -> None:
    with open(path, "wb") as fh:   # a file, not a name: numpy would add ".npz" to the temporary's
        np.savez(fh, **arrays)


def _check_resumable(path: Path, settings: dict, keys: tuple[str, ...]) -> None:
    """A ValueError, in this tool's own flags, unless `path` is a dataset this tool made with `settings` (a
    resume; collect's check_existing words its refusals in collect's flags, --grasps and --out)."""
    from sculptbot.apps.dataset_file import DAMAGED_NPZ, SETTINGS_KEY
    if not zipfile.is_zipfile(path):
        raise ValueError(f"{path} exists and is not a dataset file (not an .npz archive): give another path")
    try:
        with np.load(path, allow_pickle=False) as f:
            lacking = [k for k in keys if k not in f.files]
            try:
                stored = json.loads(str(f[SETTINGS_KEY])) if SETTINGS_KEY in f.files else None
            except ValueError:
                stored = "unreadable"
    except DAMAGED_NPZ as exc:   # a copy cut short (its directory is gone), a member that fails its CRC
        raise ValueError(f"{path} is damaged ({exc}): give another path") from None
    if lacking:
        raise ValueError(f"{path} holds another kind of dataset (it lacks {', '.join(lacking)}): give another path")
    if stored != settings:
        made = ("no settings recorded (another tool's, or an older sim_dataset's)" if stored is None
                else f"settings {stored}")
        raise ValueError(f"{path} was made with {made}, not this run's {settings}: give its --seed and --steps "
                         "to extend it, or another path")


def make_sim_dataset(path: str | Path, trajectories: int, steps: int, seed: int = 0, points: int = 2048,
                     log=print) -> Path:
    """Random grasps from the start shape with ClaySim (fast fidelity, one thread), written in the
    collection's format. states are one surface sampling and gt_* another (no fusion, no camera noise):
    a stand-in for `sculptbot collect random`. Resumable: finished trajectories in `path` are kept.
    One run per file (OutputBusy: two resumed from one file and each rewrote it with its own trajectories),
    and the temporary files of rewrites a kill cut short are removed (they piled up beside the file)."""
    path = Path(path)
    with OutputLock(str(path), "sim_dataset"):
        remove_leftovers(path)
        return _make(path, trajectories, steps, seed, points, log)


def _make(path: Path, trajectories: int, steps: int, seed: int, points: int, log) -> Path:
    from services.world.clay import ClaySim

    from sculptbot.apps.dataset_file import DAMAGED_NPZ, FIELDS as keys, SETTINGS_KEY
    settings = {"tool": "sim_dataset", "seed": seed, "steps": steps, "points": points}
    data = {k: [] for k in keys}
    if path.exists():   # a resume: only this tool's file made with these settings (another --steps mixed lengths)
        _check_resumable(path, settings, keys)
        try:
            with np.load(path, allow_pickle=False) as f:
                data = {k: list(f[k]) for k in keys}   # every key there (_check_resumable)
        except DAMAGED_NPZ as exc:   # an array fails its CRC
            raise ValueError(f"{path} is damaged ({exc}): give another path") from None
    done = set(int(t) for t in data["trajectory"])
    sim = ClaySim(fidelity="fast", threads=1)
    for t in range(trajectories):
        if t in done:
            continue
        rng = np.random.default_rng([seed, t])
        sim.reset()
        before = sim.surface_points(points, seed=2 * (t * 1000))
        gt_before = sim.surface_points(points, seed=2 * (t * 1000) + 1)
        for s, req in enumerate(random_actions(rng, steps)):
            act = executed(req)
            info = sim.grasp(act)
            if not info["finite"]:
                raise RuntimeError(f"clay sim diverged at trajectory {t} step {s}")
            after = sim.surface_points(points, seed=2 * (t * 1000 + s + 1))
            gt_after = sim.surface_points(points, seed=2 * (t * 1000 + s + 1) + 1)
            for k, v in zip(keys, (before, after, act, req, t, s, gt_before, gt_after)):
                data[k].append(v)
            before, gt_before = after, gt_after
        arrays = {k: np.asarray(v, dtype=np.int32 if k in ("trajectory", "step") else None) for k, v in data.items()}
        arrays[SETTINGS_KEY] = np.asarray(json.dumps(settings, sort_keys=True))
        atomic_write(path, lambda tmp, arrays=arrays: _savez(tmp, arrays))
        log(f"trajectory {t + 1}/{trajectories}: {len(data['actions'])} transitions -> {path}")
    return path


if __name__ == "__main__":
    import argparse

    p = argparse.ArgumentParser(description="make a ClaySim-only grasp dataset in the collection format")
    p.add_argument("path")
    p.add_argument("--trajectories", type=int, default=15)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    try:
        make_sim_dataset(a.path, a.trajectories, a.steps, a.seed)
    except (ValueError, OutputBusy) as exc:   # not this dataset to extend (_check_resumable says why), or in use
        print(f"sim_dataset: error: {exc}", file=sys.stderr)   # bad input: exit 2, as the CLI's errors
        raise SystemExit(2) from None
