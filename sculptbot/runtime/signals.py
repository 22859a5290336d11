"""Stopping on SIGINT / SIGTERM without deadlocking.

Python runs a signal handler in the main thread between two bytecodes, possibly while that thread holds a
lock inside `threading`: Event.wait holds its Condition's lock on the way into and out of the wait. A handler
that takes the same lock (Event.set) then waits for itself forever. Measured: a `sculptbot record` stopped
by SIGTERM hung for good in Event.set, called from its handler while its main loop sat in stop.wait(0.5)
(tests/test_recorder.py failed once in a full run; the live process's stacks showed it). So the handler here
takes no lock: it writes a byte to a pipe, and a relay thread started beforehand calls the callback.

SIGHUP (the terminal closed, an ssh link dropped) stops as SIGTERM does: its default ended `up` with no
orderly stop and `record` with a cut file. A terminal that hung up answers every write with EIO, so a process
that goes on to stop cleanly would fail at its first line of output (`up`'s own, or a child's it relays; the
recorder `sculpt` stops with SIGINT after its terminal closed ended with status 1): on each stop signal,
stdout and stderr, where they are such a dead terminal, are pointed at /dev/null first
(detach_hung_up_terminal; tests/test_reliability_tour_audit.py).
"""
from __future__ import annotations

import errno
import os
import signal
import threading
from typing import Callable

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def detach_hung_up_terminal(fds=(1, 2)) -> list[int]:
    """Point each of `fds` that is a terminal which hung up (a write, even of nothing, fails with EIO) at
    /dev/null, so that what the process still writes is dropped rather than raised. Returns those fds. Safe in a
    signal handler: system calls only, no lock."""
    detached = []
    for fd in fds:
        try:
            os.write(fd, b"")
        except OSError as exc:
            if exc.errno != errno.EIO:
                continue   # closed (EBADF), a pipe whose reader left (EPIPE): not a hung-up terminal
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, fd)
            os.close(null)
            detached.append(fd)
    return detached


def on_stop_signal(callback: Callable[[], None], signals=STOP_SIGNALS) -> Callable[[], None]:
    """Call callback() on each of `signals`, in a relay thread (so it may take locks, block, or set Events).
    Call from the main thread, as signal.signal. Returns restore(): the previous handlers back, the relay
    thread ended (for in-process callers such as tests; a command that exits need not call it)."""
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)

    def relay() -> None:
        with os.fdopen(read_fd, "rb", buffering=0) as pipe:
            while pipe.read(1):   # b"" when restore() closes the write end
                callback()

    def handler(signum, frame) -> None:
        detach_hung_up_terminal()
        try:
            os.write(write_fd, b"s")
        except (BlockingIOError, OSError):   # thousands of signals not yet relayed, or restored: one is enough
            pass

    threading.Thread(target=relay, name="stop-signals", daemon=True).start()
    # SIGHUP ignored (`nohup sculptbot up &`) stays ignored: that is what the user asked of nohup.
    previous = {sig: signal.signal(sig, handler) for sig in signals
                if not (sig == signal.SIGHUP and signal.getsignal(sig) is signal.SIG_IGN)}

    def restore() -> None:
        for sig, old in previous.items():
            signal.signal(sig, signal.SIG_DFL if old is None else old)
        os.close(write_fd)

    return restore


class DeferredStop:
    """SIGINT / SIGTERM held until a loop reaches a point where stopping loses nothing: a trainer stopped by
    Ctrl-C or a session's end kept only its last timed checkpoint (minutes of steps, or all of a young run).

        with DeferredStop() as stop:
            while ...:
                one_step()
                if stop.requested:
                    save()
                    stop.deliver()   # the signal's own effect now: KeyboardInterrupt, the CLI's Terminated

    A second signal before deliver() is not held (a save that hangs can still be interrupted). Off the main
    thread, where no handler can be set, nothing is held."""

    def __init__(self, signals=STOP_SIGNALS):
        self.signals, self.requested, self._previous = signals, None, {}

    def __enter__(self) -> "DeferredStop":
        try:   # a signal ignored (SIGINT of a job started in the background with `&`) stays ignored
            self._previous = {sig: signal.signal(sig, self._hold) for sig in self.signals
                              if signal.getsignal(sig) is not signal.SIG_IGN}
        except ValueError:   # not the main thread
            self._previous = {}
        return self

    def _hold(self, signum, frame) -> None:
        detach_hung_up_terminal()
        if self.requested is not None:   # the second one: at once
            self._restore()
            self._act(signum, frame)
        self.requested = signum   # no lock taken in a handler (the module docstring)

    def deliver(self) -> None:
        """Act on the held signal as its previous handler would have, now."""
        signum, self.requested = self.requested, None
        self._restore()
        if signum is not None:
            self._act(signum, None)

    def _act(self, signum, frame) -> None:
        handler = self._previous.get(signum, signal.SIG_DFL)
        if callable(handler):
            handler(signum, frame)
        elif signum == signal.SIGINT and handler != signal.SIG_IGN:
            raise KeyboardInterrupt
        elif handler == signal.SIG_DFL:
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)

    def _restore(self) -> None:
        for sig, old in self._previous.items():
            signal.signal(sig, signal.SIG_DFL if old is None else old)

    def __exit__(self, *exc) -> None:
        self._restore()
