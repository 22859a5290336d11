"""The grasp dataset: loading `sculptbot collect random` files, rotation augmentation, split by trajectory.

File contract (.npz, robot frame, metres): states / next_states (T, 2048, 3) float32 fused clay clouds
before and after each grasp; actions (T, 5) float64 the EXECUTED [x, y, z, rz_deg, d]; requested (T, 5);
trajectory (T,) int32; step (T,) int32; gt_states / gt_next (T, 2048, 3) float32 the simulator's true
surface samples (evaluation only). A collection still running may leave a file we read as it is.

Augmentation (paper): 60 rotations of 6 degrees about the stage axis (0.6, 0), cloud and action alike:
x, y rotated, rz shifted by the angle and wrapped to [-90, 90) (the gripper is symmetric), z and d kept.
The split is over trajectories, never over transitions or rotated copies, so no rotation of a training
transition is ever tested on (the paper's 80/20 split over augmented copies leaked them).
"""
from __future__ import annotations

import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sculptbot.interfaces.action import ACTION_HIGH as ACTION_HI
from sculptbot.interfaces.action import ACTION_LOW as ACTION_LO  # networks see (a - LO) / (HI - LO)
from sculptbot.interfaces.action import in_range, wrap_yaw
from sculptbot.interfaces.cell import STAGE_CENTER as STAGE_XY
from sculptbot.interfaces.cell import STAGE_TOP  # noqa: F401

from services.model.configs import ROTATIONS  # noqa: E402
ROT_STEP_DEG = 6.0
CLOUD_KEYS = ("states", "next_states", "gt_states", "gt_next")
REQUIRED = ("states", "next_states", "actions", "trajectory")


@dataclass
class GraspData:
    states: np.ndarray          # (T, N, 3) float32
    next_states: np.ndarray
    actions: np.ndarray         # (T, 5) float64, executed
    trajectory: np.ndarray      # (T,) int
    step: np.ndarray
    gt_states: np.ndarray | None = None
    gt_next: np.ndarray | None = None
    source: str = ""

    def __len__(self) -> int:
        return len(self.actions)

    def subset(self, idx: np.ndarray) -> "GraspData":
        take = lambda a: None if a is None else a[idx]  # noqa: E731
        return GraspData(self.states[idx], self.next_states[idx], self.actions[idx], self.trajectory[idx],
                         self.step[idx], take(self.gt_states), take(self.gt_next), self.source)


MAX_COORDINATE_M = 5.0   # a cloud point further than this from the robot's base is not on its stage


def _why(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    if "allow_pickle" in text:   # numpy's advice to load it unsafely does not apply: a dataset is plain arrays
        return "it holds Python objects, not plain arrays"
    return text[:200]


def load(path: str | Path) -> GraspData:
    """Read a dataset file, or a folder of shard files (`collect random --shard-trajectories`: their
    transitions concatenated in file-name order; hidden files, such as a collection's temporary
    `.NAME.npz.<random>.part` rewrites, are not shards); arrays are checked for the contract's shapes and
    truncated to the shortest complete prefix (a collection appending while we read may have written some
    arrays further). Several datasets, comma-separated ("data/random_2k,data/onpolicy.npz"): their
    transitions concatenated in that order. Trajectory ids must not repeat across the datasets, nor across
    a folder's shards (a trajectory collected twice)."""
    def repeated(parts: list[GraspData], names: list[str]) -> list[tuple[int, str, str]]:
        """(trajectory id, first part's name, later part's name) for each id found in two of the parts."""
        first: dict[int, str] = {}
        repeats = []
        for part, name in zip(parts, names):
            for t in np.unique(part.trajectory).tolist():
                if t in first:
                    repeats.append((t, first[t], name))
                else:
                    first[t] = name
        return repeats

    if isinstance(path, str) and "," in path:
        names = [p for p in path.split(",") if p.strip()]
        if not names:
            raise ValueError(f"{path!r}: no dataset named (DATA or DATA,DATA,...)")
        parts = [load(p) for p in names]
        cat = lambda k: None if any(getattr(p, k) is None for p in parts) else np.concatenate(  # noqa: E731
            [getattr(p, k) for p in parts])
        repeats = repeated(parts, names)
        if repeats:
            ids = sorted({t for t, _, _ in repeats})
            raise ValueError(f"{path}: trajectory ids {ids[:5]} appear in more than one dataset (trajectory "
                             f"{repeats[0][0]} in {repeats[0][1]} and {repeats[0][2]}; collect the second with "
                             "--first-trajectory above the first's)")
        return GraspData(*(cat(k) for k in ("states", "next_states", "actions", "trajectory", "step",
                                            "gt_states", "gt_next")), source=str(path))
    if os.path.isdir(path):
        shards = [p for p in sorted(Path(path).glob("*.npz")) if not p.name.startswith(".")]
        if not shards:
            raise ValueError(f"{path}: a folder with no .npz dataset files")
        parts = [load(p) for p in shards]
        repeats = repeated(parts, [p.name for p in shards])
        if repeats:
            said = "; ".join(f"trajectory {t} in {a} and {b}" for t, a, b in repeats[:3])
            more = f" (and {len(repeats) - 3} more)" if len(repeats) > 3 else ""
            raise ValueError(f"{path}: shards repeat trajectories: {said}{more}. A trajectory was collected "
                             "twice (a resume with another --shard-trajectories?): keep one copy of each")
        cat = lambda k: None if any(getattr(p, k) is None for p in parts) else np.concatenate(  # noqa: E731
            [getattr(p, k) for p in parts])
        return GraspData(*(cat(k) for k in ("states", "next_states", "actions", "trajectory", "step",
                                            "gt_states", "gt_next")), source=str(path))
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: no such dataset (a .npz file or a folder of them)")
    if not os.path.isfile(path):
        raise ValueError(f"{path}: not a regular file (a .npz dataset or a folder of them)")
    try:
        f = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path}: not a readable .npz dataset ({_why(exc)})") from None
    if not hasattr(f, "files"):
        raise ValueError(f"{path}: a single .npy array, not an .npz dataset of arrays {list(REQUIRED)}")
    with f:
        missing = [k for k in REQUIRED if k not in f]
        if missing:
            raise ValueError(f"{path}: missing arrays {missing}")
        try:
            arrays = {k: f[k] for k in f.files}
        except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:  # a damaged member
            raise ValueError(f"{path}: an array does not read ({_why(exc)})") from None
    scalars = [k for k in (*REQUIRED, "step", "gt_states", "gt_next") if k in arrays and arrays[k].ndim == 0]
    if scalars:   # one value, not one per transition (len() of it raised a TypeError)
        raise ValueError(f"{path}: {', '.join(scalars)} must hold one entry per transition, not a single value")
    n = min(len(arrays[k]) for k in REQUIRED)
    if n == 0:
        raise ValueError(f"{path}: holds no transitions (its arrays {list(REQUIRED)} are empty)")
    for k in CLOUD_KEYS:
        if k in arrays and (arrays[k].ndim != 3 or arrays[k].shape[2] != 3):
            raise ValueError(f"{path}: {k} must be (T, N, 3), got {arrays[k].shape}")
    if arrays["actions"].ndim != 2 or arrays["actions"].shape[1] != 5:
        raise ValueError(f"{path}: actions must be (T, 5), got {arrays['actions'].shape}")
    for k in ("trajectory", "step"):   # ids: a float id was cut to an integer, a (T, 1) one mis-split
        if k in arrays and (arrays[k].ndim != 1 or not np.issubdtype(arrays[k].dtype, np.integer)):
            raise ValueError(f"{path}: {k} must be (T,) integers, got {arrays[k].dtype} of shape {arrays[k].shape}")
    gt = all(k in arrays for k in ("gt_states", "gt_next"))
    if gt:
        n = min(n, len(arrays["gt_states"]), len(arrays["gt_next"]))
    for k in (*CLOUD_KEYS, "actions"):
        if k not in arrays:
            continue
        values = arrays[k][:n]
        if not np.issubdtype(values.dtype, np.number) or not np.isfinite(values).all():
            bad = "not numbers" if not np.issubdtype(values.dtype, np.number) else \
                f"NaN or infinite values in {int((~np.isfinite(values)).any(axis=tuple(range(1, values.ndim))).sum())} of its {n} transitions"
            raise ValueError(f"{path}: {k} holds {bad}: training on it makes a model of NaNs")
        if k != "actions" and np.abs(values).max() > MAX_COORDINATE_M:
            raise ValueError(f"{path}: {k} has coordinates up to {np.abs(values).max():.4g}: clouds are in metres, in "
                             "the robot's base frame (the stage at about x 0.6, z 0.23); millimetres?")
    step = arrays.get("step", np.zeros(n, np.int32))
    return GraspData(arrays["states"][:n].astype(np.float32), arrays["next_states"][:n].astype(np.float32),
                     arrays["actions"][:n].astype(np.float64), arrays["trajectory"][:n].astype(np.int64),
                     np.asarray(step[:n], np.int64),
                     arrays["gt_states"][:n].astype(np.float32) if gt else None,
                     arrays["gt_next"][:n].astype(np.float32) if gt else None, source=str(path))


def split_by_trajectory(trajectory: np.ndarray, test_fraction: float = 0.2, seed: int = 0
                        ) -> tuple[np.ndarray, np.ndarray]:
    """(train, test) transition indices; whole trajectories go to one side. At least one trajectory is
    held out when there are two or more."""
    ids = np.unique(trajectory)
    rng = np.random.default_rng(seed)
    ids = ids[rng.permutation(len(ids))]
    n_test = int(round(test_fraction * len(ids)))
    n_test = min(max(n_test, 1 if len(ids) > 1 else 0), len(ids) - 1 if len(ids) > 1 else 0)
    test_ids = np.sort(ids[:n_test])
    is_test = np.isin(trajectory, test_ids)
    return np.flatnonzero(~is_test), np.flatnonzero(is_test)


# ---- rotation augmentation ----
wrap_rz = wrap_yaw  # the action's yaw wrapping (sculptbot/interfaces/action.py)


def rotate_points(points: np.ndarray, deg: float) -> np.ndarray:
    """Rotate (..., 3) points by deg about the vertical axis through the stage centre."""
    th = np.deg2rad(deg)
    c, s = np.cos(th), np.sin(th)
    out = np.array(points, copy=True)
    x, y = points[..., 0] - STAGE_XY[0], points[..., 1] - STAGE_XY[1]
    out[..., 0] = STAGE_XY[0] + c * x - s * y
    out[..., 1] = STAGE_XY[1] + s * x + c * y
    return out


def rotate_actions(actions: np.ndarray, deg: float) -> np.ndarray:
    out = np.array(actions, dtype=np.float64, copy=True)
    out[..., :3] = rotate_points(out[..., :3], deg)
    out[..., 3] = wrap_rz(out[..., 3] + deg)
    return out


def rotation_deg(k: int) -> float:
    """Angle of augmentation copy k (0 is the original)."""
    return (k % ROTATIONS) * ROT_STEP_DEG


def normalize_actions(actions) -> np.ndarray:
    return (np.asarray(actions, np.float64) - ACTION_LO) / (ACTION_HI - ACTION_LO)


def actions_in_range(actions: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """(B,) bool: inside the paper's ranges. z below the stage is allowed (the arm clamps it), as is the
    wrap point rz = 90 (the same yaw as -90)."""
    return in_range(actions, tol)


def random_actions(rng: np.random.Generator, n: int) -> np.ndarray:
    """Requested actions drawn uniformly from the paper's ranges (rz in [-90, 90))."""
    return ACTION_LO + rng.random((n, 5)) * (ACTION_HI - ACTION_LO)


def executed(requested: np.ndarray) -> np.ndarray:
    """What the arm executes: z raised to stage top + 1 mm, rz wrapped (DEVELOPERS.md)."""
    a = np.array(requested, np.float64, copy=True)
    a[..., 2] = np.maximum(a[..., 2], STAGE_TOP + 0.001)
    a[..., 3] = wrap_rz(a[..., 3])
    return a
