"""`sculptbot calibrate`: camera poses in the robot frame from the calibration object, over the bus.

Simulation: the world places the object (CalibrationObjectPlace on "world/calibration_object/place"),
--rounds capture rounds are triggered (Tick on "camera/trigger"; its count is the frame number, one above
the highest seen on the bus), the object's model is registered into each camera's pooled points
(services/fusion/calibrate.py), the file is written and the object removed. The estimated poses are
compared with the simulated cameras' true ones, read from the camera services' descriptions.
Hardware: --manual asks a person to place and remove the object instead, and --model gives its mesh.
"""
from __future__ import annotations

import os
import queue
import sys
import time

import numpy as np

from sculptbot.apps.arg_types import int_in, positive_seconds
from sculptbot.apps.progress import add_progress_arg, bar, wanted
from sculptbot.runtime.bus import add_bus_args, config_from_args
from sculptbot.interfaces.topics import CAMERA_TRIGGER, camera_frames


def register(sub) -> None:
    from services.fusion import DEFAULT_CALIBRATION
    p = sub.add_parser("calibrate", help="calibrate the cameras with the calibration object")
    p.add_argument("--cameras", default="cam0,cam1,cam2,cam3", help="comma-separated camera names")
    p.add_argument("--out", default=DEFAULT_CALIBRATION, help=f"calibration file (default {DEFAULT_CALIBRATION})")
    p.add_argument("--yaw", type=float, default=None,
                   help="object yaw on the stage (deg; default scene.CALIB_YAW_DEG)")
    p.add_argument("--frame", type=int, default=None,
                   help="frame number of the capture round (default: one above the highest seen on the bus)")
    p.add_argument("--manual", action="store_true", help="a person places the object (hardware)")
    p.add_argument("--model", default=None, help="object mesh file (hardware; default: the simulated object)")
    p.add_argument("--rounds", type=int_in(1, 100), default=3,
                   help="capture rounds to pool per camera (depth noise averages out)")
    p.add_argument("--refine", action="store_true", help="camera-to-camera refinement after registration")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--timeout", type=positive_seconds, default=30.0, help="seconds to wait for one complete round")
    p.add_argument("--retrigger", type=positive_seconds, default=8.0,
                   help="trigger a new round if one has not completed after this many seconds")
    p.add_argument("--wait-services", type=positive_seconds, default=10.0,
                   help="seconds to wait for the world and the camera services to come up")
    add_progress_arg(p)
    add_bus_args(p)
    p.set_defaults(func=cmd_calibrate)


def _object_model(args, yaw_deg: float):
    """(points, normals) of the object's visible surface in the robot frame, and its pose."""
    from services.fusion import calibrate
    from services.fusion.pipeline import transform
    from services.world import scene
    pose = scene.calibration_object_pose(yaw_deg)
    if args.model:
        import open3d as o3d
        mesh = o3d.io.read_triangle_mesh(args.model)
        pts, normals = calibrate.sample_mesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles), 0.001,
                                             args.seed)
    else:
        pts, normals = scene.calibration_object_points(6000, seed=args.seed)
    return transform(pts, pose), normals @ pose[:3, :3].T, pose


def _true_poses(bus, cams: list[str], tries: int = 3) -> dict[str, np.ndarray]:
    """The simulated cameras' poses, from their services' descriptions (config pose_world_camera, else the
    default camera of that name). Empty on hardware: no camera service there runs the sim backend. The get
    targets ALL queryables without consolidation: each service answers on the query's own key (run_live's
    answer_info), so the default consolidation kept one reply of all of them. Retried, to be sure."""
    import zenoh
    from sculptbot.runtime.bus import INFO
    from sculptbot.runtime.messages import MessageError, decode
    from sculptbot.interfaces import ServiceInfo
    from services.world import scene
    out = {}
    for _ in range(tries):
        for reply in bus.session.get(bus.key(f"{INFO}/**"), target=zenoh.QueryTarget.ALL,
                                     consolidation=zenoh.ConsolidationMode.NONE, timeout=2.0):
            try:
                info = decode(reply.ok.payload.to_bytes(), expect=ServiceInfo)
            except (AttributeError, MessageError):
                continue
            c = info.config
            if info.kind == "camera" and c.get("backend") == "sim" and c.get("name") in cams:
                pose = c.get("pose_world_camera")
                out[c["name"]] = (np.asarray(pose, float).reshape(4, 4) if pose is not None
                                  else scene.default_camera(c["name"]).pose_world_camera)
        if len(out) == len(cams):
            break
    return out


def _wait_for_cameras(bus, cams: list[str], seconds: float) -> None:
    """Until a service named after each camera is live (how the launcher names them), or `seconds`."""
    from sculptbot.runtime.status import LiveTokens
    tokens = LiveTokens(bus)
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if set(cams) <= {name for name, _ in tokens.current()}:
            return
        time.sleep(0.1)


def _capture_round(bus, trigger, frames: queue.SimpleQueue, cams: list[str], first: int, args) -> dict:
    """Trigger rounds first, first+1, ... until one of them has a frame from every camera."""
    rounds: dict[int, dict] = {}
    frame, deadline = first, time.monotonic() + args.timeout
    from sculptbot.interfaces import Tick
    while time.monotonic() < deadline:
        trigger.put(Tick(count=frame, value=0.0))
        next_try = min(deadline, time.monotonic() + args.retrigger)
        while time.monotonic() < next_try:
            try:
                msg = frames.get(timeout=max(0.0, next_try - time.monotonic()))
            except queue.Empty:
                break
            if msg.camera in cams and first <= msg.frame <= frame:
                got = rounds.setdefault(int(msg.frame), {})
                got[msg.camera] = msg
                if len(got) == len(cams):
                    return got
        frame += 1
    best = max(rounds.values(), key=len, default={})
    raise TimeoutError(f"no complete round within {args.timeout} s (missing {sorted(set(cams) - set(best))})")


def cmd_calibrate(args) -> int:
    from sculptbot.runtime.bus import Bus
    _check_args(args)
    bus = Bus(config_from_args(args))
    try:
        return _calibrate(args, bus)
    finally:
        bus.close()  # an open session keeps the process alive


def _check_args(args) -> None:
    """What would otherwise fail only after the capture rounds: refused first, naming the flag."""
    if not [c for c in args.cameras.split(",") if c.strip()]:
        raise SystemExit(f"calibrate: --cameras {args.cameras!r} names no camera (e.g. cam0,cam1,cam2,cam3)")
    folder = os.path.dirname(os.path.abspath(args.out))
    if not os.path.isdir(folder):
        raise SystemExit(f"calibrate: --out {args.out}: no folder {folder} to write it in")
    if args.model is not None and not os.path.isfile(args.model):
        raise SystemExit(f"calibrate: --model {args.model}: no such mesh file")


def _calibrate(args, bus) -> int:
    from sculptbot.runtime.bus import QueryError
    from sculptbot.interfaces import CalibrationObjectPlace, CalibrationObjectRemove, WorldReply
    from sculptbot.interfaces.topics import WORLD_CALIBRATION_PLACE, WORLD_CALIBRATION_REMOVE
    from services.fusion import calibrate
    from services.fusion.pipeline import FusionError
    from services.world import scene

    t_start = time.monotonic()
    cams = [c for c in args.cameras.split(",") if c]
    frames: queue.SimpleQueue = queue.SimpleQueue()
    seen = [0]

    def on_frame(msg):
        seen[0] = max(seen[0], int(msg.frame))
        frames.put(msg)
    for cam in cams:
        bus.subscribe(camera_frames(cam), on_frame)
    bus.subscribe(CAMERA_TRIGGER, lambda t: seen.__setitem__(0, max(seen[0], int(t.count))))
    trigger = bus.publisher(CAMERA_TRIGGER)

    def world(endpoint, request) -> WorldReply:
        deadline = time.monotonic() + args.wait_services
        while True:  # the world may still be starting: its queryable can answer "Timeout" until it serves
            try:
                reply = bus.query(endpoint, request, timeout=5.0)
                break
            except QueryError as exc:
                if exc.kind == "bad_request" or time.monotonic() > deadline:
                    raise
                time.sleep(0.5)
        print(f"[{time.monotonic() - t_start:.1f} s] world: {reply.detail}")
        return reply

    yaw = args.yaw if args.yaw is not None else scene.CALIB_YAW_DEG
    placed = False
    try:
        if args.manual:
            input("Place the calibration object on the stage, then press Enter ")
        else:
            world(WORLD_CALIBRATION_PLACE, CalibrationObjectPlace(yaw_deg=yaw))  # always sent: the model below uses the same yaw
        placed = True
        _wait_for_cameras(bus, cams, args.wait_services)
        print(f"[{time.monotonic() - t_start:.1f} s] cameras live; capturing {args.rounds} round(s)")
        time.sleep(0.5)  # hear the latest frame number in use, so this round's number is new
        rounds = []
        with bar(max(1, args.rounds), "capture rounds", wanted(args), unit="round") as progress:
            for _ in range(max(1, args.rounds)):
                first = args.frame if args.frame is not None and not rounds else seen[0] + 1
                rounds.append(_capture_round(bus, trigger, frames, cams, first, args))
                progress.update()
                progress.write(f"[{time.monotonic() - t_start:.1f} s] round "
                               f"{next(iter(rounds[-1].values())).frame} complete")
    except (QueryError, TimeoutError) as exc:
        print(f"sculptbot calibrate: failed: {exc}" + (" (on hardware, use --manual)" if isinstance(exc, QueryError) else ""),
              file=sys.stderr)
        return 1
    finally:
        try:
            if placed and args.manual:
                input("Remove the calibration object, then press Enter ")
            elif placed:
                world(WORLD_CALIBRATION_REMOVE, CalibrationObjectRemove())
        except (QueryError, EOFError) as exc:
            print(f"sculptbot calibrate: warning: could not remove the calibration object: {exc}", file=sys.stderr)

    numbers = [next(iter(r.values())).frame for r in rounds]
    pts, normals, _ = _object_model(args, yaw)
    captures = {c: ([r[c].depth_mm for r in rounds], f.intrinsics, f.depth_scale_m) for c, f in rounds[0].items()}
    t0 = time.perf_counter()
    try:
        regs = calibrate.calibrate(captures, pts, normals, seed=args.seed, refine=args.refine)
    except FusionError as exc:
        print(f"sculptbot calibrate: failed: {exc}", file=sys.stderr)
        return 1
    calibrate.save(args.out, regs, note=f"sculptbot calibrate, frames {numbers}, object yaw {yaw} deg"
                   + (", camera-to-camera refined" if args.refine else ""))
    truth = {} if args.manual else _true_poses(bus, cams)
    print(f"registered {len(regs)} cameras from rounds {numbers} in {time.perf_counter() - t0:.1f} s; "
          f"wrote {args.out}")
    print("| camera | fitness | ICP rmse (mm) | rotation error (deg) | translation error (mm) |")
    print("|---|---|---|---|---|")
    for name, r in sorted(regs.items()):
        if name in truth:
            rot, trans = calibrate.pose_error(r.pose_robot_camera, truth[name])
            err = f"{rot:.3f} | {trans * 1000:.2f}"
        else:
            err = "unknown | unknown"
        print(f"| {name} | {r.fitness:.3f} | {r.rmse_m * 1000:.2f} | {err} |")
    if truth:
        print("(errors against the simulated cameras' true poses, from their services' configs)")
    return 0
