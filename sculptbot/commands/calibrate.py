"""`sculptbot calibrate`: camera poses in the robot frame from the calibration object, over the bus.

Simulation: the world places the object (WorldCommand "place_calibration_object" on "world/command"), one
capture round is triggered (Tick on "camera/trigger"; its count is the frame number), the object's model
is registered into each camera's cloud (services/fusion/calibrate.py), the file is written and the object
removed. The estimated poses are compared with the simulated cameras' true ones (scene.default_cameras()).
Hardware: --manual asks a person to place and remove the object instead, and --model gives its mesh.
"""
from __future__ import annotations

import queue
import sys
import time

import numpy as np

from sculptbot.bus import add_bus_args, config_from_args


def register(sub) -> None:
    from services.fusion import DEFAULT_CALIBRATION
    p = sub.add_parser("calibrate", help="calibrate the cameras with the calibration object")
    p.add_argument("--cameras", default="cam0,cam1,cam2,cam3", help="comma-separated camera names")
    p.add_argument("--out", default=DEFAULT_CALIBRATION, help=f"calibration file (default {DEFAULT_CALIBRATION})")
    p.add_argument("--yaw", type=float, default=None, help="object yaw on the stage (deg; default: the world's)")
    p.add_argument("--frame", type=int, default=None,
                   help="frame number of the capture round (default: one above the highest seen on the bus)")
    p.add_argument("--manual", action="store_true", help="a person places the object (hardware)")
    p.add_argument("--model", default=None, help="object mesh file (hardware; default: the simulated object)")
    p.add_argument("--refine", action="store_true", help="camera-to-camera refinement after registration")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--timeout", type=float, default=15.0, help="seconds to wait for the round's frames")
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


def cmd_calibrate(args) -> int:
    from sculptbot.bus import Bus, QueryError
    from sculptbot.schemas import CameraFrame, Tick, WorldCommand, WorldReply
    from services.fusion import calibrate
    from services.fusion.pipeline import FusionError
    from services.world import scene

    cams = [c for c in args.cameras.split(",") if c]
    bus = Bus(config_from_args(args))
    frames: queue.SimpleQueue = queue.SimpleQueue()
    seen = [0]

    def on_frame(msg):
        seen[0] = max(seen[0], int(msg.frame))
        frames.put(msg)
    for cam in cams:
        bus.subscribe(f"camera/{cam}/frames", on_frame, CameraFrame)
    bus.subscribe("camera/trigger", lambda t: seen.__setitem__(0, max(seen[0], int(t.count))), Tick)

    def world(command: str, **kw) -> WorldReply:
        reply = bus.query("world/command", WorldCommand(command=command, args=kw or None), WorldReply, 10.0)
        print(f"world: {reply.detail}")
        return reply

    try:
        if args.manual:
            input("Place the calibration object on the stage, then press Enter ")
        else:
            world("place_calibration_object", **({"yaw_deg": args.yaw} if args.yaw is not None else {}))
        time.sleep(0.5)  # hear the latest frame number in use, so this round's number is new
        frame = args.frame if args.frame is not None else seen[0] + 1
        bus.publisher("camera/trigger", Tick).put(Tick(count=frame, value=0.0))
        got: dict[str, CameraFrame] = {}
        deadline = time.monotonic() + args.timeout
        while len(got) < len(cams) and time.monotonic() < deadline:
            try:
                msg = frames.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                break
            if msg.frame == frame and msg.camera in cams:
                got[msg.camera] = msg
        missing = sorted(set(cams) - set(got))
        if missing:
            print(f"error: no frame {frame} from {missing} within {args.timeout} s", file=sys.stderr)
            return 1
    except QueryError as exc:
        print(f"error: the world did not answer: {exc} (on hardware, use --manual)", file=sys.stderr)
        return 1
    finally:
        try:
            if args.manual:
                input("Remove the calibration object, then press Enter ")
            else:
                world("remove_calibration_object")
        except (QueryError, EOFError) as exc:
            print(f"warning: could not remove the calibration object: {exc}", file=sys.stderr)

    yaw = args.yaw if args.yaw is not None else scene.CALIB_YAW_DEG
    pts, normals, _ = _object_model(args, yaw)
    captures = {c: (f.depth_mm, f.intrinsics, f.depth_scale_m) for c, f in got.items()}
    t0 = time.perf_counter()
    try:
        regs = calibrate.calibrate(captures, pts, normals, seed=args.seed, refine=args.refine)
    except FusionError as exc:
        print(f"error: {exc}", file=sys.stderr)
        bus.close()
        return 1
    calibrate.save(args.out, regs, note=f"sculptbot calibrate, frame {frame}, object yaw {yaw} deg"
                   + (", camera-to-camera refined" if args.refine else ""))
    truth = {c.name: c.pose_world_camera for c in scene.default_cameras()}
    print(f"registered {len(regs)} cameras in {time.perf_counter() - t0:.1f} s; wrote {args.out}")
    print("| camera | fitness | ICP rmse (mm) | rotation error (deg) | translation error (mm) |  "
          "(errors vs scene.default_cameras(), the simulated cameras' true poses)")
    print("|---|---|---|---|---|")
    for name, r in sorted(regs.items()):
        if name in truth and not args.manual:
            rot, trans = calibrate.pose_error(r.pose_robot_camera, truth[name])
            err = f"{rot:.3f} | {trans * 1000:.2f}"
        else:
            err = "n/a | n/a"
        print(f"| {name} | {r.fitness:.3f} | {r.rmse_m * 1000:.2f} | {err} |")
    bus.close()
    return 0
