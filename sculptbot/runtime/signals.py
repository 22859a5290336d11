"""Stopping on SIGINT / SIGTERM without deadlocking.

Python runs a signal handler in the main thread between two bytecodes, possibly while that thread holds a
lock inside `threading`: Event.wait holds its Condition's lock on the way into and out of the wait. A handler
that takes the same lock (Event.set) then waits for itself forever. Measured: a `sculptbot record` stopped
by SIGTERM hung for good in Event.set, called from its handler while its main loop sat in stop.wait(0.5)
(tests/test_recorder.py failed once in a full run; the live process's stacks showed it). So the handler here
takes no lock: it writes a byte to a pipe, and a relay thread started beforehand calls the callback.
"""
from __future__ import annotations

import os
import signal
import threading
from typing import Callable

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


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
        try:
            os.write(write_fd, b"s")
        except (BlockingIOError, OSError):   # thousands of signals not yet relayed, or restored: one is enough
            pass

    threading.Thread(target=relay, name="stop-signals", daemon=True).start()
    previous = {sig: signal.signal(sig, handler) for sig in signals}

    def restore() -> None:
        for sig, old in previous.items():
            signal.signal(sig, signal.SIG_DFL if old is None else old)
        os.close(write_fd)

    return restore
