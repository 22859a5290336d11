"""`sculptbot custodian`: the command line of sculptbot/runtime/custodian.py."""
from __future__ import annotations

import threading
import time

from sculptbot.runtime.bus import Bus, HEARTBEAT, RETAINED
from sculptbot.runtime.session import add_bus_args, config_from_args
from sculptbot.runtime.custodian import Custodian, HEARTBEAT_PERIOD_S, log
from sculptbot.runtime.schemas import Heartbeat
from sculptbot.runtime.signals import on_stop_signal


def register(sub) -> None:
    p = sub.add_parser("custodian", help="keep services' retained live state across their restarts "
                                         "(`up` starts one)")
    add_bus_args(p)
    p.set_defaults(func=cmd_custodian)


def cmd_custodian(args) -> int:
    stop = threading.Event()
    on_stop_signal(stop.set)
    bus = Bus(config_from_args(args))
    custodian = Custodian(bus)
    log.info("custodian serving %s/** on robot %s", RETAINED, bus.cfg.robot)
    hb = bus.publisher(f"{HEARTBEAT}/custodian/{bus.instance}", Heartbeat)
    t0 = time.monotonic()
    try:
        while True:
            hb.put(Heartbeat(service="custodian", instance=bus.instance, kind="custodian", state="running",
                             uptime_s=time.monotonic() - t0, period_s=HEARTBEAT_PERIOD_S,
                             details={"kept": custodian.kept()}))
            if stop.wait(HEARTBEAT_PERIOD_S):
                break
    finally:
        custodian.close()
        bus.close()
    return 0
