"""`sculptbot arm grasp X Y Z RZ D` (one grasp through the arm service) and `sculptbot arm state`."""
from __future__ import annotations

import json
import sys
import threading
import time

import numpy as np

from sculptbot.apps.arg_types import finite_number, positive_seconds
from sculptbot.runtime.bus import Bus, QueryError, add_bus_args, config_from_args


def register(sub) -> None:
    p = sub.add_parser("arm", help="drive the arm service")
    arm = p.add_subparsers(dest="arm_command", required=True, metavar="ARM_COMMAND")

    g = arm.add_parser("grasp", help="execute one grasp [x y z rz d] (m, m, m, degrees, m)")
    for name in ("x", "y", "z", "rz", "d"):
        g.add_argument(name, type=finite_number)
    g.add_argument("--topic", default="arm", help="the arm service's topic prefix")
    g.add_argument("--timeout", type=positive_seconds, default=120.0, help="seconds to wait for the reply")
    add_bus_args(g)
    g.set_defaults(func=cmd_grasp)

    s = arm.add_parser("state", help="print ArmState messages while the arm moves")
    s.add_argument("--topic", default="arm")
    s.add_argument("--seconds", type=positive_seconds, default=10.0, help="listen this long")
    add_bus_args(s)
    s.set_defaults(func=cmd_state)


def cmd_grasp(args) -> int:
    from sculptbot.interfaces import GraspRequest, GraspResult
    action = np.array([args.x, args.y, args.z, args.rz, args.d])
    with Bus(config_from_args(args)) as bus:
        wait_for_service(bus, args.topic)
        try:
            result = bus.query(f"{args.topic}/grasp", GraspRequest(action=action), GraspResult, timeout=args.timeout)
        except QueryError as exc:   # the service refused the request (2), or nothing answered it (1)
            refused = exc.kind not in ("timeout", "missing")
            print(f"sculptbot arm grasp: {'refused' if refused else 'failed'} ({exc.kind}): {exc}", file=sys.stderr)
            return 2 if refused else 1
    print(json.dumps({"ok": result.ok, "error": result.error,
                      "requested": np.round(result.requested, 5).tolist(),
                      "executed": [None if np.isnan(v) else round(float(v), 5) for v in result.executed],
                      "timings_s": {k: round(v, 3) for k, v in (result.timings_s or {}).items()}}, indent=1))
    return 0 if result.ok else 1


def wait_for_service(bus: Bus, name: str, timeout: float = 5.0) -> None:
    """A fresh session may query before it has learnt the route to the queryable (the get then ends at once
    with no reply): wait until the service's liveliness token is visible, briefly. A service running under
    another name is still queried after the wait."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if any(service == name for service, _ in bus.live_services(timeout=0.5)):
            return
        time.sleep(0.2)


def cmd_state(args) -> int:
    from sculptbot.interfaces import ArmState
    done = threading.Event()

    def show(msg):
        print(f"{msg.phase:8s} tip {np.round(msg.position, 4).tolist()} "
              f"q_xyzw {np.round(msg.quaternion_xyzw, 3).tolist()} width {msg.gripper_width:.4f}", flush=True)
    with Bus(config_from_args(args)) as bus:
        bus.subscribe(f"{args.topic}/state", show, ArmState)
        done.wait(args.seconds)
    return 0
