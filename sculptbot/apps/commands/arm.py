"""`sculptbot arm grasp X Y Z RZ D` (one grasp through the arm service) and `sculptbot arm state`."""
from __future__ import annotations

import argparse
import json
import queue
import sys
import time
import uuid

import numpy as np

from sculptbot.apps.arg_types import finite_number, positive_seconds
from sculptbot.runtime.bus import Bus, QueryError
from sculptbot.runtime.session import add_bus_args, config_from_args

GRASP_ID_MAX = 128  # GraspRequest.grasp_id's limit
NO_ROUTER_AFTER_S = 1.5  # this long with no router or peer reached: nothing could be asked (as `sculptbot status`)


# Refusals that say the request itself was wrong (exit 2, "error:"); any other kind (busy, unavailable,
# stopping, failed) is the cell's state at that moment: a runtime failure (exit 1, "failed:").
BAD_REQUEST_KINDS = ("bad_request",)


def grasp_id_text(text: str) -> str:
    """--id: printable text, as the arm requires of grasp ids (services/arm/service.py refuses the rest)."""
    if not text.strip() or len(text) > GRASP_ID_MAX or not text.isprintable():
        raise argparse.ArgumentTypeError(f"must be 1 to {GRASP_ID_MAX} printable characters, not blank, got {text!r}")
    return text


def register(sub) -> None:
    p = sub.add_parser("arm", help="drive the arm service")
    arm = p.add_subparsers(dest="arm_command", required=True, metavar="ARM_COMMAND")

    g = arm.add_parser("grasp", help="execute one grasp [x y z rz d] (m, m, m, degrees, m)")
    for name in ("x", "y", "z", "rz", "d"):
        g.add_argument(name, type=finite_number)
    g.add_argument("--id", dest="grasp_id", type=grasp_id_text, default=None,
                   help="name of this grasp (default: a new random id, printed): asked again with the same --id "
                        "and action, the arm answers from its ledger instead of grasping again")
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
    gid = args.grasp_id or uuid.uuid4().hex
    again = f"sculptbot arm grasp {' '.join(f'{v:g}' for v in action)} --id {gid}"
    if not args.grasp_id:
        print(f"sculptbot arm grasp: grasp id {gid}", file=sys.stderr)
    cfg = config_from_args(args)
    with Bus(cfg) as bus:
        t0, waiting = time.monotonic(), False
        if not wait_for_service(bus, args.topic) and not bus.reached():
            print(f"sculptbot arm grasp: reached no router or peer via {', '.join(cfg.connect)} in "
                  f"{time.monotonic() - t0:.1f} s (is the router up, and is --connect right?); nothing was sent",
                  file=sys.stderr)
            return 1
        deadline = time.monotonic() + args.timeout
        while True:
            try:
                result = bus.query(f"{args.topic}/grasp", GraspRequest(action=action, grasp_id=gid), GraspResult,
                                   timeout=max(deadline - time.monotonic(), 0.5))
                break
            except KeyboardInterrupt:   # Ctrl-C, SIGTERM: this client stops waiting; the arm does not stop with it
                print(f"sculptbot arm grasp: stopped waiting; a grasp already sent goes on on the arm — `{again}` "
                      "asks for its result (it never grasps twice)", file=sys.stderr)
                raise
            except QueryError as exc:   # the service refused the request (2), or nothing answered it (1)
                # Asked again (--id) while that very grasp still runs (its first client was interrupted): its
                # result is what was asked for, so wait for it rather than refuse ("refused (busy)", exit 2).
                running = exc.kind == "running"   # that grasp id, not another grasp ("busy")
                if running and time.monotonic() < deadline - 1.0:
                    if not waiting:
                        print(f"sculptbot arm grasp: grasp {gid} is still running on the arm; waiting for its result",
                              file=sys.stderr)
                        waiting = True
                    time.sleep(1.0)
                    continue
                if exc.kind == "timeout" or running:
                    print(f"sculptbot arm grasp: no reply within {args.timeout:g} s; the grasp may still be running "
                          f"— `{again}` with the same --id to ask again", file=sys.stderr)
                    return 1
                bad_request = exc.kind in BAD_REQUEST_KINDS
                said = ("nothing answered" if exc.kind == "missing" else
                        f"the arm service failed handling it ({exc.kind})" if exc.kind in ("failed", "error") else
                        f"refused ({exc.kind})")
                print(f"sculptbot arm grasp: {'error' if bad_request else 'failed'}: {said}: {exc}", file=sys.stderr)
                return 2 if bad_request else 1
    print(json.dumps({"ok": result.ok, "error": result.error, "grasp_id": result.grasp_id, "status": result.status,
                      "requested": np.round(result.requested, 5).tolist(),
                      "executed": [None if np.isnan(v) else round(float(v), 5) for v in result.executed],
                      "timings_s": {k: round(v, 3) for k, v in (result.timings_s or {}).items()}}, indent=1))
    if not result.ok:   # the JSON above is for scripts; a person reads the line
        print(f"sculptbot arm grasp: failed: grasp {result.grasp_id or gid}: {result.error or result.status}",
              file=sys.stderr)
    elif result.error:   # made (the squeeze happened), but something after it failed: the arm may need a look
        print(f"sculptbot arm grasp: warning: grasp {result.grasp_id or gid} was made, then: {result.error}",
              file=sys.stderr)
    return 0 if result.ok else 1


def wait_for_service(bus: Bus, name: str, timeout: float = 5.0) -> bool:
    """A fresh session may query before it has learnt the route to the queryable (the get then ends at once
    with no reply): wait until the service's liveliness token is visible, briefly; True when it is. A service
    running under another name is still queried after the wait. Gives up after NO_ROUTER_AFTER_S when the
    session reached no router or peer at all: then nothing could answer."""
    start = time.monotonic()
    deadline = start + timeout
    while time.monotonic() < deadline:
        live = bus.live_services(timeout=0.5)
        if any(service == name for service, _ in live):
            return True
        if not live and time.monotonic() - start >= NO_ROUTER_AFTER_S and not bus.reached():
            return False
        time.sleep(0.2)
    return False


def cmd_state(args) -> int:
    from sculptbot.interfaces import ArmState
    from sculptbot.runtime.status import LiveTokens
    states: queue.SimpleQueue = queue.SimpleQueue()
    shown = 0
    cfg = config_from_args(args)
    with Bus(cfg) as bus:
        # Printed here, not in zenoh's callback: `arm state | head` raised BrokenPipeError there, a traceback per
        # message for the rest of --seconds (the CLI ends a closed pipe quietly only on the main thread).
        bus.subscribe(f"{args.topic}/state", states.put, ArmState)
        tokens = LiveTokens(bus)   # who is live, should nothing come (a liveliness get sometimes says no one)
        deadline = time.monotonic() + args.seconds
        while (left := deadline - time.monotonic()) > 0:
            try:
                msg = states.get(timeout=left)
            except queue.Empty:
                break
            shown += 1
            print(f"{msg.phase:8s} tip {np.round(msg.position, 4).tolist()} "
                  f"q_xyzw {np.round(msg.quaternion_xyzw, 3).tolist()} width {msg.gripper_width:.4f}", flush=True)
        if shown:
            return 0
        # Silence said nothing: a router down, a wrong --robot and an idle arm all printed nothing, exit 0.
        if not bus.reached():
            print(f"sculptbot arm state: reached no router or peer via {', '.join(cfg.connect)} in {args.seconds:g} s "
                  "(is the router up, and is --connect right?)", file=sys.stderr)
            return 1
        live = any(service == args.topic for service, _ in tokens.current())
    print(f"sculptbot arm state: no {args.topic}/state in {args.seconds:g} s on robot {cfg.robot!r}: "
          + ("the arm is live and publishes its state only while it moves" if live else
             f"no service {args.topic!r} is live there (is the cell up, and is --robot right?)"), file=sys.stderr)
    return 0 if live else 1
