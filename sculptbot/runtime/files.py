"""Files that must never be seen half-written, and their fingerprints.

atomic_write: the content goes to a hidden temporary file beside the destination, of a name no other writer
uses (`.NAME.<random><suffix>`, created exclusively with the umask's mode), is flushed to disk (fsync) and
then renamed over the destination (os.replace), and the rename itself is synced. A reader sees the old file
or the new one, never a part; a crash leaves at most the hidden temporary file, which the callers that care
(sculptbot/apps/dataset_file.py) recognise by its suffix. Checkpoints, datasets, the reachable-target file
and the arm's grasp ledger are all written this way.
"""
from __future__ import annotations

import hashlib
import os
import re
import secrets
from pathlib import Path
from typing import Callable


class FileWriteError(OSError):
    """A file that could not be written whole: the text names it, why, and the space left where it goes."""


def _write_failure(path: Path, exc: BaseException) -> FileWriteError:
    import shutil
    try:
        free = f"; {shutil.disk_usage(path.parent).free / 1e6:.1f} MB free there"
    except OSError:
        free = ""
    why = " ".join(str(exc).split())[:200] or type(exc).__name__
    full = getattr(exc, "errno", None) == 28 or "unexpected pos" in why   # torch's zip writer on a full disk
    return FileWriteError(f"{path}: could not be written ({type(exc).__name__}: {why})"
                          + (" — the disk is full" if full else "") + free + "; the previous file, if any, is kept")


def temp_path(path: str | Path, suffix: str = ".tmp") -> str:
    """A fresh hidden name beside `path`: `.NAME.<random><suffix>`."""
    folder, name = os.path.split(os.path.abspath(path))
    return os.path.join(folder, f".{name}.{secrets.token_hex(6)}{suffix}")


def remove_leftovers(path: str | Path, suffix: str = ".tmp", every: bool = False) -> None:
    """Delete the hidden temporary files of writes of `path` that were killed mid-way (temp_path's
    `.NAME.<12 hex><suffix>`); every=True: of any file in the folder `path`. Call it only holding the lock
    on the output (sculptbot/runtime/output_lock.py): a live writer's file would go too."""
    folder, name = (os.path.abspath(path), None) if every else os.path.split(os.path.abspath(path))
    ours = re.compile(rf"\.{'.+' if every else re.escape(name)}\.[0-9a-f]{{12}}{re.escape(suffix)}")
    if os.path.isdir(folder):
        for entry in os.listdir(folder):
            if ours.fullmatch(entry):
                try:
                    os.remove(os.path.join(folder, entry))
                except FileNotFoundError:
                    pass


def probe_writable(folder: str | Path) -> None:
    """Create and remove a hidden scratch file in `folder`: the OSError a later write there would raise, now,
    before any long work."""
    probe = temp_path(os.path.join(folder, "probe"), ".probe")
    os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
    os.remove(probe)


def make_writable_folder(folder: str | Path) -> None:
    """Make `folder` (and its parents) and probe it with a scratch file: the OSError a later write there would
    raise, now. Every tool that takes an output folder asks this before its work (datasets, sculpt, demo)."""
    os.makedirs(folder, exist_ok=True)
    probe_writable(folder)


def atomic_write(path: str | Path, write: Callable[[str], None], suffix: str = ".tmp") -> None:
    """`write(tmp)` writes the file's content to the path it is given; that file becomes `path` atomically.
    A symbolic link at `path` is followed: the file it points to is replaced, not the link (a dataset named
    through a link was written beside it, and the real file never grew)."""
    path = Path(os.path.realpath(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    while True:
        tmp = temp_path(path, suffix)
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))   # ours alone
            break
        except FileExistsError:
            continue
    try:
        write(tmp)
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)          # the data is on disk before the name points at it
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        if isinstance(exc, Exception) and not isinstance(exc, FileWriteError):
            raise _write_failure(path, exc) from exc
        raise
    try:   # and the rename itself
        fd = os.open(path.parent, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def file_sha256(path: str | Path) -> str:
    """The hex sha256 of a file's bytes, read in 1 MiB blocks (weights files are up to 20 MB)."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
