"""The files of the training jobs (`train tokenizer`, `train dynamics`): checkpoints and caches written
atomically, read back with errors that name the file, and the resume checks both jobs share.

Writing: sculptbot/runtime/files.py's atomic_write, so a reader sees the old file or the new one, never a
part; a crash leaves at most a hidden `.NAME.*.tmp`.
Reading: a file that torch cannot read (cut short, overwritten, not a checkpoint) is a CheckpointError
saying which file and how to go on; a cache that does not read is only a warning (the caller rebuilds it).
torch.load does not check the CRC32 that torch.save writes for each record of its zip (a flipped bit in a
tensor loaded silently: measured with torch 2.13), so zip_damage() checks them with Python's zipfile first.
Each job holds sculptbot/runtime/output_lock.py's lock on its output while it runs; a file several runs
share (a sweep's code cache) is written holding its own lock (shared_file).
"""
from __future__ import annotations

import sys
import zipfile
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterable

from sculptbot.runtime.files import atomic_write, remove_leftovers  # noqa: F401  (train_tokenizer writes with it too)
from sculptbot.runtime.output_lock import OutputLock

START_OVER = "move it away to start over, or give another --out"


class CheckpointError(ValueError):
    """A checkpoint that cannot be resumed from; the text names the file, what is wrong and what to do."""


def torch_save(obj, path: str | Path) -> None:
    import torch
    atomic_write(path, lambda tmp: torch.save(obj, tmp))


def check_finite(tensors: dict, what: str, step: int) -> None:
    """A CheckpointError when any tensor of `tensors` holds NaN or infinity: training diverged, and the
    weights would only make NaN predictions (an export refuses them rather than replace good weights)."""
    import torch
    bad = [k for k, v in tensors.items() if isinstance(v, torch.Tensor) and v.is_floating_point()
           and not bool(torch.isfinite(v).all())]
    if bad:
        raise CheckpointError(f"{what}: {len(bad)} of its tensors hold NaN or infinity at step {step} (e.g. {bad[0]}): "
                              "the training diverged; nothing exported. Train again with a lower --lr or --clip")


def load_error(exc: BaseException) -> str:
    """Why torch could not read a file, in one short line."""
    text = " ".join(str(exc).split()) or "no detail"
    if len(text) > 160 and ". " in text:   # torch's miniz errors go on with advice that does not apply
        text = text[:text.index(". ")]
    return f"{type(exc).__name__}: {text[:200]}"


def zip_damage(path: str | Path) -> str | None:
    """Which record of torch's zip file at `path` fails its CRC32 check, or None: all match, or the file is
    not a zip (torch's legacy format), or it was written without CRCs (torch.serialization.set_crc32_options:
    every record's CRC is 0). Reads the whole file once (0.15 s for 320 MB)."""
    try:
        with zipfile.ZipFile(path) as z:
            records = z.infolist()
            if not any(r.CRC for r in records if r.file_size):
                return None
            return z.testzip()
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError):
        return None   # torch.load says what is wrong with a file that is not a whole zip


def load_checkpoint(path: str | Path, job: str, required: Iterable[str]) -> dict:
    """The checkpoint at `path` as a dict with the `required` keys, or a CheckpointError naming the file."""
    import torch
    try:
        ck = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:   # torch's reasons range from "invalid literal for int()" to miniz's zip errors
        raise CheckpointError(f"{path}: not a readable {job} checkpoint ({load_error(exc)}): it was cut short or "
                              f"overwritten; {START_OVER}") from None
    bad = zip_damage(path)
    if bad:   # resuming would train on (or export) weights whose bits changed on the disk or in a copy
        raise CheckpointError(f"{path}: damaged {job} checkpoint (its record {bad} fails its CRC32 check: the "
                              f"file changed after it was written); restore a good copy, or {START_OVER}")
    missing = [k for k in required if not isinstance(ck, dict) or k not in ck]
    if missing:
        raise CheckpointError(f"{path}: not a {job} checkpoint (no {', '.join(missing)}); {START_OVER}")
    return ck


# What an --export file of each job holds (services/model/dynamics.py save_model; train_tokenizer.py export_weights,
# the official layout): a file of another kind at the --export path is not replaced.
WEIGHTS_KEYS = {"dynamics": ("predictor", "config", "centroids", "tokenizer", "tokenizer_config"),
                "tokenizer": ("base_model",)}


def check_export_dest(dest: str | Path, kind: str) -> None:
    """A CheckpointError when `dest` holds something an export of `kind` weights ("dynamics" or "tokenizer")
    must not replace: a file that is not weights of that kind (a dataset, the other model's weights, a
    training checkpoint, a report). No file, an empty one, or weights of the same kind (retraining in place)
    pass."""
    import torch
    path = Path(dest)
    if not path.is_file() or path.stat().st_size == 0:
        return
    try:
        obj = torch.load(path, map_location="cpu", weights_only=False)
    except Exception:   # a dataset, a report, weights cut short: whatever it is, it is not ours to replace
        why = "it does not read as torch weights"
    else:
        keys = WEIGHTS_KEYS[kind]
        if not isinstance(obj, dict):
            why = "it is not a weights file"
        elif "optimizer_state" in obj or ("optimizer" in obj and "predictor" in obj):
            why = "it is a training checkpoint (ckpt-last.pth), which a resume needs"
        elif all(k in obj for k in keys):
            return
        else:
            other = next((k for k, ks in WEIGHTS_KEYS.items() if k != kind and all(x in obj for x in ks)), None)
            why = f"it holds {other} weights" if other else f"it is not {kind} weights (no {', '.join(keys)})"
    raise CheckpointError(f"--export {dest}: {why}; an export would replace it. Give another --export path (or "
                          "move that file away)")


def load_cache(path: str | Path, check: Callable[[object], str | None], warn: Callable[[str], None]):
    """The cache at `path`, or None when there is none or it does not read / `check(obj)` names a fault
    (warned: the caller rebuilds it)."""
    import torch
    if not Path(path).exists():
        return None
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        warn(f"warning: cache {path} does not read ({load_error(exc)}): rebuilding it")
        return None
    bad = zip_damage(path)
    fault = f"is damaged (its record {bad} fails its CRC32 check)" if bad else check(obj)
    if fault:
        warn(f"warning: cache {path} {fault}: rebuilding it")
        return None
    return obj


@contextmanager
def shared_file(path: str | Path, log: Callable[[str], None]):
    """`with shared_file(cache, log):` read or write `cache`, a file runs on other outputs share (a sweep's
    runs side by side make the same code cache), holding its OutputLock: a second run waits for the first to
    finish writing it, and the hidden temp files of a write a kill cut short are removed (no live writer can
    own one)."""
    with OutputLock(str(path), "a run writing the cache", wait=log):
        remove_leftovers(path)
        yield


def stderr_and_log(log: Callable[[str], None], progress: bool) -> Callable[[str], None]:
    """A warning a person must see: on stderr, and in train.log (whose lines go to stdout without a bar)."""
    def warn(msg: str) -> None:
        log(msg)
        print(msg, file=sys.stderr, flush=True)
    return warn


def refuse_changed(ckpt_path: str | Path, was: dict, now: dict, keys: Iterable[str],
                   same: Callable[[str, object, object], bool] | None = None) -> None:
    """SystemExit naming each run-defining setting whose value differs from the checkpoint's, both values."""
    same = same or (lambda k, a, b: a == b)
    changed = {k: (was[k], now[k]) for k in keys if k in was and k in now and not same(k, was[k], now[k])}
    if changed:   # going on would train another model from this one's weights, or not fit them at all
        flags = " ".join(f"--{k.replace('_', '-')} {old}" for k, (old, _) in changed.items())
        raise SystemExit(f"{ckpt_path} was trained with " + ", ".join(
            f"{k} {old!r} (now {new!r})" for k, (old, new) in changed.items()) +
            f"; give the same flags ({flags}) to resume it, or another --out")


def check_steps(ckpt_path: str | Path, step: int, steps: int) -> None:
    """SystemExit when the checkpoint is past `steps`: nothing would be trained, and an export would be the
    model at its step, not at the --steps asked (it used to say "done" and export it)."""
    if step > steps:
        raise SystemExit(f"{ckpt_path} is at step {step}, past --steps {steps}: nothing would be trained. Give "
                         f"--steps {step} to keep (or export) it as it is, more to train on, or another --out")


def steps_changed(was_steps: int, steps: int, step: int) -> str | None:
    """The warning for a resume with another --steps (allowed: the schedules rescale), or None."""
    if was_steps == steps:
        return None
    more = "extending" if steps > was_steps else "shortening"
    return (f"warning: resuming a {was_steps}-step run at step {step} as {steps} steps ({more} it): the "
            f"schedules rescale from here on (not quite the run a straight {steps}-step training gives)")
