"""Which grasps the arm has run, by grasp id, so that none runs twice and an interrupted one is reported.

A caller names each grasp (GraspRequest.grasp_id, e.g. "<episode>:<step>:<attempt>") and may send it again
when it got no answer: a query re-sent while the arm restarts, a retry after a timeout. The ledger answers
such a repeat from what happened the first time instead of moving again. It is the arm's retained state
("arm/ledger/state", a GraspLog after every phase): the custodian keeps it, so a restarted arm knows the
grasp its previous instance was running when it died, and in which phase. That phase says whether the clay
was squeezed: not before the fingers closed, yes once they opened again, unknown while they closed.
"""
from __future__ import annotations

from collections import OrderedDict

import numpy as np

from sculptbot.interfaces import GraspLog, GraspResult

KEEP = 256  # the most recent grasp ids remembered
BEFORE_SQUEEZE = {"", "open", "above", "descend"}
AFTER_SQUEEZE = {"release", "lift", "retreat"}


class GraspLedger:
    def __init__(self):
        self.entries: OrderedDict[str, dict] = OrderedDict()

    def begin(self, grasp_id: str) -> None:
        self.entries[grasp_id] = {"status": "running", "phase": ""}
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
        """After a restart: what the previous instance was running did not finish."""
        hit = [gid for gid, e in self.entries.items() if e["status"] == "running"]
        for gid in hit:
            self.entries[gid]["status"] = "interrupted"
        return hit

    def message(self) -> GraspLog:
        return GraspLog(entries={gid: dict(e) for gid, e in self.entries.items()})

    @classmethod
    def from_message(cls, log: GraspLog) -> "GraspLedger":
        ledger = cls()
        for gid, e in (log.entries or {}).items():
            if isinstance(e, dict) and e.get("status") in ("running", "done", "failed", "interrupted"):
                ledger.entries[str(gid)] = dict(e)
        return ledger
