"""One job per output: a long job (collection, training, an experiment) holds an exclusive lock on its
output while it runs, so a second job started on the same file or folder is refused at once, naming the
first, instead of both resuming from the same checkpoint and one silently losing the other's work.

The lock is `flock` on a hidden file beside the output (`.NAME.lock`): the kernel releases it when the
holder exits, however it exits (SIGKILL included), so a killed job never leaves its output locked. The
file itself stays (removing it while another process waits on it would let two hold "the" lock).
tests/test_output_lock.py.
"""
from __future__ import annotations

import fcntl
import os
from typing import Callable


class OutputBusy(RuntimeError):
    """Another live job holds the output's lock (`holder`: its job and pid, as it wrote them)."""
    holder = "another process"


def lock_path(output: str) -> str:
    """The lock file of `output`, beside the file or folder it names: a symbolic link to the output, or to a
    folder above it, names the same lock (two jobs on one folder through a link resumed from one checkpoint)."""
    output = os.path.realpath(output.rstrip(os.sep) or os.sep)
    return os.path.join(os.path.dirname(output), f".{os.path.basename(output)}.lock")


class OutputLock:
    """`with OutputLock(path, "train dynamics"):` the job; raises OutputBusy if another job holds it, or with
    `wait` (a file jobs on other outputs share, such as a cache) says so through `wait(message)` and waits
    for the holder to finish."""

    def __init__(self, output: str, job: str = "a job", wait: Callable[[str], None] | None = None):
        self.output, self.job, self.path, self.wait = output, job, lock_path(output), wait
        self._fd: int | None = None

    def __enter__(self) -> "OutputLock":
        os.makedirs(os.path.dirname(self.path), exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "another process"
            if self.wait is not None:
                try:
                    self.wait(f"waiting for {holder} to finish writing {self.output}")
                    fcntl.flock(fd, fcntl.LOCK_EX)
                except BaseException:   # Ctrl-C while waiting: no descriptor left open
                    os.close(fd)
                    raise
                return self._hold(fd)
            os.close(fd)
            busy = OutputBusy(f"{self.output} is being written by {holder}: wait for it to end, or give another "
                              "output")
            busy.holder = holder
            raise busy from None
        return self._hold(fd)

    def _hold(self, fd: int) -> "OutputLock":
        try:   # who holds it, for the refusal above; the flock is the lock
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{self.job} (pid {os.getpid()})".encode(), 0)
        except OSError:   # a full disk: the job itself says so at its first write, naming its file
            pass
        self._fd = fd
        return self

    def __exit__(self, *exc) -> None:
        if self._fd is not None:
            os.ftruncate(self._fd, 0)
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None
