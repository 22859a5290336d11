"""`sculptbot custodian`: keeps each service's live state across that service's restarts.

A service marks the outputs that carry its live state as retained (service.Output, topic ending in
"/state"): the planner's choice ("planner/state"), the simulated world's clay ("world/state"). Those are
published with a zenoh-ext cache of one sample. The custodian subscribes to every "**/state" topic of its
robot namespace with a zenoh-ext advanced subscriber asking for history (late publishers included), so it
holds the last state of each, and it answers "_retained/<topic>" queries with it. A service that starts asks
first (service.Runner.start) and, if the custodian has a state for it, carries on from there: a planner
killed mid-episode comes back with the planner and options it had, a world with its clay.

A state is kept by message type: a starting service asks for the type its output declares
(`_retained/<topic>?schema=NAME`, service.retained_selector), so a message of another type on a state topic
(a stray or hostile publisher) is never handed to it as its state; a payload that is not a message of a
known type is not kept at all (logged), so what is kept is bounded by the types there are.

It also remembers the last heartbeat of each service (by name, whichever instance sent it; the 64 latest)
until that instance says it stops, and answers "_last_seen" with them: a service frozen by SIGSTOP keeps
no heartbeat going and, seconds later, no liveliness token either; `sculptbot status` lists it from this
memory as GONE instead of losing it from the table (sculptbot/runtime/status.py).

The two survive each other: a restarted custodian gets the states back from the services' caches (history),
a restarted service gets its own from the custodian. `sculptbot up` starts one after the router. Nothing is
written to disk; the state of a whole cell that is stopped is gone, as a fresh `up` should start fresh.
"""
from __future__ import annotations

import logging
import threading
import time

import zenoh
import zenoh.ext

from sculptbot.runtime.bus import HEARTBEAT, LAST_SEEN, RETAINED, Bus, IncomingQuery
from sculptbot.runtime.messages import MessageError, decode, lookup, peek_schema
from sculptbot.runtime.schemas import Heartbeat, LastSeen, LastSeenRequest, RetainedRequest

HEARTBEAT_PERIOD_S = 1.0  # `sculptbot status` lists the custodian like a service
LAST_ERROR_CHARS = 500    # of each service's last error in a LastSeen reply (its size is bounded)
MAX_REMEMBERED = 64       # services remembered, the latest heard: a LastSeen of these fits its 64 KiB bound

log = logging.getLogger("sculptbot.custodian")


class Custodian:
    def __init__(self, bus: Bus):
        self.bus = bus
        # topic -> {schema: payload of the last state of that type published on it}, newest type last
        self._last: dict[str, dict[str, bytes]] = {}
        self._lock = threading.Lock()
        self._heard: dict[str, tuple[Heartbeat, float]] = {}   # service -> (last heartbeat, monotonic time)
        bus.subscribe(f"{HEARTBEAT}/**", self._on_heartbeat, raw=True)   # undeclared with the bus
        bus.serve(LAST_SEEN, self._last_seen, LastSeenRequest)
        self._declared = [
            zenoh.ext.declare_advanced_subscriber(
                bus.session, bus.key("**/state"), self._on_state,
                history=zenoh.ext.HistoryConfig(detect_late_publishers=True)),
            bus.session.declare_queryable(bus.key(f"{RETAINED}/**"), self._on_query),
        ]
        bus.liveliness_token("custodian")

    def _on_state(self, sample: zenoh.Sample) -> None:
        topic = self.bus.topic_of(str(sample.key_expr))
        if topic.startswith("_"):
            return
        payload = sample.payload.to_bytes()
        try:
            schema, version, _ = peek_schema(payload)
            if not isinstance(schema, str) or not isinstance(version, int):
                raise MessageError("its schema or version is not a name and a number")
            lookup(schema, version)   # a known type, or MessageError
        except MessageError as exc:
            log.warning("not keeping what was published on %s: %s", topic, exc)
            return
        with self._lock:
            kept = self._last.setdefault(topic, {})
            first = not kept
            kept.pop(schema, None)
            kept[schema] = payload
        if first:
            log.info("keeping %s", topic)

    def _on_heartbeat(self, _topic: str, payload: bytes) -> None:
        try:
            hb = decode(payload, expect=Heartbeat)
        except MessageError:   # not a heartbeat: nothing to remember (status says what it hears itself)
            return
        with self._lock:
            if hb.state == "stopping":   # a service that says it stops is not missed (a newer instance may be)
                if hb.service in self._heard and self._heard[hb.service][0].instance == hb.instance:
                    del self._heard[hb.service]
                return
            self._heard.pop(hb.service, None)   # newest last: the oldest is the one let go
            self._heard[hb.service] = (hb, time.monotonic())
            while len(self._heard) > MAX_REMEMBERED:
                del self._heard[next(iter(self._heard))]

    def _last_seen(self, _request: LastSeenRequest) -> LastSeen:
        now = time.monotonic()
        with self._lock:
            heard = dict(self._heard)
        return LastSeen(seen={name: {"instance": hb.instance, "kind": hb.kind, "state": hb.state,
                                     "last_error": hb.last_error[-LAST_ERROR_CHARS:], "age_s": round(now - at, 1)}
                              for name, (hb, at) in heard.items()})

    def kept(self) -> list[str]:
        with self._lock:
            return sorted(self._last)

    def _on_query(self, zquery: zenoh.Query) -> None:
        q = IncomingQuery(self.bus, self.bus.topic_of(str(zquery.key_expr)), zquery)
        topic = q.topic[len(RETAINED) + 1:]
        try:
            q.decode(RetainedRequest)
        except MessageError as exc:
            q.reply_error(f"bad request on {q.topic}: {exc}", "bad_request")
            return
        schema = zquery.parameters.get("schema") if zquery.parameters is not None else None
        with self._lock:
            kept = dict(self._last.get(topic, {}))
        payload = kept.get(schema) if schema else next(reversed(kept.values()), None)
        if payload is None:
            others = f" of type {schema} (only {', '.join(kept)}: not that service's state)" if kept else ""
            q.reply_error(f"the custodian keeps no state on {topic}{others} (kept: {', '.join(self.kept()) or 'none'})",
                          "none")
            return
        try:
            q.reply(decode(payload))
        except MessageError as exc:  # someone published garbage on a state topic: say so, keep serving
            q.reply_error(f"the state kept on {topic} does not decode: {exc}", "failed")

    def close(self) -> None:
        for d in reversed(self._declared):
            d.undeclare()
