"""A dataset file that grows one whole trajectory at a time (the collection's format, read by
services/model/dataset.py): what `sculptbot collect random` and `collect demo` write.

Besides the transitions, the file keeps the settings that made them (`collection_settings`, a JSON text:
seed, sampler, fidelity, ...; not the number of trajectories, which a resume extends), and a resume with
other settings is refused naming each one that differs, so one file never mixes two collections. A file
written before collections recorded their settings is not resumed either (its trajectories' settings cannot
be checked); it still loads for training. Each rewrite goes to a hidden `.NAME.<random>.part` beside the file
(never a name a dataset folder's reader takes for a shard) and replaces the file when complete."""
from __future__ import annotations

import json
import os
import threading
import zipfile
import zlib

import numpy as np

from sculptbot.runtime import files

FIELDS = ("states", "next_states", "actions", "requested", "trajectory", "step", "gt_states", "gt_next")
SETTINGS_KEY = "collection_settings"   # the run-defining settings, a 0-d JSON string array
TEMP_SUFFIX = ".part"
# What np.load raises on an .npz that is damaged: a cut copy, a member whose CRC fails (bit rot, a bad copy),
# a member that does not inflate or parse.
DAMAGED_NPZ = (zipfile.BadZipFile, zlib.error, ValueError, OSError, EOFError)


def check_writable(path: str, folder: bool = False) -> None:
    """Make the folder `path` goes in (or, with folder=True, `path` itself) and write a scratch file there,
    before any work: a ValueError naming the folder if it cannot be written."""
    where = os.path.abspath(path) if folder else os.path.dirname(os.path.abspath(path))
    if os.path.exists(where) and not os.path.isdir(where):
        raise ValueError(f"{where} exists and is not a folder; give another --out")
    try:
        files.make_writable_folder(where)
    except OSError as exc:
        raise ValueError(f"cannot write the dataset into {where} ({exc.strerror or exc}); give a writable --out") \
            from None


def _normal(settings: dict) -> dict:
    return json.loads(json.dumps(settings, sort_keys=True))


def _flag(key: str) -> str:
    """The flag a setting comes from: `weights_sha256` is the --weights file's content (collect demo)."""
    if key.endswith("_sha256"):
        return f"--{key[:-len('_sha256')].replace('_', '-')} (its sha256)"
    return f"--{key.replace('_', '-')}"


def _shown(value, key: str = "") -> str:
    if key.endswith("_sha256") and isinstance(value, str):   # each member of an ensemble "a+b", shortened
        return "+".join(part[:12] for part in value.split("+"))
    if isinstance(value, bool):
        return "on" if value else "off"
    if value is None:
        return "none"
    return json.dumps(value, sort_keys=True) if isinstance(value, (dict, list)) else str(value)


def settings_differ(path: str, stored: dict, wanted: dict) -> str | None:
    """None if the run's settings are the file's, else a message naming each differing one with both values."""
    stored, wanted = _normal(stored), _normal(wanted)
    missing = object()
    diffs = [f"{_flag(k)} {_shown(stored.get(k), k)} in the file, {_shown(wanted.get(k), k)} now"
             for k in sorted(set(stored) | set(wanted)) if stored.get(k, missing) != wanted.get(k, missing)]
    if not diffs:
        return None
    hashed = [k for k in set(stored) | set(wanted) if k.endswith("_sha256") and stored.get(k) != wanted.get(k)]
    content = (f" ({', '.join(_flag(k).split(' ')[0] for k in sorted(hashed))}: the file's content changed since "
               "the collection, retrained in place? put that file back)") if hashed else ""
    return (f"{path} was collected with other settings: {'; '.join(diffs)}. Give the file's settings to extend "
            f"it{content}, or another --out")


def check_existing(path: str, grasps: int | None, fields: tuple[str, ...] = FIELDS,
                   settings: dict | None = None) -> dict | None:
    """The stored settings of the dataset file at `path`, or a ValueError saying why it is not this
    collection's to extend: another kind of file or dataset, trajectories of another length, or (with
    `settings`, the run's) other settings, or none recorded. Reads only the small arrays."""
    if os.path.isdir(path):   # is_zipfile says False: "is not a dataset file (not an .npz archive)" of a folder
        shards = any(n.startswith("shard-") and n.endswith(".npz") for n in os.listdir(path))
        raise ValueError(f"{path} is a folder, not a dataset file; give a file's path as --out"
                         + (" (it holds shards: give the --shard-trajectories it was collected with, and "
                            "--in-process)" if shards else ""))
    if not zipfile.is_zipfile(path):   # numpy would say "pickled data" of any other file
        raise ValueError(f"{path} exists and is not a dataset file (not an .npz archive); give another --out")
    try:   # a small array whose CRC fails (bit rot, a bad copy) said "Bad CRC-32 for file 'trajectory.npy'"
        with np.load(path, allow_pickle=False) as z:
            lacking = [k for k in fields if k not in z.files] if z.files else []
            if not lacking:   # another kind of file is said so below, whatever its arrays hold
                trajectory = z["trajectory"] if "trajectory" in z.files else np.zeros(0, np.int64)
                demos = "finished_trajectory" in z.files
                has_any = len(trajectory) > 0 or (demos and len(z["finished_trajectory"]) > 0)
                settings_text = str(z[SETTINGS_KEY]) if SETTINGS_KEY in z.files else None
    except DAMAGED_NPZ as exc:   # as _read_existing says it
        raise ValueError(f"{path} is damaged ({type(exc).__name__}: {exc}): move it away to collect afresh, or "
                         "give another --out") from None
    if lacking:
        raise ValueError(f"{path} holds another kind of dataset (it lacks {', '.join(lacking)}); give "
                         "another --out")
    try:
        stored = json.loads(settings_text) if settings_text is not None else None
    except ValueError:
        raise ValueError(f"{path}: its {SETTINGS_KEY} is not JSON; give another --out") from None
    if grasps is not None and demos:
        raise ValueError(f"{path} holds demonstrations (trajectories that end where their planner stops), not "
                         "fixed-length ones; give another --out")
    if grasps is not None and len(trajectory):
        counts = set(np.unique(np.asarray(trajectory), return_counts=True)[1].tolist())
        if counts != {grasps}:
            raise ValueError(f"{path} holds trajectories of {sorted(counts)} grasps, not {grasps}: give "
                             "the same --grasps to extend it, or another --out")
    if grasps is None and len(trajectory) and not demos:
        raise ValueError(f"{path} holds fixed-length (random) trajectories, not demonstrations; give another --out")
    if settings is not None and has_any:
        if stored is None:
            raise ValueError(f"{path} was written before collections recorded their settings, so this run's "
                             "cannot be checked against its trajectories'; collect into another --out, with "
                             "--first-trajectory past its last trajectory so the ids stay unique, and train on "
                             "both comma-joined (--data OLD,NEW; the old file still loads)")
        differ = settings_differ(path, stored, settings)
        if differ:
            raise ValueError(differ)
    return stored


class DatasetFile:
    """Transitions in one .npz, appended a whole trajectory at a time (atomic rewrite), so it always holds
    complete trajectories only and a restart knows where to go on.

    Fixed-length trajectories (random data): a trajectory is done when it has `grasps` transitions.
    Variable-length ones (demonstrations, which stop when the planner does; `grasps=None`): add() is given a
    summary per trajectory, kept as `finished_<key>` arrays, and done() reads those.
    `settings` (JSON-able): the run's settings, stored in the file; an existing file made with others is
    refused (check_existing). Without them the file's own are kept."""

    def __init__(self, path: str, grasps: int | None, fields: tuple[str, ...] = FIELDS,
                 settings: dict | None = None):
        self.path, self.grasps, self.fields = path, grasps, fields
        self.settings = None if settings is None else _normal(settings)
        self.lock = threading.Lock()
        self.data = {k: [] for k in fields}
        self.finished: dict[str, list] = {}
        if os.path.exists(path):
            self._read_existing()

    def _read_existing(self) -> None:
        """Go on with the file at self.path, or a ValueError saying why it is not this collection's to extend."""
        stored = check_existing(self.path, self.grasps, self.fields, self.settings)
        if self.settings is None:
            self.settings = stored
        try:
            with np.load(self.path, allow_pickle=False) as z:
                for k in self.fields:
                    if k in z.files:
                        self.data[k] = list(z[k])
                self.finished = {k[9:]: list(z[k]) for k in z.files if k.startswith("finished_")}
        except DAMAGED_NPZ as exc:   # a damaged member
            raise ValueError(f"{self.path} is damaged ({type(exc).__name__}: {exc}): move it away to collect "
                             "afresh, or give another --out") from None

    def remove_leftovers(self) -> None:
        """Delete the temporary files of rewrites that were killed (`.NAME.*.part`); call it holding the
        output's lock only."""
        files.remove_leftovers(self.path, TEMP_SUFFIX)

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
            if self.settings is not None:
                arrays[SETTINGS_KEY] = np.asarray(json.dumps(self.settings, sort_keys=True))
            self._write(arrays)

    def _write(self, arrays: dict[str, np.ndarray]) -> None:
        """The whole file, atomically (sculptbot/runtime/files.py), through a hidden `.NAME.<random>.part`."""
        def write(tmp: str) -> None:
            with open(tmp, "wb") as fh:
                np.savez_compressed(fh, **arrays)
        files.atomic_write(self.path, write, TEMP_SUFFIX)
