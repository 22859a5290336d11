"""The simulated FR3 of the world: franky-sim's headless MuJoCo robot, served on a loopback address.

Any franky/libfranka client (the arm service's `franky` backend, unchanged) connects to `SimRobot.address`
exactly as to a real Franka. The world reads what the arm actually did straight from MuJoCo:

- `readout()`: fingertip centre (midpoint between the fingers, at the height of the fingertip bottoms), yaw
  of the closing axis about z (degrees, wrapped to [-90, 90)), finger opening, and the TCP pose;
- a squeeze detector: when the fingers have closed (by at least `min_travel`) and come to rest, one
  `SqueezeEvent` per close carries the *executed* (x, y, z_tip, yaw_deg, width) from MuJoCo;
- a gripper hold (`hold_gripper=True`): from the moment the fingers start closing on a gripper command, the
  simulated gripper withholds its "command finished" reply until the squeeze event has fired and been
  released (`event.release()`), or `hold_timeout_s` passed. The arm cannot open, retreat or reply before the
  world has squeezed its clay, so a render made after the arm's grasp reply shows squeezed clay.

Rest means the opening changed by less than `rest_eps` per step for `rest_steps` steps: stricter than the
gripper server's own settle test, so the event carries the final width; the hold, engaged when closing
starts, keeps the reply from overtaking it. The clay is not in MuJoCo: the fingers touch nothing.
The simulation runs in a thread of this process (one MuJoCo step per millisecond, `realtime` scales the pace).
"""
from __future__ import annotations

import logging
import math
import queue
import random
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

log = logging.getLogger("sculptbot.world.robot")

DEFAULT_HOST = "127.0.0.2"  # libfranka's ports (1337, 1338) are fixed, so each sim needs its own address
_STEP_S = 0.001  # franky-sim steps MuJoCo at 1 kHz, libfranka's rate


@dataclass(frozen=True)
class SimReadout:
    """One snapshot, taken between two simulation steps (never half-updated)."""
    sim_time_s: float
    tip: np.ndarray  # (3,) fingertip centre: xy between the fingers, z of the lowest fingertip point
    yaw_deg: float  # closing axis about z, wrapped to [-90, 90); 0 = fingers close along robot x
    width: float  # finger opening, the Franka Hand's measure (sum of the two finger joints)
    # The end effector libfranka clients see: franky-sim's TCP (flange + 0.1034 m) moved by the client's
    # NE_T_EE (the arm service puts it at the fingertip bottoms, so then tcp == tip).
    tcp: np.ndarray  # (3,)
    tcp_quat_xyzw: np.ndarray  # (4,)

    @property
    def executed(self) -> np.ndarray:
        return np.array([*self.tip, self.yaw_deg, self.width])


@dataclass
class SqueezeEvent:
    """Fingers closed and at rest. Numbers are MuJoCo's (executed), not anything a client commanded."""
    index: int  # 1, 2, ... per SimRobot
    sim_time_s: float
    x: float
    y: float
    z_tip: float
    yaw_deg: float
    width: float
    held: bool = False  # the gripper's completion is withheld until release()
    _released: threading.Event = field(default_factory=threading.Event, repr=False)

    @property
    def executed(self) -> np.ndarray:
        """[x, y, z_tip, yaw_deg, width], the action as executed."""
        return np.array([self.x, self.y, self.z_tip, self.yaw_deg, self.width])

    def release(self) -> None:
        """Let the gripper report completion (the clay has been squeezed). Idempotent."""
        self._released.set()

    @property
    def released(self) -> bool:
        return self._released.is_set()


from sculptbot.interfaces.action import wrap_yaw as wrap_yaw_deg  # noqa: E402  (the gripper is symmetric)


class _SqueezeDetector:
    """Per-step state machine on the finger opening: open -> closing -> fire -> closed -> open.

    A close fires once the fingers are still (|dw| < rest_eps for rest_steps steps): the minimum width is held.
    If they start opening before that strict rest (no hold, the gripper replied after its own, looser settle),
    it fires on the first opening step, provided they had come roughly to rest (10 x rest_eps) first: a dip
    from a jolt that springs straight back never rests, and never fires."""

    def __init__(self, min_travel: float, rest_eps: float, rest_steps: int):
        self.min_travel, self.rest_eps, self.rest_steps = min_travel, rest_eps, rest_steps
        self.state, self.ref, self.prev = "open", None, None
        self.rest = self.loose = self.settled = 0

    def step(self, w: float) -> bool:
        """True exactly once per close. `state` turns "closing" on the step the fingers have closed by
        `min_travel` from the widest opening since the last squeeze."""
        prev, self.prev = self.prev, w
        if self.ref is None:
            self.ref = w
            return False
        if self.state == "open":
            self.ref = max(self.ref, w)
            if w < self.ref - self.min_travel:
                self.state, self.rest, self.loose, self.settled = "closing", 0, 0, 0
        elif self.state == "closing":
            if w >= self.ref - self.min_travel:  # sprang back open (fingers jolted by a fast arm motion)
                self.state = "open"
                return False
            dw = w - prev
            self.rest = self.rest + 1 if abs(dw) < self.rest_eps else 0
            self.loose = self.loose + 1 if abs(dw) < 10 * self.rest_eps else 0
            self.settled = max(self.settled, self.loose)
            reopening = dw > 10 * self.rest_eps and self.settled >= self.rest_steps
            if self.rest >= self.rest_steps or reopening:
                self.state, self.ref = "closed", min(w, prev)
                return True
        elif w > self.ref + self.min_travel:  # closed, and reopened: arm again
            self.state, self.ref = "open", w
        return False


def _random_loopback():
    """Endless random 127.x.y.z candidates (tests and parallel worlds must not collide). Own generator: the
    global random state stays untouched."""
    rng = random.Random()
    while True:
        yield f"127.{rng.randint(1, 254)}.{rng.randint(0, 255)}.{rng.randint(1, 254)}"


class SimRobot:
    """franky-sim's MuJoCo FR3 on a loopback address, with read-outs, a squeeze detector and a gripper hold.

    host: the address to serve on (None: a free random 127.x.y.z); realtime: 1.0 = wall-clock pace, 0.5 =
    twice as fast when the CPU allows, 0 = as fast as possible. on_squeeze(event) runs on a dispatcher
    thread (it may take long, e.g. run the clay simulation, then call event.release())."""

    def __init__(self, host: str | None = DEFAULT_HOST, realtime: float = 1.0,
                 on_squeeze: Callable[[SqueezeEvent], None] | None = None, hold_gripper: bool = False,
                 hold_timeout_s: float = 30.0, min_travel: float = 0.005, rest_steps: int = 50,
                 rest_eps: float = 1e-6, readout_every: int = 5):
        self.host, self.realtime = host, realtime
        self.on_squeeze, self.hold_gripper, self.hold_timeout_s = on_squeeze, hold_gripper, hold_timeout_s
        self._detector = _SqueezeDetector(min_travel, rest_eps, rest_steps)
        self._readout_every = readout_every
        self._lock = threading.Lock()
        self._readout: SimReadout | None = None
        self._events: list[SqueezeEvent] = []
        self._event_cv = threading.Condition(self._lock)
        self._hold: SqueezeEvent | None = None  # fired, held until released
        self._hold_closing = False  # closing under a gripper command: held until the event fires
        self._hold_since = 0.0
        self._reflex_armed = False
        self._gripper_fault_armed = ""  # which gripper command to fail (inject_gripper_failure); "": none
        self._running = threading.Event()
        self._thread: threading.Thread | None = None
        self._dispatch_q: queue.SimpleQueue = queue.SimpleQueue()
        self._dispatcher: threading.Thread | None = None
        self._sim = self._server = self._robot = None
        self.steps = 0
        self.error = ""

    # ------------------------------------------------------------------------------------ lifecycle
    def start(self) -> str:
        """Build the MuJoCo scene, bind the libfranka server, start stepping. Returns the address."""
        import franky_sim  # heavy (pinocchio, mujoco): only when a world actually simulates the robot
        from franky_sim.mujoco_simulator import MujocoSimulator

        self._sim = MujocoSimulator()
        self._sim.init()
        self._robot = self._sim.add_robot()
        candidates = [self.host] if self.host else _random_loopback()
        self._server = franky_sim.SimulationServer(self._sim, hostname_candidates=candidates)
        try:
            self._server.init()
        except OSError as exc:
            self._sim.cleanup()
            raise OSError(f"cannot serve the simulated robot on {self.host or 'a random loopback address'} "
                          f"(ports 1337/1338; another simulator there?): {exc}") from exc
        self._bind_mujoco()
        self._install_gripper_hold()
        self._take_readout()
        self._running.set()
        self._thread = threading.Thread(target=self._loop, name="sim-robot", daemon=True)
        self._thread.start()
        self._dispatcher = threading.Thread(target=self._dispatch, name="sim-robot-squeeze", daemon=True)
        self._dispatcher.start()
        log.info("simulated FR3 serving libfranka on %s", self.address)
        return self.address

    def stop(self) -> None:
        self._running.clear()
        if self._thread is not None:
            self._thread.join(5)
        with self._lock:
            if self._hold is not None:
                self._hold.release()
            self._hold_closing = False
        self._dispatch_q.put(None)
        if self._dispatcher is not None:
            self._dispatcher.join(5)
        if self._server is not None:
            self._server.cleanup()  # closes the sockets: clients see the robot go away
            self._sim.cleanup()
        self._thread = self._dispatcher = self._server = None

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.stop()

    @property
    def address(self) -> str:
        """What a franky client connects to: franky.Robot(address), franky.Gripper(address)."""
        return self._robot.hostname

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # ------------------------------------------------------------------------------------ read-outs
    def readout(self) -> SimReadout:
        with self._lock:
            return self._readout

    @property
    def fingertip_offset(self) -> float:
        """How far the fingertip bottoms lie below franky-sim's TCP along the hand axis (m): the arm
        service's `fingertip_offset_m` for this robot."""
        return self._tip_offset

    def squeezes(self) -> list[SqueezeEvent]:
        with self._lock:
            return list(self._events)

    def wait_squeeze(self, count: int, timeout: float) -> SqueezeEvent | None:
        """Block until `count` squeezes have happened in total; the count-th event, or None on timeout."""
        with self._event_cv:
            self._event_cv.wait_for(lambda: len(self._events) >= count, timeout)
            return self._events[count - 1] if len(self._events) >= count else None

    # ------------------------------------------------------------------------------------ fault injection
    def inject_reflex(self) -> None:
        """Abort the current (or the next) arm motion the way a real reflex does: the server answers the Move
        with kReflexAborted and stops, so libfranka raises ControlException in the client."""
        with self._lock:
            self._reflex_armed = True

    def inject_gripper_failure(self, command: str = "any") -> None:
        """Fail the current (or the next) gripper command the way a real gripper fails one (fingers blocked, a
        gripper fault): the fingers stop where they are and the command is answered kFail, so franky's
        future reports no success. command: "move" (opening) or "grasp" (closing) fails only that kind."""
        if command not in ("any", "move", "grasp"):
            raise ValueError(f"command must be any, move or grasp, not {command!r}")
        with self._lock:
            self._gripper_fault_armed = command

    # ------------------------------------------------------------------------------------ internals
    def _bind_mujoco(self) -> None:
        import mujoco
        m, d = self._sim.model, self._sim.data
        self._m, self._d = m, d
        self._finger_q = [m.jnt_qposadr[m.joint(f"robot0_finger_joint{i}").id] for i in (1, 2)]
        self._finger_joint = m.joint("robot0_finger_joint1").id
        fingers = [m.body(f"robot0_{s}_finger").id for s in ("left", "right")]
        # The fingertip pads: the box collision geoms of the two finger bodies.
        self._pads = [g for g in range(m.ngeom)
                      if m.geom_bodyid[g] in fingers and m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX]
        self._main_pads = [max((g for g in self._pads if m.geom_bodyid[g] == b), key=lambda g: m.geom_size[g][2])
                           for b in fingers]
        self._corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
        r = self._take_readout_now()
        # Offset measured along the hand axis (the hand points straight down at franky-sim's start pose).
        self._tip_offset = float(r.tcp[2] - r.tip[2])

    def _take_readout_now(self) -> SimReadout:
        m, d = self._m, self._d
        # Lowest pad corner: a box corner c (geom frame) is at height xpos_z + (R c)_z = xpos_z + c . R[2].
        low = min(float(d.geom_xpos[g][2] + np.min((self._corners * m.geom_size[g]) @ d.geom_xmat[g][6:9]))
                  for g in self._pads)
        mid = 0.5 * (d.geom_xpos[self._main_pads[0]] + d.geom_xpos[self._main_pads[1]])
        axis = d.xaxis[self._finger_joint]  # the finger slide axis, world frame: the closing direction
        yaw = wrap_yaw_deg(math.degrees(math.atan2(axis[1], axis[0])))
        width = float(d.qpos[self._finger_q[0]] + d.qpos[self._finger_q[1]])
        pose = self._robot.kinematics(np.array(self._robot.inner_state.q))
        quat = _rot_to_quat_xyzw(pose.rotation)
        return SimReadout(self.steps * _STEP_S, np.array([mid[0], mid[1], low]), yaw, width,
                          np.array(pose.translation), quat)

    def _take_readout(self) -> None:
        r = self._take_readout_now()
        with self._lock:
            self._readout = r

    def _install_gripper_hold(self) -> None:
        """While a squeeze is held, skip the gripper server's settle check: its reply stays pending."""
        gripper = self._server.robot_servers[0].gripper_server
        check = gripper._check_motion_state

        def held_check():
            if self._gripper_fault_armed and gripper._pending_command_id is not None and (
                    self._gripper_fault_armed in ("any", gripper._pending_command_type.name[1:].lower())):
                return self._fail_gripper_command(gripper)
            if not self._hold_closing and self._hold is None:
                return check()
            if time.monotonic() - self._hold_since > self.hold_timeout_s:
                log.warning("squeeze not released within %.0f s: letting the gripper finish", self.hold_timeout_s)
            elif self._hold is None or not self._hold.released:
                return None  # withheld: the settle count does not advance, so no reply goes out
            self._hold, self._hold_closing = None, False
            return check()
        gripper._check_motion_state = held_check

    def _fail_gripper_command(self, gripper) -> None:
        from franky_sim.franka_gripper_protocol import GripperCommandStatus
        from franky_sim.franka_gripper_server import _MotionState
        from franky_sim.franka_server import BaseCommand
        gripper._robot.set_hand_goal(gripper._robot.hand_width, 0.05, 70.0)   # as its own stop(): held where it is
        BaseCommand.send_response(gripper._pending_tcp_socket, gripper._pending_command_type,
                                  gripper._pending_command_id, GripperCommandStatus.kFail,
                                  command_type_struct="H", status_type_struct="H")
        log.info("injected a failure into gripper command %d", gripper._pending_command_id)
        gripper._motion_state, gripper._settling_steps = _MotionState.IDLE, 0
        gripper._pending_command_id = gripper._pending_tcp_socket = gripper._pending_command_type = None
        with self._lock:
            self._gripper_fault_armed = ""
            self._hold_closing = False   # no squeeze follows: the fingers stopped short of rest

    def _loop(self) -> None:
        try:
            while self._running.is_set():
                t0 = time.perf_counter()
                self._server.run_once(False)
                self.steps += 1
                self._after_step()
                pause = _STEP_S * self.realtime - (time.perf_counter() - t0)
                if pause > 0:
                    time.sleep(pause)
        except Exception as exc:  # reported through .error and .running; the world decides what to do
            self.error = f"{type(exc).__name__}: {exc}"
            log.exception("simulated robot stopped")

    def _after_step(self) -> None:
        d = self._d
        width = float(d.qpos[self._finger_q[0]] + d.qpos[self._finger_q[1]])
        was = self._detector.state
        fired = self._detector.step(width)
        if was == "open" and self._detector.state == "closing" and self.hold_gripper and self._gripper_busy():
            self._hold_closing, self._hold_since = True, time.monotonic()
        elif was == "closing" and self._detector.state == "open" and self._hold_closing and self._hold is None:
            # Opened again before they came to rest (a client that died mid-close, its successor opening the
            # fingers; a jolt): no squeeze fires for this close, so there is nothing to withhold the next
            # gripper reply for (it waited out hold_timeout_s, as long as the arm's own gripper deadline).
            self._hold_closing = False
        if fired or self.steps % self._readout_every == 0:
            self._take_readout()
        if fired:
            self._fire(self.readout())
        if self._reflex_armed:
            self._maybe_reflex()

    def _gripper_busy(self) -> bool:
        return self._server.robot_servers[0].gripper_server._pending_command_id is not None

    def _fire(self, r: SimReadout) -> None:
        with self._lock:
            ev = SqueezeEvent(len(self._events) + 1, r.sim_time_s, float(r.tip[0]), float(r.tip[1]),
                              float(r.tip[2]), r.yaw_deg, r.width, held=self._hold_closing)
            self._events.append(ev)
            if ev.held:
                self._hold = ev
            self._event_cv.notify_all()
        self._dispatch_q.put(ev)

    def _maybe_reflex(self) -> None:
        from franky_sim.franka_robot_protocol import BaseCommand, MoveStatus, RobotCommand
        rs = self._server.robot_servers[0]
        motion = rs.current_motion_id
        if not motion:
            return
        rs.stop_motion(send_preemption_signal=False)
        BaseCommand.send_response(rs._tcp_socket, RobotCommand.kMove, motion, MoveStatus.kReflexAborted)
        rs.reset_current_motion_id()  # robot_mode leaves kMove: libfranka then reads the abort and raises
        with self._lock:
            self._reflex_armed = False
        log.info("injected a reflex into motion %d", motion)

    def _dispatch(self) -> None:
        while (ev := self._dispatch_q.get()) is not None:
            if self.on_squeeze is None:
                ev.release()
                continue
            try:
                self.on_squeeze(ev)
            except Exception:
                log.exception("on_squeeze failed; releasing the gripper")
                ev.release()


def _rot_to_quat_xyzw(rot: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation
    return Rotation.from_matrix(np.asarray(rot)).as_quat()
