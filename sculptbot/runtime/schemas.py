"""Messages of the runtime itself: health, service descriptions, query traces, errors, examples."""
from __future__ import annotations

import numpy as np

from sculptbot.runtime.messages import INT64, Message, array_field, bounded, mapping, message, text

__all__ = ["Heartbeat", "ServiceInfo", "QueryTrace", "ErrorReply", "Tick", "Numbers", "Total",
           "RetainedRequest", "LastSeenRequest", "LastSeen"]


@message("sculptbot.Heartbeat", 1)
class Heartbeat(Message):
    """Sent from a service's main loop every `period_s`: a hung loop stops sending, so it shows up as stale."""
    service: str
    instance: str
    kind: str
    state: str  # starting | running | degraded | error | stopping
    last_error: str = ""
    uptime_s: float = 0.0
    handled: int = 0
    errors: int = 0
    period_s: float = 1.0
    details: dict | None = None  # backend-specific health, e.g. {"camera": "no frames for 2.1 s"}


@message("sculptbot.ServiceInfo", 1)
class ServiceInfo(Message):
    """Published once at start-up: enough to re-create the service for `replay --check`."""
    service: str
    kind: str
    instance: str
    config: dict
    inputs: dict  # input name -> key expression
    outputs: dict
    queryables: dict
    pid: int = 0
    host: str = ""
    # The sha256 of each file the config names by a name that could hold other bytes elsewhere, by config key
    # (the model's {"weights": "ab12...+cd34..."}): `replay --check` says when the file it would load differs.
    files: dict | None = mapping(4096)


@message("sculptbot.RetainedRequest", 1)
class RetainedRequest(Message):
    """A starting service asks the custodian (sculptbot/runtime/custodian.py) for the last state its previous instance
    published on a retained output (`topic`, ending in "/state"): the reply is that message. The type it
    wants rides in the selector, `_retained/<topic>?schema=NAME` (the body stays as older peers and
    recordings have it); the custodian then answers only a state of that type."""
    service: str = text(128)
    topic: str = text(256)


@message("sculptbot.LastSeenRequest", 1)
class LastSeenRequest(Message):
    """`sculptbot status` asks the custodian, on `_last_seen`, what it last heard from each service."""


@message("sculptbot.LastSeen", 1)
class LastSeen(Message):
    """The custodian's answer: service name -> {"instance", "kind", "state", "last_error", "age_s"}, the last
    heartbeat it heard from that service and how many seconds ago, for every service that has not said it
    stops. A service that stops answering without saying so (frozen by SIGSTOP or a debugger, its machine cut
    off, killed with no `up` to restart it) loses its liveliness token when zenoh's lease runs out, and
    would vanish from `status`; this is how status still lists it (GONE)."""
    seen: dict = mapping(1 << 16)   # each last_error cut to LAST_ERROR_CHARS (custodian.py)


@message("sculptbot.QueryTrace", 1)
class QueryTrace(Message):
    """A query as seen by its queryable, and its reply: mirrored on the trace key so recordings hold both.
    "failed": traced by the querier instead, when no reply came (a timeout, no service serving the key)."""
    key: str
    role: str  # request | reply | error (by the queryable) | failed (by the querier)
    request_source: str
    request_seq: int
    payload: bytes


@message("sculptbot.ErrorReply", 1)
class ErrorReply(Message):
    """What a queryable answers when it cannot serve a request."""
    error: str
    kind: str = "error"  # bad_request | busy | running (that very request still runs) | failed | timeout | ...


@message("sculptbot.Tick", 1)
class Tick(Message):
    count: int = bounded(*INT64)
    value: float = bounded(-1e15, 1e15)


@message("sculptbot.Numbers", 1)
class Numbers(Message):
    values: np.ndarray = array_field(dtype="float64", shape=(None,), max_shape=(1_000_000,))


@message("sculptbot.Total", 1)
class Total(Message):
    total: float
    count: int
