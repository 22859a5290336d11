"""`sculptbot calibrate`: camera poses in the robot frame from the calibration object, over the bus.

Simulation: the world places the object (CalibrationObjectPlace on "world/calibration_object/place"),
--rounds capture rounds are triggered (Tick on "camera/trigger"; its count is the frame number, one above
the highest seen on the bus), the object's model is registered into each camera's pooled points
(services/fusion/calibrate.py), the file is written and the object removed. The estimated poses are
compared with the simulated cameras' true ones, read from the camera services' descriptions.
Hardware: --manual asks a person to place and remove the object instead, and --model gives its mesh (read
and checked with the other arguments, before anything is placed or captured).
Failures name what failed: cameras not live (with the namespace and the live ones), no service at all on the
namespace (with the namespaces that have some), each camera that did not register or stopped delivering
frames mid-capture (with its reason); the cameras that registered are written all the same (exit 1), and
cameras not calibrated now keep the poses they had in --out. Interrupted, it still takes the object off.
"""
from __future__ import annotations

import os
import queue
import sys
import time

import numpy as np

from sculptbot.apps.arg_types import int_in, number_in, positive_seconds
from sculptbot.apps.progress import add_progress_arg, bar, wanted
from sculptbot.runtime.session import add_bus_args, config_from_args
from sculptbot.runtime.signals import DeferredStop
from sculptbot.interfaces.topics import CAMERA_TRIGGER, camera_frames


def register(sub) -> None:
    from services.fusion import DEFAULT_CALIBRATION
    p = sub.add_parser("calibrate", help="calibrate the cameras with the calibration object")
    p.add_argument("--cameras", default="cam0,cam1,cam2,cam3", help="comma-separated camera names")
    p.add_argument("--out", default=DEFAULT_CALIBRATION, help=f"calibration file (default {DEFAULT_CALIBRATION})")
    # Ranged here: a NaN yaw was refused only by the world's schema, after connecting ("failed", exit 1), and a
    # frame number below 1 was ignored by the cameras, so the command waited --timeout for a round never taken.
    p.add_argument("--yaw", type=number_in(-360.0, 360.0, " deg"), default=None,
                   help="object yaw on the stage (deg; default scene.CALIB_YAW_DEG)")
    p.add_argument("--frame", type=int_in(1, 2**62), default=None,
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
        mesh = getattr(args, "model_mesh", None) or calibrate.load_mesh(args.model)  # checked by _check_args
        pts, normals = calibrate.sample_mesh(*mesh, 0.001, args.seed)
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


def _nobody_there(bus, waited: float) -> str:
    """Why nothing answers when no service at all is live on the namespace, naming it (and others in use)."""
    from sculptbot.runtime.status import other_namespaces
    others = other_namespaces(bus)
    where = (f"; services are live on robot namespace(s) {', '.join(repr(o) for o in others)}: "
             f"--robot {others[0]}?" if others else "; is the cell up, and is --robot right?")
    return f"no service is running on robot namespace {bus.cfg.robot!r} (none live after {waited:.0f} s{where})"


def _wait_for_cameras(bus, tokens, cams: list[str], seconds: float) -> None:
    """Until a service for each camera is live (a service named after it, how the launcher names them, or a
    camera service configured with that name), or `seconds`: then TimeoutError naming the cameras not live,
    the namespace, and the cameras that are."""
    deadline = time.monotonic() + seconds
    missing = list(cams)
    while True:
        missing = [c for c in cams if c not in {name for name, _ in tokens.current()}]
        if not missing or time.monotonic() >= deadline:
            break
        time.sleep(0.1)
    if not missing:
        return
    infos = bus.service_infos(timeout=1.0)
    cameras = sorted({str((i.config or {}).get("name") or i.service) for i in infos if i.kind == "camera"})
    missing = [c for c in missing if c not in cameras]
    if not missing:
        return
    if not tokens.current() and not infos:
        raise TimeoutError(_nobody_there(bus, seconds))
    others = sorted({name for name, _ in tokens.current()} - set(cameras))
    raise TimeoutError(f"camera(s) {', '.join(missing)} not live on robot namespace {bus.cfg.robot!r} after "
                       f"{seconds:.0f} s (live cameras: {', '.join(cameras) or 'none'}; other live services: "
                       f"{', '.join(others) or 'none'}); check --cameras and --robot. A camera process that is stopped "
                       "or hung looks the same (it answers no liveliness query): `up` restarts it after its "
                       "watchdog_s")


class IncompleteRound(TimeoutError):
    """No round had a frame from every camera within --timeout: `got` is the fullest round (camera -> frame),
    `tried` the frame numbers triggered, `heard` the cameras that sent a frame of any of them."""

    def __init__(self, text: str, got: dict, tried: range, heard: frozenset = frozenset()):
        super().__init__(text)
        self.got, self.tried, self.heard = got, tried, heard


def _capture_round(bus, trigger, frames: queue.SimpleQueue, cams: list[str], first: int, args) -> dict:
    """Trigger rounds first, first+1, ... until one of them has a frame from every camera; IncompleteRound
    after --timeout."""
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
    raise IncompleteRound(f"no complete round within {args.timeout:g} s (missing {', '.join(sorted(set(cams) - set(best)))})",
                          best, range(first, frame), frozenset(c for got in rounds.values() for c in got))


def cmd_calibrate(args) -> int:
    from sculptbot.runtime.bus import Bus
    _check_args(args)
    bus = Bus(config_from_args(args))
    try:
        return _calibrate(args, bus)
    finally:
        bus.close()  # an open session keeps the process alive


def _check_args(args) -> None:
    """What would otherwise fail only after the capture rounds: refused first, naming the flag. The --model
    mesh is read and checked here (args.model_mesh), before the object is placed or anything captured."""
    if not [c for c in args.cameras.split(",") if c.strip()]:
        raise SystemExit(f"calibrate: --cameras {args.cameras!r} names no camera (e.g. cam0,cam1,cam2,cam3)")
    folder = os.path.dirname(os.path.abspath(args.out))
    if not os.path.isdir(folder):
        raise SystemExit(f"calibrate: --out {args.out}: no folder {folder} to write it in")
    if os.path.isdir(args.out):
        raise SystemExit(f"calibrate: --out {args.out} is a folder; give the calibration file's path")
    from services.fusion.calibrate import is_calibration
    if os.path.exists(args.out) and os.path.getsize(args.out) and not is_calibration(args.out):
        raise SystemExit(f"calibrate: --out {args.out} exists and is not a calibration file; it would be replaced. "
                         "Give another --out, or move it away")
    from sculptbot.runtime.files import probe_writable
    try:   # where the file is written (through a link, beside its target): found out after the capture, it was
        probe_writable(os.path.dirname(os.path.realpath(args.out)))   # "Permission denied: '/x/.cal.yaml.3f...tmp'"
    except OSError as exc:
        raise SystemExit(f"calibrate: --out {args.out}: cannot write in {os.path.dirname(os.path.realpath(args.out))} "
                         f"({exc.strerror or exc}); give a writable --out") from None
    if args.model is not None:
        from services.fusion import calibrate
        from services.fusion.pipeline import FusionError
        try:
            args.model_mesh = calibrate.load_mesh(args.model)
        except FusionError as exc:
            raise SystemExit(f"calibrate: --model {exc}") from None


def _calibrate(args, bus) -> int:
    from sculptbot.runtime.bus import QueryError
    from sculptbot.interfaces import CalibrationObjectPlace, CalibrationObjectRemove, WorldReply
    from sculptbot.interfaces.topics import WORLD_CALIBRATION_PLACE, WORLD_CALIBRATION_REMOVE
    from sculptbot.runtime.status import LiveTokens
    from services.world import scene

    t_start = time.monotonic()
    cams = [c.strip() for c in args.cameras.split(",") if c.strip()]
    tokens = LiveTokens(bus)  # from now on: who is live on this namespace, to say so when something is not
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
        start = time.monotonic()
        deadline = start + args.wait_services
        while True:  # the world may still be starting: a query waits for it up to --wait-services
            try:
                # One query for all the time left: Bus.query resends it while no route is known, and says at
                # once (after its 8 s namespace check) when no service at all is live on the namespace.
                reply = bus.query(endpoint, request, timeout=max(deadline - time.monotonic(), 1.0))
                break
            except QueryError as exc:
                if exc.kind not in ("bad_request", "missing") and time.monotonic() < deadline - 0.1:
                    time.sleep(0.5)
                    continue
                live = sorted({name for name, _ in tokens.current()})
                if exc.kind == "bad_request":
                    raise
                if not live:
                    raise QueryError(_nobody_there(bus, time.monotonic() - start), "missing") from None
                text = str(exc) if "(live: " in str(exc) else \
                    f"{exc} (live on robot namespace {bus.cfg.robot!r}: {', '.join(live)})"
                raise QueryError(text + (" No world: on hardware, use --manual." if "world" not in live else ""),
                                 exc.kind) from None
        print(f"[{time.monotonic() - t_start:.1f} s] world: {reply.detail}")
        return reply

    yaw = args.yaw if args.yaw is not None else scene.CALIB_YAW_DEG
    placed = False
    lost: dict[str, str] = {}   # camera -> why it stopped delivering frames during the capture
    try:
        if args.manual:
            try:
                input("Place the calibration object on the stage, then press Enter ")
            except EOFError:   # stdin closed or at its end (a script, `< /dev/null`): no one to press Enter
                raise SystemExit("calibrate: --manual waits for Enter once the object is on the stage, and again once "
                                 "it is removed, on standard input, which is closed; run it in a terminal, or pipe "
                                 "two newlines in") from None
        else:
            placed = True   # before the reply: an interrupt while the world places it still takes it off
            try:
                world(WORLD_CALIBRATION_PLACE, CalibrationObjectPlace(yaw_deg=yaw))  # always sent: the model below uses the same yaw
            except QueryError as exc:
                placed = exc.kind not in ("missing", "bad_request")   # no world got it: nothing to take off
                raise
        placed = True
        _wait_for_cameras(bus, tokens, cams, args.wait_services)
        print(f"[{time.monotonic() - t_start:.1f} s] cameras {', '.join(cams)} live; capturing {args.rounds} round(s)")
        time.sleep(0.5)  # hear the latest frame number in use, so this round's number is new
        rounds, capturing = [], list(cams)
        with bar(max(1, args.rounds), "capture rounds", wanted(args), unit="round") as progress:
            for _ in range(max(1, args.rounds)):
                first = args.frame if args.frame is not None and not rounds else seen[0] + 1
                try:
                    rounds.append(_capture_round(bus, trigger, frames, capturing, first, args))
                    done = "complete"
                except IncompleteRound as exc:
                    # A camera that was live and stopped delivering (killed, hung, restarting) fails as a camera
                    # that does not register does: the others are calibrated all the same, it keeps its pose.
                    if not exc.got:
                        raise
                    gone = [c for c in capturing if c not in exc.got]
                    tried = f"rounds {exc.tried.start}..{exc.tried.stop - 1} within --timeout {args.timeout:g} s"
                    for c in gone:
                        lost[c] = (f"sent frames of {tried}, but none of the round the others completed (out of "
                                   "step with them?)" if c in exc.heard else
                                   f"sent no frame of {tried} (stopped, hung or restarting? `sculptbot status`)")
                    capturing = [c for c in capturing if c in exc.got]
                    rounds.append(exc.got)
                    done = f"complete without {', '.join(gone)}: calibrating the others"
                progress.update()
                progress.write(f"[{time.monotonic() - t_start:.1f} s] round "
                               f"{next(iter(rounds[-1].values())).frame} {done}")
    except (QueryError, TimeoutError) as exc:
        print(f"sculptbot calibrate: failed: {exc}", file=sys.stderr)
        return 1
    finally:
        if placed and args.manual:
            try:
                input("Remove the calibration object, then press Enter ")
            except EOFError:
                print("sculptbot calibrate: warning: standard input closed: remove the calibration object from the "
                      "stage", file=sys.stderr)
        elif placed:
            # A Ctrl-C (or SIGTERM) that landed in the removal left the object on the stage and the clay off it:
            # later rounds fused no clay, the world refused squeezes. Held until it is off; a second one stops at once.
            with DeferredStop() as stop:
                try:
                    world(WORLD_CALIBRATION_REMOVE, CalibrationObjectRemove())
                except QueryError as exc:
                    print(f"sculptbot calibrate: warning: could not remove the calibration object: {exc}",
                          file=sys.stderr)
            if stop.requested is not None:
                stop.deliver()

    return _register(args, rounds, yaw, lambda: {} if args.manual else _true_poses(bus, cams), lost)


def _register(args, rounds: list[dict], yaw: float, true_poses, lost: dict[str, str] | None = None) -> int:
    """Register each camera's pooled rounds, write --out, print the table; 1 if any camera failed (the ones
    that registered are written all the same). true_poses(): camera -> its true pose (simulation). lost:
    camera -> why it stopped delivering frames mid-capture (failed; registered from no round)."""
    from services.fusion import calibrate
    from services.fusion.pipeline import FusionError

    numbers = [next(iter(r.values())).frame for r in rounds]
    calibrate.import_open3d()   # the first import of open3d (scene's too): a Ctrl-C in it stays a Ctrl-C
    pts, normals, _ = _object_model(args, yaw)
    lost = dict(lost or {})
    captures = {c: ([r[c].depth_mm for r in rounds], f.intrinsics, f.depth_scale_m) for c, f in rounds[0].items()
                if c not in lost}
    t0 = time.perf_counter()
    failed: dict[str, str] = {}
    try:
        regs = calibrate.calibrate(captures, pts, normals, seed=args.seed, refine=args.refine)
    except calibrate.CalibrationFailed as exc:  # the cameras that registered are kept: each is its own fit
        regs, failed = exc.registered, exc.failed
    except FusionError as exc:
        print(f"sculptbot calibrate: failed: {exc}", file=sys.stderr)
        return 1
    failed.update(lost)
    for name, r in regs.items():   # saved, so fusion refuses frames from another device at this pose
        r.serial = str(getattr(rounds[0][name], "serial", "") or "")
    hint = f" Or is --model {args.model} not the object on the stage?" if args.model else ""
    for name, why in sorted(failed.items()):
        print(f"sculptbot calibrate: failed: {name}: {why}" + (hint if "registration failed" in why else ""),
              file=sys.stderr)
    if not regs:
        print(f"sculptbot calibrate: no camera registered; {args.out} left as it was", file=sys.stderr)
        return 1
    # A camera not calibrated now (it failed, or is not in --cameras) keeps the pose it had in --out, if any:
    # fusion still starts with every camera it had.
    kept = {name: e for name, e in calibrate.previous_entries(args.out).items() if name not in regs}
    calibrate.save(args.out, regs, kept=kept, note=f"sculptbot calibrate, frames {numbers}, object yaw {yaw} deg"
                   + (", camera-to-camera refined" if args.refine else "")
                   + (f"; not recalibrated (failed): {sorted(failed)}" if failed else ""))
    truth = true_poses()
    print(f"registered {len(regs)} of {len(captures) + len(lost)} cameras from rounds {numbers} in "
          f"{time.perf_counter() - t0:.1f} s; wrote {args.out}")
    for name in sorted(failed):
        print(f"{name}: FAILED, " + (f"its previous pose (calibrated {kept[name]['kept_from']}) kept in {args.out}"
                                     if name in kept else
                                     f"no pose for it in {args.out}: fusion refuses to start with it until it is "
                                     "calibrated"))
    others = sorted(set(kept) - set(failed))
    if others:
        print(f"not in --cameras, kept as they were in {args.out}: {', '.join(others)}")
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
    return 1 if failed else 0
