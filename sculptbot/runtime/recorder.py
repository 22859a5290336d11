"""`sculptbot record`: every message under the robot's namespace into one MCAP file.

The recorder must never slow a publisher: zenoh's callback only stamps the receive time and appends to the
recorder's own queue, bounded by bytes. A writer thread drains it into the file (see recordings.py for the
layout). When the queue is full the message is dropped and counted; drops are logged while running, stored
in the file's metadata and printed at exit. The writer flushes (closes the MCAP chunk and hands it to the OS)
every half flush interval, so after a kill -9 everything received more than one interval earlier is in the
file, readable by `recordings recover`.
"""
from __future__ import annotations

import collections
import logging
import os
import queue
import socket
import threading
import time
from typing import Callable

from sculptbot.runtime import recordings
from sculptbot.runtime.bus import HEARTBEAT, INFO, Bus
from sculptbot.runtime.messages import MessageError, decode, peek_schema
from sculptbot.runtime.schemas import ServiceInfo

log = logging.getLogger("sculptbot.recorder")
MAX_FLUSH_INTERVAL_S = 1.0


class ByteQueue:
    """FIFO of (topic, payload, receive_ns) bounded by total payload bytes; put never blocks."""

    def __init__(self, max_bytes: int):
        self.max_bytes = max_bytes
        self._items: collections.deque = collections.deque()
        self._bytes = 0
        self._cv = threading.Condition()
        self.received = self.dropped = self.dropped_bytes = self.peak_bytes = 0

    def put(self, topic: str, payload: bytes) -> bool:
        n = len(payload)
        with self._cv:
            # Stamped under the lock that orders the queue: file order is then log-time order.
            now = time.time_ns()
            self.received += 1
            if self._bytes + n > self.max_bytes:
                self.dropped += 1
                self.dropped_bytes += n
                return False
            self._items.append((topic, payload, now))
            self._bytes += n
            self.peak_bytes = max(self.peak_bytes, self._bytes)
            self._cv.notify()
            return True

    def get(self, timeout: float):
        with self._cv:
            if not self._items:
                self._cv.wait(timeout)
                if not self._items:
                    return None
            item = self._items.popleft()
            self._bytes -= len(item[1])
            return item

    def wake(self) -> None:
        with self._cv:
            self._cv.notify_all()

    def __len__(self) -> int:
        return len(self._items)


class Recorder:
    """Subscribe, queue, write. start() then stop(); stop() returns the final counts."""

    def __init__(self, bus: Bus, path: str, topics: list[str] | None = None, flush_interval_s: float = 1.0,
                 max_queue_bytes: int = 256 << 20, info_timeout_s: float = 2.0, derive: Callable | None = None,
                 compression: str = "zstd"):
        """derive(topic, payload, log_time) -> [(topic, schema, message_encoding, data, log_time)]: more records
        made from each one written (the viewable channels of `record --viewable`), on the writer thread, after
        the exact one; a derive that fails costs only its own records (counted in stats()["derive_failed"])."""
        if not 0 < flush_interval_s <= MAX_FLUSH_INTERVAL_S:
            raise ValueError(f"flush interval must be in (0, {MAX_FLUSH_INTERVAL_S}] s, got {flush_interval_s}")
        self.bus, self.path = bus, path
        # ServiceInfo is always recorded: without it a recording cannot be re-executed or explained.
        self.topics = list(topics) if topics else ["**"]
        if topics and not recordings.TopicFilter(self.topics)(f"{INFO}/x"):
            self.topics.append(f"{INFO}/**")
        self.flush_interval_s = flush_interval_s
        self.info_timeout_s = info_timeout_s
        self.queue = ByteQueue(max_queue_bytes)
        self._stop = threading.Event()
        self._writer_thread: threading.Thread | None = None
        self._info_thread: threading.Thread | None = None
        self._subs: list = []
        self.writer: recordings.RecordingWriter | None = None
        self.start_ns = self.stop_ns = 0
        self.info_fetched = 0
        self.failed = ""
        self._info_requests: queue.SimpleQueue = queue.SimpleQueue()  # keys to fetch; None ends the thread
        self._with_info: set[str] = set()  # instances whose ServiceInfo is in the file or has been asked for
        self._infos_written: set[str] = set()
        self.done = threading.Event()  # set when the writer thread ends (stopped, or failed)
        self._states_seen: set[tuple] = set()  # (topic, source, seq) of retained state samples written
        self._state_lock = threading.Lock()
        self.derive = derive
        self.derived = self.derive_failed = 0
        self.compression = compression  # of the MCAP chunks (recordings.COMPRESSIONS)

    # ----------------------------------------------------------------------------------- receive side
    def _subscribe(self) -> None:
        earlier: list[str] = []
        for pattern in self.topics:
            # Overlapping patterns each deliver a sample: keep it only in the first that matches it.
            seen_before = recordings.TopicFilter(list(earlier)) if earlier else None
            put = self.queue.put

            def on_sample(topic, payload, seen_before=seen_before, put=put):
                if seen_before is None or not seen_before(topic):
                    if topic.endswith("/state"):
                        self._put_state(topic, payload)
                    else:
                        put(topic, payload)
            self._subs.append(self.bus.subscribe(pattern, on_sample, raw=True))
            earlier.append(pattern)
        # Retained state (service.Output retained, topics ending in "/state"): the last one each service
        # published before we started, from its zenoh-ext cache, so a recording that begins mid-run still
        # holds every service's state (replay --check restores a service from it, replay_check.py).
        wanted = recordings.TopicFilter(self.topics)
        self._subs.append(self.bus.subscribe("**/state", lambda t, p: wanted(t) and self._put_state(t, p),
                                             raw=True, history=True))

    def _put_state(self, topic: str, payload: bytes) -> None:
        """A state sample once, whichever of the two subscriptions delivers it first."""
        try:
            header = peek_schema(payload)[2]
        except MessageError:
            self.queue.put(topic, payload)
            return
        with self._state_lock:
            key = (topic, header.source, header.seq)
            if key in self._states_seen:
                return
            self._states_seen.add(key)
        self.queue.put(topic, payload)

    def _fetch_infos(self) -> None:
        """Ask for ServiceInfos we did not get published: at start (services already running), then for each
        service instance whose heartbeat shows up without an info before it (a service that starts while we
        record publishes its info at once, possibly before its session knows of our subscription)."""
        self._fetch(f"{INFO}/**")
        while True:
            key = self._info_requests.get()
            if key is None:
                return
            self._fetch(key)

    def _fetch(self, key: str) -> None:
        try:
            replies = self.bus.session.get(self.bus.key(key), timeout=self.info_timeout_s)
            for reply in replies:
                if reply.ok is None:
                    continue
                payload = reply.ok.payload.to_bytes()
                try:
                    topic = f"{INFO}/{decode(payload, expect=ServiceInfo).service}"
                except MessageError:
                    topic = self.bus.topic_of(str(reply.ok.key_expr))
                self.queue.put(topic, payload)
                self.info_fetched += 1
        except Exception as exc:  # the recording goes on without the late infos
            log.warning("could not fetch service infos: %s", exc)

    # ----------------------------------------------------------------------------------- write side
    def stats(self) -> dict:
        q, w = self.queue, self.writer
        return {"received": q.received, "written": w.written if w else 0, "dropped": q.dropped,
                "dropped_bytes": q.dropped_bytes, "undecodable": w.undecodable if w else 0,
                "bytes": w.bytes if w else 0, "peak_queue_bytes": q.peak_bytes, "info_fetched": self.info_fetched,
                "infos_written": len(self._infos_written),
                **({"viewable": self.derived, "viewable_failed": self.derive_failed} if self.derive else {})}

    def _write_loop(self) -> None:
        try:
            self._drain()
        except OSError as exc:   # disk full, file removed...: said in a line (a traceback tells the user nothing)
            log.error("recording to %s failed: %s", self.path, exc)
            self.failed = f"{type(exc).__name__}: {exc}"
        except Exception as exc:  # anything else is a bug: its traceback, then stop, rather than drop silently
            log.exception("recording to %s failed", self.path)
            self.failed = f"{type(exc).__name__}: {exc}"
        finally:
            self.done.set()

    def _drain(self) -> None:
        period = self.flush_interval_s / 2  # leaves half an interval for queueing latency
        next_flush = time.monotonic() + period
        reported = 0
        while True:
            item = self.queue.get(timeout=max(0.0, next_flush - time.monotonic()))
            if item is not None:
                self._write(*item)
            elif self._stop.is_set():
                break  # stopped and drained
            now = time.monotonic()
            if now >= next_flush:
                dropped = self.queue.dropped
                if dropped != reported:
                    log.warning("dropped %d messages (%.1f MB in all) since the last report: the writer is behind "
                                "and the queue (%d MB) is full", dropped - reported,
                                self.queue.dropped_bytes / 1e6, self.queue.max_bytes >> 20)
                    # Stored as it happens, so even a killed recorder's file says it is incomplete.
                    self.writer.add_metadata(recordings.STATS_METADATA, {**self.stats(), "at_ns": time.time_ns()})
                    reported = dropped
                self.writer.flush()
                next_flush = now + period

    def _write(self, topic: str, payload: bytes, log_time: int) -> None:
        if topic.startswith(f"{INFO}/"):
            try:
                instance = peek_schema(payload)[2].source
            except MessageError:
                instance = ""
            if instance in self._infos_written:
                return  # published and also fetched (or fetched twice): one copy is enough
            if instance:
                self._infos_written.add(instance)
                self._with_info.add(instance)
        elif topic.startswith(f"{HEARTBEAT}/"):
            parts = topic.split("/")  # _heartbeat/<service>/<instance>
            if len(parts) == 3 and parts[2] not in self._with_info:
                self._with_info.add(parts[2])
                self._info_requests.put(f"{INFO}/{parts[1]}/{parts[2]}")
        self.writer.write(topic, payload, log_time)
        if self.derive is not None:
            try:
                extra = self.derive(topic, payload, log_time)
            except Exception:
                self.derive_failed += 1
                return
            for record in extra:
                self.writer.write_foreign(*record)
                self.derived += 1

    # ----------------------------------------------------------------------------------- control
    def start(self) -> None:
        self.start_ns = time.time_ns()
        # fails here, before subscribing, if it cannot
        self.writer = recordings.RecordingWriter(self.path, compression=self.compression)
        self._subscribe()  # the file grows past its header only after this (tests wait for that)
        try:
            self.writer.add_metadata(recordings.START_METADATA, {
                "robot": self.bus.cfg.robot, "topics": " ".join(self.topics), "start_ns": self.start_ns,
                "host": socket.gethostname(), "pid": os.getpid(), "flush_interval_s": self.flush_interval_s,
                "queue_max_bytes": self.queue.max_bytes, "compression": self.compression})
            self.writer.flush()
        except OSError as exc:   # a full disk at the header: stop() must not write (and fail) again
            self.failed = f"{type(exc).__name__}: {exc}"
            self.writer.discard()
            raise
        self._writer_thread = threading.Thread(target=self._write_loop, name="recorder-writer", daemon=True)
        self._writer_thread.start()
        self._info_thread = threading.Thread(target=self._fetch_infos, name="recorder-info", daemon=True)
        self._info_thread.start()

    def stop(self) -> dict:
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:
                pass
        self._subs.clear()
        if self._info_thread is not None:
            self._info_requests.put(None)
            self._info_thread.join(self.info_timeout_s + 1)
        self._stop.set()
        self.queue.wake()
        if self._writer_thread is not None:
            self._writer_thread.join()
        self.stop_ns = time.time_ns()
        stats = self.stats()
        if self.writer is not None and not self.writer.closed and not self.failed:
            self.writer.add_metadata(recordings.STATS_METADATA, {**stats, "start_ns": self.start_ns,
                                                                "stop_ns": self.stop_ns, "finished": "true"})
            self.writer.close()
        return stats
