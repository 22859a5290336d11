"""A dataset file that grows one whole trajectory at a time (the collection's format, read by
services/model/dataset.py): what `sculptbot collect random` and `collect demo` write."""
from __future__ import annotations

import os
import tempfile
import threading
import zipfile

import numpy as np

FIELDS = ("states", "next_states", "actions", "requested", "trajectory", "step", "gt_states", "gt_next")


class DatasetFile:
    """Transitions in one .npz, appended a whole trajectory at a time (atomic rewrite), so it always holds
    complete trajectories only and a restart knows where to go on.

    Fixed-length trajectories (random data): a trajectory is done when it has `grasps` transitions.
    Variable-length ones (demonstrations, which stop when the planner does; `grasps=None`): add() is given a
    summary per trajectory, kept as `finished_<key>` arrays, and done() reads those."""

    def __init__(self, path: str, grasps: int | None, fields: tuple[str, ...] = FIELDS):
        self.path, self.grasps, self.fields = path, grasps, fields
        self.lock = threading.Lock()
        self.data = {k: [] for k in fields}
        self.finished: dict[str, list] = {}
        if os.path.exists(path):
            self._read_existing()

    def _read_existing(self) -> None:
        """Go on with the file at self.path, or a ValueError saying why it is not this collection's to extend
        (another kind of file, another kind of dataset, or trajectories of another length)."""
        path = self.path
        if not zipfile.is_zipfile(path):   # numpy would say "pickled data" of any other file
            raise ValueError(f"{path} exists and is not a dataset file (not an .npz archive); give another --out")
        with np.load(path, allow_pickle=False) as z:
            lacking = [k for k in self.fields if k not in z.files]
            if z.files and lacking:
                raise ValueError(f"{path} holds another kind of dataset (it lacks {', '.join(lacking)}); give "
                                 "another --out")
            for k in self.fields:
                if k in z.files:
                    self.data[k] = list(z[k])
            self.finished = {k[9:]: list(z[k]) for k in z.files if k.startswith("finished_")}
        if self.grasps is not None and "trajectory" in self.finished:
            raise ValueError(f"{path} holds demonstrations (trajectories that end where their planner stops), not "
                             "fixed-length ones; give another --out")
        if self.grasps is not None and self.data["trajectory"]:
            counts = set(np.unique(np.asarray(self.data["trajectory"]), return_counts=True)[1].tolist())
            if counts != {self.grasps}:
                raise ValueError(f"{path} holds trajectories of {sorted(counts)} grasps, not {self.grasps}: give "
                                 "the same --grasps to extend it, or another --out")
        if self.grasps is None and self.data["trajectory"] and "trajectory" not in self.finished:
            raise ValueError(f"{path} holds fixed-length (random) trajectories, not demonstrations; give another --out")

    def done(self) -> set[int]:
        with self.lock:
            if self.grasps is None:
                return {int(t) for t in self.finished.get("trajectory", [])}
            traj = np.asarray(self.data["trajectory"], dtype=np.int64)
            return {int(t) for t in np.unique(traj) if np.sum(traj == t) == self.grasps}

    def add(self, transitions: list[dict], summary: dict | None = None) -> None:
        with self.lock:
            for tr in transitions:
                for k in self.fields:
                    self.data[k].append(tr[k])
            for k, v in (summary or {}).items():
                self.finished.setdefault(k, []).append(v)
            arrays = {k: np.asarray(v) for k, v in self.data.items() if v}
            if arrays:
                order = np.lexsort((arrays["step"], arrays["trajectory"]))
                arrays = {k: v[order] for k, v in arrays.items()}
            finished = {k: np.asarray(v) for k, v in self.finished.items()}
            if "trajectory" in finished:   # in trajectory order, not the order workers finished them in
                order = np.argsort(finished["trajectory"], kind="stable")
                finished = {k: v[order] for k, v in finished.items()}
            arrays.update({f"finished_{k}": v for k, v in finished.items()})
            os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=os.path.dirname(os.path.abspath(self.path)), suffix=".npz")
            os.close(fd)
            np.savez_compressed(tmp, **arrays)
            os.replace(tmp, self.path)
