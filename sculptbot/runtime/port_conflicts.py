"""One owner per port on a robot namespace: a service that would share a queryable or an output with a live
service is refused at start.

Zenoh answers a query from one of the queryables that match it, and lets any number of processes publish on
one key. So a second `sculptbot up` of the same launch file (its router fails on the taken port, its
services join the first router), or a service started by hand on another machine beside its launched twin,
would split `model/score` between two models, interleave two `cam0`s' frames in fusion, or drive one robot
from two arm services, all without an error. A starting service therefore asks every live service for its
ServiceInfo (each answers for itself from its own process, so a dead one whose liveliness token lingers
cannot) and refuses to start beside one that serves one of its queryables or publishes one of its outputs.
Inputs are never exclusive: any number of viewers may subscribe. tests/test_service.py checks both paths.

Two twins starting at once would each ask before the other answers, and both start. So a service answers
for itself from before it asks (run_live), its ServiceInfo stamped with the time of that claim, and gives
way only to the services that claimed earlier (claimed_before; the instance id breaks a tie): of two that
start together, each hears the other and exactly one is refused. Across machines this needs their clocks
to agree to within the listening time, as a recording's timestamps do anyway.
"""
from __future__ import annotations

import time
from typing import Iterable

from sculptbot.runtime.bus import Bus
from sculptbot.runtime.schemas import ServiceInfo

ASK_FOR_S = 2.0   # how long a starting service waits for the live services' infos, at most
LISTEN_S = 0.6    # and at least: a session just opened may answer empty at first (measured: up to 20 ms idle)
# Processes that hold a liveliness token but are no service, so never answer with a ServiceInfo: the
# recorder (sculptbot/apps/commands/record.py) and the custodian (sculptbot/runtime/custodian.py).
NO_INFO = frozenset({"recorder", "custodian"})


def conflicts(name: str, queryables: Iterable[str], outputs: Iterable[str], others: Iterable[ServiceInfo]) -> list[str]:
    """What a service `name` with these queryable and output topics would share with `others`, one line each."""
    queryables, outputs = set(queryables), set(outputs)
    found = []
    for info in others:
        where = f"{info.service!r} (instance {info.instance}, pid {info.pid} on {info.host or 'an unnamed host'})"
        for topic in sorted(queryables & set((info.queryables or {}).values())):
            found.append(f"{where} already serves {topic}")
        for topic in sorted(outputs & set((info.outputs or {}).values())):
            found.append(f"{where} already publishes {topic}")
    return found


def live_infos(bus: Bus, timeout: float = ASK_FOR_S, listen: float = LISTEN_S) -> list[ServiceInfo]:
    """The ServiceInfo of each live service on this robot namespace, as each answers for itself.

    A session just opened may know neither every liveliness token nor every route yet, and then answers
    empty at once (zenoh 1.10.2, about one get in three in a probe): so the get is repeated for at least
    `listen` seconds, and on until each live token's owner has answered or `timeout` has passed. A token
    whose owner never answers is left out: a process that has died and whose token the router has not yet
    dropped. The tokens of NO_INFO's tools are not waited for: they hold no ports."""
    infos: dict[str, ServiceInfo] = {}
    start = time.monotonic()
    while True:
        infos.update((info.instance, info) for info in bus.service_infos(timeout=0.5))
        waited = time.monotonic() - start
        expected = awaited(bus.live_services(timeout=0.2))
        if waited >= timeout or (waited >= listen and expected <= set(infos)):
            return list(infos.values())
        time.sleep(0.1)


def awaited(live: Iterable[tuple[str, str]]) -> set[str]:
    """The instances, among (service, instance) liveliness tokens, that will answer with a ServiceInfo."""
    return {instance for service, instance in live if service not in NO_INFO}


def claimed_before(claim: ServiceInfo, others: Iterable[ServiceInfo]) -> list[ServiceInfo]:
    """The other services whose claim (their info's header stamp, instance id on a tie) precedes `claim`."""
    mine = (claim.header.stamp_ns, claim.instance)
    return [o for o in others if o.instance != claim.instance and (o.header.stamp_ns, o.instance) < mine]
