"""Which grasps the arm has run, by grasp id, so that none runs twice and an interrupted one is reported.

A caller names each grasp (GraspRequest.grasp_id, e.g. "<episode>:<step>:<attempt>") and may send it again
when it got no answer: a query re-sent while the arm restarts, a retry after a timeout. The ledger answers
such a repeat from what happened the first time instead of moving again. It is the arm's retained state
("arm/ledger/state", a GraspLog after every phase): the custodian keeps it, so a restarted arm knows the
grasp its previous instance was running when it died, and in which phase. That phase says whether the clay
was squeezed: not before the fingers closed, yes once they opened again, unknown while they closed.
A kept entry this arm could not have written (a field missing, of the wrong type or shape, not finite) is
dropped at restore, with a warning: a repeat of that id then runs as a new grasp.

With the arm's `ledger_file` set, the ledger is also kept on disk (`LedgerFile`), so it survives a restart
with no custodian, or a custodian slower than the restore timeout.
"""
from __future__ import annotations

import json
import os
from collections import OrderedDict
from pathlib import Path
from typing import Callable

import numpy as np

from sculptbot.interfaces import GraspLog, GraspResult
from sculptbot.runtime.files import atomic_write

KEEP = 256  # the most recent grasp ids remembered
BEFORE_SQUEEZE = {"", "rise", "open", "above", "descend"}  # rise: clear of the clay before this grasp
AFTER_SQUEEZE = {"release", "lift", "retreat"}
STATUSES = ("running", "done", "failed", "interrupted")


class GraspLedger:
    def __init__(self):
        self.entries: OrderedDict[str, dict] = OrderedDict()

    def begin(self, grasp_id: str, requested) -> None:
        # The action is kept from the start: a repeat asking for another action is refused even while this
        # grasp runs, or after a restart interrupted it.
        self.entries[grasp_id] = {"status": "running", "phase": "", "requested": np.asarray(requested).tolist()}
        self.entries.move_to_end(grasp_id)
        while len(self.entries) > KEEP:
            self.entries.popitem(last=False)

    def phase(self, grasp_id: str, phase: str) -> None:
        if grasp_id in self.entries:
            self.entries[grasp_id]["phase"] = phase

    def finish(self, grasp_id: str, result: GraspResult) -> None:
        if grasp_id in self.entries:
            self.entries[grasp_id].update(status="done" if result.ok else "failed", error=result.error,
                                          requested=np.asarray(result.requested).tolist(),
                                          executed=np.asarray(result.executed).tolist())

    def running(self, grasp_id: str) -> bool:
        return self.entries.get(grasp_id, {}).get("status") == "running"

    def requested(self, grasp_id: str) -> np.ndarray | None:
        """The action `grasp_id` was first asked for; None when it is not known (or an older ledger's running
        entry, which did not keep it)."""
        requested = self.entries.get(grasp_id, {}).get("requested")
        return None if requested is None else np.array(requested, dtype=float)

    def answer(self, grasp_id: str) -> GraspResult | None:
        """What a repeat of `grasp_id` gets instead of a new grasp; None when it is not known (run it)."""
        e = self.entries.get(grasp_id)
        if e is None or e["status"] == "running":
            return None
        nan = [float("nan")] * 5
        requested, executed = np.array(e.get("requested", nan)), np.array(e.get("executed", nan))
        if e["status"] in ("done", "failed"):
            return GraspResult(requested=requested, executed=executed, ok=e["status"] == "done",
                               error=e.get("error", ""), grasp_id=grasp_id, status="already_executed")
        phase = e["phase"]
        if phase in BEFORE_SQUEEZE:
            status, ok, what = "interrupted_before_squeeze", False, "before the fingers closed: the clay was not touched"
        elif phase in AFTER_SQUEEZE:
            status, ok, what = "interrupted_after_squeeze", True, "after the squeeze: the clay was squeezed"
        else:
            status, ok, what = "interrupted_during_squeeze", False, "while the fingers closed: the clay may be squeezed"
        return GraspResult(requested=requested, executed=executed, ok=ok, grasp_id=grasp_id, status=status,
                           error=f"grasp {grasp_id} was interrupted by an arm restart during {phase or 'start'!r}, "
                                 f"{what}; it is not run again")

    def interrupt_running(self) -> list[str]:
        """After a restart: what the previous instance was running did not finish. Each is marked
        `clear_pending` until the hand has been cleared of the clay (cleared()): an instance that dies
        before it clears leaves the mark for the next one, which would otherwise see an interrupted grasp
        and leave the fingers where they stopped."""
        hit = [gid for gid, e in self.entries.items() if e["status"] == "running"]
        for gid in hit:
            self.entries[gid].update(status="interrupted", clear_pending=True)
        return hit

    def awaiting_clear(self) -> list[str]:
        """The interrupted grasps after which no instance has cleared the hand yet."""
        return [gid for gid, e in self.entries.items() if e.get("clear_pending")]

    def cleared(self, grasp_id: str) -> None:
        self.entries.get(grasp_id, {}).pop("clear_pending", None)

    def message(self) -> GraspLog:
        return GraspLog(entries={gid: dict(e) for gid, e in self.entries.items()})

    @classmethod
    def from_message(cls, log: GraspLog, on_dropped: Callable[[str, str], None] | None = None) -> "GraspLedger":
        """The ledger kept by the custodian. An entry this arm could not have written (a missing field, a
        wrong type or shape, a non-finite action) is dropped, and `on_dropped(grasp_id, what was wrong)`
        is told: answering a repeat from it would fail, or echo nonsense as what the robot did."""
        ledger = cls()
        for gid, e in (log.entries or {}).items():
            problem = entry_problem(e)
            if problem:
                if on_dropped is not None:
                    on_dropped(str(gid), problem)
                continue
            ledger.entries[str(gid)] = _normalised(e)
        return ledger


def entry_problem(entry) -> str:
    """What is wrong with one restored ledger entry, "" when it is what GraspLedger writes: every entry has a
    status and, while running or interrupted, the phase it reached; a finished one (done, failed) has the
    requested action (finite: it passed the arm's check) and the executed one (NaN where not measured),
    which a running one may have too."""
    if not isinstance(entry, dict):
        return f"entry is a {type(entry).__name__}, not a mapping"
    status = entry.get("status")
    if status not in STATUSES:
        return f"status {status!r} is not one of {', '.join(STATUSES)}"
    if status in ("running", "interrupted"):
        if "phase" not in entry:
            return "no phase (how far the grasp got)"
        if not isinstance(entry["phase"], str):
            return f"phase {_short(entry['phase'])} is not a phase name"
    if not isinstance(entry.get("clear_pending", False), bool):
        return f"clear_pending {_short(entry['clear_pending'])} is not true or false"
    if not isinstance(entry.get("error", ""), str):
        return f"error {_short(entry['error'])} is not text"
    finished = status in ("done", "failed")
    for key, allow_nan in (("requested", False), ("executed", True)):
        if key not in entry:
            if finished:
                return f"no {key} action"
            continue  # a running grasp has not measured one (and older ledgers did not keep what it was asked)
        numbers = _five_numbers(entry[key])
        if numbers is None or np.any(np.isinf(numbers) if allow_nan else ~np.isfinite(numbers)):
            what = "numbers (NaN where not measured)" if allow_nan else "finite numbers"
            return f"{key} {_short(entry[key])} is not 5 {what}"
    return ""


def _five_numbers(value) -> np.ndarray | None:
    """`value` as 5 floats, or None when it is anything else (text, another length, nested lists, booleans)."""
    if isinstance(value, np.ndarray):
        value = value.tolist() if value.ndim == 1 else None
    if not isinstance(value, (list, tuple)) or len(value) != 5:
        return None
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        return None
    return np.array(value, dtype=float)


def _normalised(entry: dict) -> dict:
    """A checked entry with its actions as plain lists of floats, as GraspLedger.finish writes them."""
    entry = dict(entry)
    for key in ("requested", "executed"):
        if key in entry:
            entry[key] = _five_numbers(entry[key]).tolist()
    return entry


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


class LedgerFile:
    """The ledger on disk: JSON lines, one per change (`{"id": grasp id, "entry": {...}}`, NaN where not
    measured, as Python's json writes it), each appended and fsynced before the change is published; the
    last line of an id wins. It stays bounded: past COMPACT_AFTER appended lines it is rewritten with the
    ledger's current entries (at most KEEP), atomically (a temporary file, fsynced, renamed over it). A line
    that does not parse (a crash mid-write leaves a torn last line) is skipped, and reported."""

    COMPACT_AFTER = 4 * KEEP

    def __init__(self, path: str):
        self.path = Path(path).expanduser()
        self.lines = 0

    def load(self, on_bad_line: Callable[[int, str], None] | None = None,
             on_dropped: Callable[[str, str], None] | None = None) -> GraspLedger:
        """The ledger the file holds (empty when there is no file yet); OSError when it cannot be read."""
        if not self.path.exists():
            return GraspLedger()
        entries: OrderedDict[str, object] = OrderedDict()
        with open(self.path, encoding="utf-8") as f:
            for number, line in enumerate(f, 1):
                self.lines += 1
                if not line.strip():
                    continue
                try:
                    record = json.loads(line)
                    gid, entry = record["id"], record["entry"]
                    if not isinstance(gid, str) or not gid:
                        raise ValueError(f"id {_short(gid)} is not a grasp id")
                except (ValueError, KeyError, TypeError) as exc:
                    if on_bad_line is not None:
                        on_bad_line(number, f"{type(exc).__name__}: {exc}")
                    continue
                entries[gid] = entry
                entries.move_to_end(gid)
        while len(entries) > KEEP:
            entries.popitem(last=False)
        return GraspLedger.from_message(GraspLog(entries=dict(entries)), on_dropped=on_dropped)

    def append(self, ledger: GraspLedger, grasp_id: str) -> None:
        """Record `grasp_id`'s entry as it is now (compacting when the file has grown long)."""
        entry = ledger.entries.get(grasp_id)
        if entry is None:
            return
        if self.lines >= self.COMPACT_AFTER:
            self.rewrite(ledger)
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(json.dumps({"id": grasp_id, "entry": entry}) + "\n")
            f.flush()
            os.fsync(f.fileno())
        self.lines += 1

    def rewrite(self, ledger: GraspLedger) -> None:
        """The whole ledger, replacing the file atomically (sculptbot/runtime/files.py)."""
        def write(tmp: str) -> None:
            with open(tmp, "w", encoding="utf-8") as f:
                for gid, entry in ledger.entries.items():
                    f.write(json.dumps({"id": gid, "entry": entry}) + "\n")
        atomic_write(self.path, write)
        self.lines = len(ledger.entries)
