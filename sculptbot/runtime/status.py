"""`sculptbot status`: which services are live, and which are hung.

Two independent signals: the liveliness token (zenoh drops it about 1 ms after the process dies) and the
heartbeat (sent from the service's main loop every `period_s`). A process hung with the GIL held, or
stopped, keeps its token but stops heartbeating: that is STALE. Heartbeats without a token come from a
service that is starting, stopping, or failed to start. A process stopped whole (SIGSTOP, a debugger, its
machine cut off) keeps nothing going: zenoh drops its token when its session stops answering (3-5 s after a
SIGSTOP in tests/test_custodian.py), and only the custodian's memory of its last heartbeat (custodian.py,
"_last_seen") still lists it: GONE. A frozen service let go again (SIGCONT) comes back as it was.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import zenoh

from sculptbot.runtime.bus import HEARTBEAT, LAST_SEEN, LIVE, Bus, QueryError
from sculptbot.runtime.messages import MessageError, decode
from sculptbot.runtime.schemas import Heartbeat, LastSeen, LastSeenRequest

STALE_PERIODS = 3  # no heartbeat for this many periods: stale
DEFAULT_PERIOD_S = 1.0  # assumed for a token whose heartbeat has never been seen


@dataclass
class Row:
    service: str
    instance: str
    kind: str = ""
    state: str = ""
    uptime_s: float | None = None
    handled: int | None = None
    errors: int | None = None
    last_error: str = ""
    heartbeat_age_s: float | None = None
    live: bool = False  # holds a liveliness token
    flag: str = ""  # "" | "STALE" | "NO TOKEN" | "GONE"


def status_rows(tokens: list[tuple[str, str]], heartbeats: dict[tuple[str, str], tuple[Heartbeat, float]],
                listened_s: float) -> list[Row]:
    """tokens: (service, instance) pairs holding a liveliness token; heartbeats: (service, instance) ->
    (latest Heartbeat, its age in s); listened_s: how long heartbeats were collected. Rows sorted by name."""
    rows = []
    for key in sorted(set(tokens) | set(heartbeats)):
        row = Row(*key, live=key in set(tokens))
        if key in heartbeats:
            hb, age = heartbeats[key]
            row.kind, row.state, row.uptime_s = hb.kind, hb.state, hb.uptime_s
            row.handled, row.errors, row.last_error, row.heartbeat_age_s = hb.handled, hb.errors, hb.last_error, age
            if hb.details and hb.state != "running":  # why it is degraded, e.g. {"camera": "no frames for 2 s"}
                row.last_error = "; ".join(f"{k}: {v}" for k, v in _why_first(hb.details)) + (
                    f" | {hb.last_error}" if hb.last_error else "")
            if row.live and age > STALE_PERIODS * hb.period_s:
                row.flag = "STALE"
            elif not row.live:
                row.flag = "NO TOKEN"
        else:
            row.flag = "STALE"
            row.last_error = f"live, but no heartbeat in {listened_s:.1f} s"
        rows.append(row)
    return rows


def gone_rows(rows: list[Row], last_seen: dict) -> list[Row]:
    """Rows for the services the custodian last heard (LastSeen.seen) of which nothing is live or heard now:
    frozen, cut off, or killed with no restart, and not stopped (a stop says so, and the custodian forgets)."""
    present = {r.service for r in rows}
    gone = []
    for name, seen in sorted(last_seen.items()):
        if name in present or not isinstance(seen, dict):
            continue
        age, state = seen.get("age_s"), seen.get("state", "")
        if state == "error":   # its start failed (live.py), or it failed and ended: the last error says why
            why = f"no token and no heartbeat for {age} s: it ended in error"
        else:
            why = (f"no token and no heartbeat for {age} s (last state {state or '?'}): frozen (SIGSTOP, a debugger), "
                   "its machine cut off, or killed (and not restarted yet)")
        last = str(seen.get("last_error") or "")
        gone.append(Row(name, str(seen.get("instance", "?")), kind=str(seen.get("kind", "")),
                        state=str(state), heartbeat_age_s=age if isinstance(age, (int, float)) else None,
                        last_error=why + (f" | {last}" if last else ""), flag="GONE"))
    return gone


def last_seen(bus: Bus, timeout: float = 1.0) -> dict:
    """The custodian's LastSeen.seen, or {} where no custodian answers (`up` with `custodian: false`, a
    hand-started cell): then a service that vanished is simply not listed."""
    try:
        return bus.query(LAST_SEEN, LastSeenRequest(), LastSeen, timeout=timeout).seen or {}
    except (QueryError, MessageError):
        return {}


def _why_first(details: dict) -> list[tuple[str, object]]:
    """A degraded service's details, the texts that say why before the counters: fusion's "rounds: 16; errors:
    15; flagged: 0; ...; problem: round 2: no cloud ..." showed only counters in the table's 80 characters."""
    return sorted(details.items(), key=lambda kv: not (isinstance(kv[1], str) and " " in kv[1].strip()))


class LiveTokens:
    """The (service, instance) pairs holding a liveliness token, kept current by a liveliness subscriber
    (history=True: tokens declared before it, then every appearance and disappearance).

    Why not Bus.live_services() (a liveliness get): with zenoh 1.10.2 it returned an empty list, at once, for
    about one call in five, in peer and in client mode alike, with the tokens plainly there; the subscriber
    had them all within 0.3 s every time."""

    def __init__(self, bus: Bus):
        self.bus, self._live, self._lock = bus, set(), threading.Lock()
        sub = bus.session.liveliness().declare_subscriber(bus.key(f"{LIVE}/**"), self._on_sample, history=True)
        bus.keep(sub)  # undeclared with the bus

    def _on_sample(self, sample: zenoh.Sample) -> None:
        parts = self.bus.topic_of(str(sample.key_expr)).split("/")
        if len(parts) != 3:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._live.add((parts[1], parts[2]))
            else:
                self._live.discard((parts[1], parts[2]))

    def current(self) -> list[tuple[str, str]]:
        with self._lock:
            return sorted(self._live)


def other_namespaces(bus: Bus, timeout: float = 1.0) -> list[str]:
    """Robot namespaces other than the bus's where some service holds a liveliness token: the hint for a wrong
    --robot (`status`, `calibrate`). Only a hint: an access-controlled router may refuse the query ([])."""
    found = set()
    try:
        for reply in bus.session.liveliness().get(f"sculptbot/*/{LIVE}/**", timeout=timeout):
            if reply.ok is not None:
                parts = str(reply.ok.key_expr).split("/")
                if len(parts) > 2 and parts[1] != bus.cfg.robot:
                    found.add(parts[1])
    except Exception:  # refused, or the session closing: only the hint is lost
        return []
    return sorted(found)


def collect(bus: Bus, timeout: float) -> tuple[list[Row], float]:
    """Listen to heartbeats for `timeout` s, longer (up to 3 periods) while a live service has not sent one."""
    latest: dict[tuple[str, str], tuple[Heartbeat, float]] = {}
    lock = threading.Lock()

    def on_heartbeat(_topic, payload):  # zenoh's thread: decode a small message, store, return
        try:
            hb = decode(payload, expect=Heartbeat)
        except MessageError:
            return
        with lock:
            latest[(hb.service, hb.instance)] = (hb, time.monotonic())

    t0 = time.monotonic()
    bus.subscribe(f"{HEARTBEAT}/**", on_heartbeat, raw=True)
    live = LiveTokens(bus)
    time.sleep(timeout)
    while True:
        tokens = live.current()
        with lock:
            missing = [t for t in tokens if t not in latest]
            longest = max([hb.period_s for hb, _ in latest.values()] + [DEFAULT_PERIOD_S])
        if not missing or time.monotonic() - t0 >= STALE_PERIODS * longest:
            break
        time.sleep(0.2)
    now = time.monotonic()
    with lock:
        heartbeats = {k: (hb, now - at) for k, (hb, at) in latest.items()}
    rows = status_rows(tokens, heartbeats, now - t0)
    if "custodian" in {service for service, _ in tokens}:
        rows = sorted(rows + gone_rows(rows, last_seen(bus)), key=lambda r: (r.service, r.instance))
    return rows, now - t0


def _cut(text: str, n: int) -> str:
    return text if len(text) <= n else text[:n - 3] + "..."   # a cut text says so (the whole is below the table)


def _fmt(value, spec: str, unit: str = "") -> str:
    return "-" if value is None else format(value, spec) + unit


LAST_ERROR_WIDTH = 80   # the table's LAST ERROR column; longer texts are cut there and shown whole below


def _last_line(text: str) -> str:
    return text.strip().splitlines()[-1] if text.strip() else ""   # a traceback's: the exception


def format_details(rows: list[Row], width: int = 100) -> str:
    """Below the table: the whole LAST ERROR text of each row that is not running well (degraded, failed, STALE,
    NO TOKEN) and whose text the column cut, wrapped."""
    import textwrap
    out = []
    for r in rows:
        text = _last_line(r.last_error)
        if len(text) > LAST_ERROR_WIDTH and (r.flag or r.state not in ("", "running")):
            head = f"{r.service}/{r.instance} ({r.flag or r.state}): "
            out.append(textwrap.fill(text, width, initial_indent=head, subsequent_indent="    "))
    return "\n".join(out)


def format_rows(rows: list[Row]) -> str:
    head = ("SERVICE", "INSTANCE", "KIND", "STATE", "UPTIME", "HANDLED", "ERRORS", "HB AGE", "FLAG", "LAST ERROR")
    table = [head] + [(r.service, r.instance, r.kind or "-", r.state or "-", _fmt(r.uptime_s, ".0f", " s"),
                       _fmt(r.handled, "d"), _fmt(r.errors, "d"), _fmt(r.heartbeat_age_s, ".1f", " s"),
                       r.flag or "ok", _cut(_last_line(r.last_error), LAST_ERROR_WIDTH))
                      for r in rows]
    widths = [max(len(row[i]) for row in table) for i in range(len(head))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in table)
