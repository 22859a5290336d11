"""The recording of a `sculptbot sculpt` run, kept going: a recorder that dies mid-run (killed, its disk
full, its file removed) is said at once and restarted into the next segment file, so that the rest of the
run is still recorded; the run ends if it cannot be recorded at all.

Segments are named after the first: `run.mcap`, `run-2.mcap`, `run-3.mcap`, ... (the next free number).
Each is a whole recording
(a new recorder starts with every service's retained state), checked by `replay --check` on its own. What
was published between the death and the new recorder's start is not in any of them; the warning says so.
"""
from __future__ import annotations

import os
import subprocess
import time

from sculptbot.apps.cell import spawn_sculptbot, stop_process

MAX_SEGMENTS = 4   # a recorder that keeps dying (a full disk) is not restarted for ever


class RunRecording:
    def __init__(self, cell, bus_args: list[str], path: str, warn=print):
        self.cell, self.bus_args, self.warn = cell, bus_args, warn
        self.segments = [path]
        self.proc: subprocess.Popen | None = None

    def start(self, timeout: float = 60.0) -> None:
        """A recorder of the last segment, once it has subscribed (its own token: another recorder on the
        robot, a user's `sculptbot record`, is not it)."""
        before = {i for s, i in self.cell.bus.live_services() if s == "recorder"}
        self.proc = spawn_sculptbot("--log-level", "WARNING", "record", "--viewable", "-o", self.segments[-1],
                                    *self.bus_args)
        deadline = time.monotonic() + timeout
        while not {i for s, i in self.cell.bus.live_services() if s == "recorder"} - before:
            if self.proc.poll() is not None:
                raise RuntimeError(f"the recorder of {self.segments[-1]} exited (status {self.proc.returncode}) "
                                   "before it came up: its error is above")
            if time.monotonic() > deadline:
                raise TimeoutError(f"the recorder of {self.segments[-1]} did not come up within {timeout:.0f} s")
            time.sleep(0.1)

    def check(self) -> None:
        """Call between steps: a recorder that has exited is reported and replaced (RuntimeError when the run
        cannot be recorded any more)."""
        if self.proc is None or self.proc.poll() is None:
            return
        died = f"the recorder of {self.segments[-1]} exited (status {self.proc.returncode}; its error is above)"
        if len(self.segments) >= MAX_SEGMENTS:
            raise RuntimeError(f"{died}, the {len(self.segments)}th time: the run cannot be recorded; what was "
                               f"recorded is in {', '.join(self.segments)}")
        stem, ext = os.path.splitext(self.segments[0])
        n = len(self.segments) + 1
        while os.path.exists(f"{stem}-{n}{ext}"):   # an earlier run's segment keeps its name
            n += 1
        self.segments.append(f"{stem}-{n}{ext}")
        self.warn(f"{died}; recording the rest of the run to {self.segments[-1]} (what was published meanwhile "
                  "is in neither)")
        try:
            self.start()
        except (RuntimeError, TimeoutError) as exc:
            raise RuntimeError(f"the run cannot be recorded any more: a new recorder did not start ({exc}); what "
                               f"was recorded is in {', '.join(self.segments[:-1])}") from None

    def stop(self) -> None:
        if self.proc is not None:
            stop_process(self.proc)
            if self.proc.returncode not in (0, None):
                self.warn(f"the recorder of {self.segments[-1]} ended with status {self.proc.returncode}: its "
                          "error is above")
        for path in self.segments:   # a recorder that could not write even the file's header (a full disk)
            if os.path.exists(path) and os.path.getsize(path) == 0:
                os.remove(path)

    @property
    def written(self) -> list[str]:
        """The segment files there are (a recorder that died before writing leaves none, or an empty one)."""
        return [p for p in self.segments if os.path.exists(p) and os.path.getsize(p) > 0]

    @property
    def gap(self) -> bool:
        """What the recorders missed cannot be replayed: not a clean run, whatever each segment's check says."""
        return not len(self.written) == len(self.segments) == 1

    def missed(self) -> dict[str, tuple[int, int]]:
        """{topic: (messages missing, messages published)} of every stream with a gap in its sequence numbers,
        over the segments: what a recorder did not hear while it ran (a router restarted, a link went down).
        A restarted publisher starts a new stream and leaves no gap."""
        from sculptbot.runtime.recording_tools import summarize
        missing: dict[str, list[int]] = {}
        for segment in self.written:
            try:
                streams = summarize(segment)["streams"]
            except Exception as exc:   # a segment that cannot be read is said by its replay check
                self.warn(f"{segment}: its sequence numbers could not be read ({type(exc).__name__}: {exc})")
                continue
            for (topic, _source), v in streams.items():
                if v["missing"]:
                    m = missing.setdefault(topic, [0, 0])
                    m[0] += v["missing"]
                    m[1] += v["count"] + v["missing"]
        return {t: (m[0], m[1]) for t, m in sorted(missing.items())}

    def replay_check(self, *services: str) -> int:
        """`sculptbot replay SEGMENT --check SERVICES` on every segment; the worst exit status."""
        import sys
        rc = 0
        for segment in self.written:
            rc = max(rc, subprocess.run([sys.executable, "-m", "sculptbot", "--log-level", "WARNING", "replay",
                                         segment, "--check", *services], check=False).returncode)
        return rc
