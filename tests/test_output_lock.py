"""One job per output (sculptbot/runtime/output_lock.py): a second job is refused naming the first, and a
killed holder leaves nothing locked."""
from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest

from sculptbot.runtime.output_lock import OutputBusy, OutputLock, lock_path

HOLD = """
import sys, time
from sculptbot.runtime.output_lock import OutputLock
with OutputLock(sys.argv[1], "collect random"):
    print("held", flush=True)
    time.sleep(60)
"""


def _holder(path):
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(path)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_second_job_on_the_same_output_is_refused_naming_the_first(tmp_path):
    out = tmp_path / "data.npz"
    proc = _holder(out)
    try:
        with pytest.raises(OutputBusy, match=rf"data.npz is being written by collect random \(pid {proc.pid}\)"):
            with OutputLock(str(out), "train"):
                pass
        with OutputLock(str(tmp_path / "other.npz"), "train"):   # another output: free
            pass
    finally:
        proc.kill()
        proc.wait()


def test_a_killed_holder_leaves_its_output_free(tmp_path):
    out = tmp_path / "run"
    proc = _holder(out)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.monotonic() + 5
    while True:
        try:
            with OutputLock(str(out), "resume"):
                break
        except OutputBusy:
            assert time.monotonic() < deadline
            time.sleep(0.05)
    assert lock_path(str(out) + "/") == str(tmp_path / ".run.lock")   # a folder given with its slash: the same lock


def test_a_link_to_the_output_or_a_folder_above_it_is_the_same_output(tmp_path):
    """Two trainers on one folder, one of them through a symbolic link, both ran and resumed from the same
    checkpoint; the lock now follows links. A full disk does not stop a job at its lock."""
    (tmp_path / "real").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "real")
    (tmp_path / "above").symlink_to(tmp_path)
    assert lock_path(str(tmp_path / "link")) == lock_path(str(tmp_path / "real"))
    assert lock_path(str(tmp_path / "above" / "real" / "ckpt")) == lock_path(str(tmp_path / "real" / "ckpt"))
    proc = _holder(tmp_path / "real")
    try:
        with pytest.raises(OutputBusy, match="is being written by collect random"):
            with OutputLock(str(tmp_path / "link"), "train"):
                pass
    finally:
        proc.kill()
        proc.wait()


def test_atomic_write_through_a_link_replaces_the_file_it_points_to(tmp_path):
    from sculptbot.runtime.files import atomic_write
    (tmp_path / "real.npz").write_bytes(b"old")
    (tmp_path / "link.npz").symlink_to(tmp_path / "real.npz")
    atomic_write(tmp_path / "link.npz", lambda tmp: open(tmp, "wb").write(b"new"))
    assert (tmp_path / "link.npz").is_symlink() and (tmp_path / "real.npz").read_bytes() == b"new"
