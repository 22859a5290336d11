"""Typed ports: a topic with its message type, an endpoint with its request and reply types. The domain's
are declared once (sculptbot/interfaces/topics.py) and used by callers and services alike: a call reads
`bus.query(MODEL_SCORE, request)`, a service serves it with its handler, `queryables = {"score":
Queryable(MODEL_SCORE, self.score)}`, and subscribes with `inputs = {"trigger": Input(CAMERA_TRIGGER,
handler=self.on_trigger)}` (sculptbot/runtime/service.py)."""
from __future__ import annotations

import re
from dataclasses import dataclass

# One chunk of a key: a robot namespace, a service or instance name (launch files, --robot, --name).
NAME = re.compile(r"[A-Za-z0-9_.-]+")


@dataclass(frozen=True)
class Topic:
    """A pub/sub topic and what travels on it. `retained`: a service's live state (service.Output)."""
    topic: str
    type: type | None = None
    retained: bool = False


@dataclass(frozen=True)
class Endpoint:
    """A queryable: requests of one type answered with replies of another."""
    topic: str
    request: type | None = None
    reply: type | None = None
