"""Stop signals never deadlock the process they stop (sculptbot/runtime/signals.py)."""
from __future__ import annotations

import os
import signal
import threading
import time

from sculptbot.runtime.signals import on_stop_signal


def test_a_stop_signal_while_the_main_thread_holds_the_events_lock_sets_it_once_released():
    """The moment a recorder hung for good: SIGTERM while its main thread held the lock of the Event its
    handler sets (Event.wait holds it on the way in and out). A handler calling Event.set there waits for
    itself; this one only writes to a pipe, and the relay thread sets the Event once the lock is free."""
    stop = threading.Event()
    restore = on_stop_signal(stop.set)
    try:
        with stop._cond:                       # as inside stop.wait(); the handler runs in this thread
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.3)                    # the handler has run (a lock-taking one would never return)
            assert not stop.is_set()           # the relay cannot set it while we hold the lock...
        assert stop.wait(10)                   # ...and does as soon as we let go
    finally:
        restore()
    assert signal.getsignal(signal.SIGTERM) is not None


def test_each_signal_calls_back_and_restore_puts_the_old_handlers_back():
    seen = threading.Semaphore(0)
    before = signal.getsignal(signal.SIGINT)
    restore = on_stop_signal(seen.release)
    try:
        for sig in (signal.SIGINT, signal.SIGTERM):
            os.kill(os.getpid(), sig)
            assert seen.acquire(timeout=10)
    finally:
        restore()
    assert signal.getsignal(signal.SIGINT) is before
