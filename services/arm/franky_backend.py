"""The `franky` backend: a real Franka (FR3, or a Panda with a franky built on libfranka < 0.10) or franky-sim.

Fingertip frame: libfranka's nominal end effector (NE) is the Franka Hand TCP configured in Desk (0.1034 m
below the flange, between the fingers). `connect()` sets NE_T_EE to a translation of `fingertip_offset` along
the hand's z axis, so franky's end effector *is* the fingertip centre at the height of the fingertip bottoms:
a commanded z is a fingertip-bottom height, straight-line motions are straight for the fingertips, and
rotations turn about them. Measured poses are forward kinematics of the measured joint angles
(`model.pose(EndEffector, state)`), which on a real robot equals O_T_EE; franky-sim's O_T_EE is the
*desired* pose (its kinematics buffer is shared), so O_T_EE itself would hide the tracking error.

Every call into franky is bounded: libfranka blocks forever on some calls when the robot vanishes mid-session
(error recovery, a move's first state, a gripper command whose reply never comes), so calls run with a
deadline and a stuck connection is dropped.

Dropping a connection never frees its franky objects: a franky Gripper holds the future of its last command
and, when freed, waits for that command's thread, which may sit in franka::Gripper::move forever; Python
frees it holding the GIL, so the whole process would freeze (no heartbeat, SIGTERM ignored), and freeing a
Robot whose motion thread still runs aborts the process (std::terminate). So the Robot, the Gripper, every
unfinished gripper future and whatever a call past its deadline still holds go to `_ABANDONED`, kept for the
life of the process. franky has no close(); what frees the robot's single connection (the robot and its
gripper serve one client at a time) is shutting down this process's TCP sockets to the robot's libfranka
ports (`release_connections`): libfranka's blocked calls then fail at once ("TCP connection got
interrupted"), their threads end, and the next connect is accepted.
"""
from __future__ import annotations

import ctypes
import logging
import os
import socket
import threading
import time
from dataclasses import dataclass

import numpy as np

from sculptbot.interfaces.cell import LIBFRANKA_PORTS  # the robot's and the gripper's TCP ports
from sculptbot.runtime import config_types
from services.arm.backend import ArmBackend, Progress, RobotError, quat_to_yaw_deg, wrap_yaw_deg, yaw_to_quat_xyzw

log = logging.getLogger("sculptbot.arm.franky")

STATE_CHECK_S = 0.5  # while a gripper command runs, the gripper's state is read this often: a vanished robot
# then drops the connection within about a second (libfranka's UDP timeout), not at the command's deadline

# franky objects of dropped connections and of calls abandoned past their deadline: never freed, for the life
# of the process (see the module docstring: freeing one whose native thread still runs freezes or aborts the
# process). The extra reference keeps even interpreter shutdown from freeing them.
_ABANDONED: list = []
ctypes.pythonapi.Py_IncRef(ctypes.py_object(_ABANDONED))


def _abandon(*objects) -> None:
    _ABANDONED.extend(o for o in objects if o is not None)


def release_connections(host: str) -> int:
    """Shut down every TCP socket of this process connected to `host`'s libfranka ports (the robot's and the
    gripper's connection, and any connection attempt still stuck in its handshake); the number shut down.

    Only sockets whose peer is `host` on port 1337 or 1338 are touched (a simulated robot served by this
    process has the client's ephemeral port as peer). The descriptors stay open (their franky objects are
    abandoned, never freed); shutdown wakes libfranka's blocked reads with an error and tells the robot
    that this client is gone. Linux only (/proc/self/fd); elsewhere nothing is released."""
    try:
        addresses = {host, socket.gethostbyname(host)}
    except OSError:
        addresses = {host}
    try:
        fds = [int(name) for name in os.listdir("/proc/self/fd")]
    except OSError:
        return 0
    done = 0
    for fd in fds:
        try:
            if not os.readlink(f"/proc/self/fd/{fd}").startswith("socket:"):
                continue
            dup = os.dup(fd)
        except OSError:
            continue  # closed meanwhile, or not ours to read
        try:
            sock = socket.socket(fileno=dup)
        except (OSError, ValueError):  # a kind of socket Python does not wrap
            os.close(dup)
            continue
        with sock:  # closes the duplicate only: shutdown acts on the socket itself
            try:
                if sock.family != socket.AF_INET or sock.type != socket.SOCK_STREAM:
                    continue
                peer = sock.getpeername()
                if peer[0] in addresses and peer[1] in LIBFRANKA_PORTS:
                    sock.shutdown(socket.SHUT_RDWR)
                    done += 1
            except OSError:
                continue  # not connected (a listening socket, a connection already shut down)
    return done


def host_problem(host) -> str | None:
    """Why `host` is not an address franky.Robot(host) can take (an IP address or a host name, without a
    port: libfranka's are fixed), or None (sculptbot/runtime/config_types.py, which the world's `robot_host`
    is checked with too)."""
    if not isinstance(host, str) or not host:
        return "the robot's FCI address is needed (an IP address such as 172.16.0.2, or a host name)"
    return config_types.host_problem(host, f"libfranka's ports are fixed: {LIBFRANKA_PORTS[0]} and "
                                           f"{LIBFRANKA_PORTS[1]}")


def kernel_is_realtime() -> bool:
    try:
        with open("/sys/kernel/realtime") as f:
            return f.read().strip() == "1"
    except OSError:
        return False


class FrankyBackend(ArmBackend):
    @dataclass
    class Config:
        host: str = "172.16.0.2"  # the robot's FCI address; the simulated world's loopback address in sim
        dynamics_factor: float = 0.1  # franky relative_dynamics_factor (velocity, acceleration, jerk)
        gripper_speed: float = 0.05  # m/s
        grasp_force: float = 60.0  # N (the paper's)
        fingertip_offset_m: float = 0.008  # Desk's Franka Hand TCP -> fingertip bottoms (stock FR3 fingers)
        realtime: str = "auto"  # enforce | ignore | auto (enforce on a realtime kernel)
        motion_timeout_s: float = 30.0
        call_timeout_s: float = 10.0  # every call into franky has this deadline (see the module docstring)
        settle_tolerance_m: float = 0.001
        settle_timeout_s: float = 2.0
        reach_tolerance_m: float = 0.005
        yaw_tolerance_deg: float = 3.0
        poll_s: float = 0.05

        def __post_init__(self):   # here, not at connect(): `up --dry-run` builds Configs, never backends
            problem = host_problem(self.host)
            if problem:
                raise ValueError(f"host {self.host!r}: {problem}")
            config_types.finite(self)
            if not 0 < self.dynamics_factor <= 1:   # franky's relative_dynamics_factor is a fraction of the limits
                raise ValueError(f"dynamics_factor must be in (0, 1], got {self.dynamics_factor}")
            config_types.above(self, 0, "gripper_speed", "grasp_force", "motion_timeout_s", "call_timeout_s",
                               "settle_timeout_s", "poll_s", "settle_tolerance_m", "reach_tolerance_m",
                               "yaw_tolerance_deg")
            # The Franka Hand's peak grasping force is 140 N (70 N continuous); more is no setting it has.
            config_types.at_most(self, 140.0, "grasp_force")
            # Fingertips a few centimetres from the TCP (0.008 stock, about 0.035 custom): 8 is millimetres.
            if not -0.05 <= self.fingertip_offset_m <= 0.1:
                raise ValueError(f"fingertip_offset_m must be in [-0.05, 0.1] m (Desk's Franka Hand TCP down to "
                                 f"the fingertip bottoms, e.g. 0.008), got {self.fingertip_offset_m}")
            # A grasp query waits 120 s in all (README.md, "The arm"): a longer deadline outlives it.
            config_types.at_most(self, 120.0, "motion_timeout_s", "call_timeout_s", "settle_timeout_s")
            # Each poll is one call into franky under call_timeout_s (join_motion, a gripper future's wait):
            # a poll as long as that deadline would drop the connection at every motion.
            config_types.at_most(self, 1.0, "poll_s")
            if self.poll_s >= self.call_timeout_s:
                raise ValueError(f"poll_s ({self.poll_s} s) must be shorter than call_timeout_s "
                                 f"({self.call_timeout_s} s): each poll is a call under that deadline")
            # Settling stops once within settle_tolerance_m, then a miss beyond reach_tolerance_m fails the
            # move; looser settling than reaching would fail moves that were still arriving.
            if self.settle_tolerance_m > self.reach_tolerance_m:
                raise ValueError(f"settle_tolerance_m ({self.settle_tolerance_m} m) must be at most "
                                 f"reach_tolerance_m ({self.reach_tolerance_m} m)")
            # Beyond these, a move that missed the clay (the workspace is 8 cm across) or turned the fingers
            # (yaw wraps at 90 degrees) would pass as reached.
            config_types.at_most(self, 0.02, "reach_tolerance_m")
            config_types.at_most(self, 45.0, "yaw_tolerance_deg")
            if self.realtime not in ("auto", "enforce", "ignore"):
                raise ValueError(f"realtime must be auto, enforce or ignore, not {self.realtime!r}")

    def __init__(self, config: "FrankyBackend.Config | None" = None):
        c = config if config is not None else self.Config()
        super().__init__(c)
        self.host = c.host
        self.dynamics_factor, self.gripper_speed, self.grasp_force = c.dynamics_factor, c.gripper_speed, c.grasp_force
        self.fingertip_offset, self.realtime = c.fingertip_offset_m, c.realtime
        self.motion_timeout_s, self.call_timeout_s = c.motion_timeout_s, c.call_timeout_s
        self.longest_call_s = c.call_timeout_s
        self.settle_tolerance, self.settle_timeout_s = c.settle_tolerance_m, c.settle_timeout_s
        self.reach_tolerance, self.yaw_tolerance_deg, self.poll_s = c.reach_tolerance_m, c.yaw_tolerance_deg, c.poll_s
        self._robot = self._gripper = None
        self.realtime_used = ""
        self.lost_reason = ""  # why the last connection was dropped
        self._stuck: list[tuple[threading.Thread, str]] = []  # calls abandoned past their deadline

    @property
    def address(self) -> str:
        return self.host

    # ------------------------------------------------------------------------------------ connection
    @property
    def connected(self) -> bool:
        return self._robot is not None

    def connect(self) -> None:
        import franky  # optional SDK: only a process that drives a robot needs it
        self.close()
        rt = self.realtime == "enforce" or (self.realtime == "auto" and kernel_is_realtime())
        self.realtime_used = "enforce" if rt else "ignore"
        config = franky.RealtimeConfig.Enforce if rt else franky.RealtimeConfig.Ignore
        robot = gripper = None
        try:
            robot = self._call(lambda: franky.Robot(self.host, relative_dynamics_factor=self.dynamics_factor,
                                                    realtime_config=config), f"connecting to the robot at {self.host}")
            gripper = self._call(lambda: franky.Gripper(self.host), f"connecting to the gripper at {self.host}")
            ne_t_ee = franky.Affine([0.0, 0.0, self.fingertip_offset]).matrix.flatten(order="F").tolist()
            self._call(lambda: robot.set_ee(ne_t_ee), "setting the fingertip frame (NE_T_EE)")
            if self._call(lambda: robot.has_errors, "reading the robot state"):
                self._call(robot.recover_from_errors, "error recovery")
        except BaseException:
            # A half-made connection: its sockets are shut down, and its objects may go, since they have
            # started nothing asynchronous (a call past its deadline keeps what it holds itself, in _call).
            # Keeping them would cost a Robot, with its model, at every failed try while the robot is away.
            release_connections(self.host)
            raise
        self._robot, self._gripper = robot, gripper
        self.lost_reason = ""
        log.info("connected to %s (realtime %s)", self.host, self.realtime_used)

    def close(self, reason: str = "") -> None:
        """Let go of the connection: its objects are abandoned (never freed, see the module docstring) and
        its sockets shut down, so the robot takes the next connection, from this process or another."""
        robot, gripper = self._robot, self._gripper
        if reason and robot is not None:
            self.lost_reason = reason
            log.error("dropping the connection to %s: %s", self.host, reason)
        self._robot = self._gripper = None
        _abandon(robot, gripper)
        release_connections(self.host)

    def stuck_calls(self) -> list[str]:
        """The franky calls abandoned past their deadline that have still not returned."""
        self._stuck = [(t, what) for t, what in self._stuck if t.is_alive()]
        return [what for _, what in self._stuck]

    def _call(self, fn, what: str, timeout: float | None = None):
        """fn() with a deadline; franky's exceptions and a missed deadline become RobotError."""
        box: dict = {}

        def run():
            try:
                box["value"] = fn()
            except BaseException as exc:  # noqa: BLE001 - handed to the caller below
                box["error"] = exc
        t = threading.Thread(target=run, name="franky-call", daemon=True)
        t.start()
        t.join(self.call_timeout_s if timeout is None else timeout)
        if t.is_alive():  # libfranka is stuck on a dead connection: abandon it (the thread is a daemon)
            _abandon(fn, box)  # what the call holds, and whatever it returns one day, is never freed
            self._stuck.append((t, what))
            text = (f"{what}: no answer from the robot at {self.host} within "
                    f"{self.call_timeout_s if timeout is None else timeout:.0f} s (connection dropped)")
            self.close(text)
            raise RobotError(text)
        if "error" in box:
            exc = box["error"]
            text = f"{what}: {type(exc).__name__}: {exc}"
            if type(exc).__name__ in ("NetworkException", "ProtocolException", "IncompatibleVersionException"):
                self.close(text)
            raise RobotError(text) from exc
        return box.get("value")

    def _need(self):
        if self._robot is None:
            lost = f" (connection lost: {self.lost_reason})" if self.lost_reason else ""
            raise RobotError(f"robot at {self.host} is not connected{lost}")
        return self._robot, self._gripper

    def _still(self, what: str, robot=None, gripper=None) -> None:
        """RobotError when the connection `robot`/`gripper` belong to was dropped meanwhile (by another call,
        e.g. a state read that timed out): waiting on it longer would wait for nothing."""
        if (robot is not None and self._robot is not robot) or (gripper is not None and self._gripper is not gripper):
            raise RobotError(f"{what}: the connection to the robot at {self.host} was dropped meanwhile"
                             + (f" ({self.lost_reason})" if self.lost_reason else ""))

    # ------------------------------------------------------------------------------------ motions
    def move_cartesian(self, position, yaw_deg: float, progress: Progress | None = None) -> None:
        self._move(np.asarray(position, float), yaw_to_quat_xyzw(yaw_deg), yaw_deg, progress)

    def move_vertical(self, z: float, progress: Progress | None = None) -> None:
        # The measured orientation itself: a yaw measured a hair below 0 would turn the flange half a turn.
        pos, quat = self.tcp_pose()
        self._move(np.array([pos[0], pos[1], z]), quat, quat_to_yaw_deg(quat), progress)

    def _move(self, position: np.ndarray, quat_xyzw, yaw_deg: float, progress: Progress | None) -> None:
        import franky
        robot, _ = self._need()
        target = franky.Affine(position, np.asarray(quat_xyzw, float))
        motion = franky.CartesianMotion(target, franky.ReferenceType.Absolute)
        self._call(lambda: robot.move(motion, asynchronous=True), "starting a motion")
        deadline = time.monotonic() + self.motion_timeout_s
        while not self._call(lambda: robot.join_motion(timeout=self.poll_s), "motion"):
            if progress:
                progress()
                self._still("motion", robot=robot)
            if time.monotonic() > deadline:
                self._call(robot.stop, "stopping an overdue motion")
                raise RobotError(f"motion to {np.round(position, 4).tolist()} did not finish "
                                 f"within {self.motion_timeout_s:.0f} s")
        self._settle(position, yaw_deg, progress)

    def _settle(self, position: np.ndarray, yaw_deg: float, progress: Progress | None) -> None:
        """The motion generator is done when the *commanded* trajectory ends; wait for the measured fingertips
        to arrive (instant on a real FR3, a few hundred ms in franky-sim), then check they did."""
        deadline = time.monotonic() + self.settle_timeout_s
        while True:
            pos, quat = self.tcp_pose()
            err = float(np.linalg.norm(pos - position))
            if err < self.settle_tolerance or time.monotonic() > deadline:
                break
            if progress:
                progress()
            time.sleep(self.poll_s)
        yaw_err = abs(wrap_yaw_deg(quat_to_yaw_deg(quat) - yaw_deg))
        if err > self.reach_tolerance or yaw_err > self.yaw_tolerance_deg:
            raise RobotError(f"fingertips stopped {err * 1000:.1f} mm / {yaw_err:.1f} deg from the target "
                             f"{np.round(position, 4).tolist()}, yaw {yaw_deg:.1f} (unreachable or blocked?)")

    # ------------------------------------------------------------------------------------ gripper
    def gripper_move(self, width: float, progress: Progress | None = None) -> None:
        _, gripper = self._need()
        self._wait_gripper(gripper, lambda: gripper.move_async(width, self.gripper_speed),
                           f"gripper move to {width:.4f} m", progress)

    def gripper_grasp(self, width: float, progress: Progress | None = None) -> None:
        # Epsilons of 1 m: "grasped" whatever width the fingers stop at; the measured width is the result.
        _, gripper = self._need()
        self._wait_gripper(gripper, lambda: gripper.grasp_async(width, self.gripper_speed, self.grasp_force, 1.0, 1.0),
                           f"gripper grasp to {width:.4f} m at {self.grasp_force:.0f} N", progress)

    def _wait_gripper(self, gripper, start, what: str, progress: Progress | None) -> None:
        """Start a gripper command and wait for it. Fails as soon as the connection is known dropped (the
        gripper's state is read every STATE_CHECK_S: a vanished robot times that read out); past the
        deadline the gripper counts as wedged and the connection is dropped: franky starts no other gripper
        command before this one's reply, so a gripper that withholds it would refuse all the rest. A future
        left unfinished is abandoned (never freed, see the module docstring)."""
        future = self._call(start, what)
        finished = False
        try:
            deadline = time.monotonic() + self.motion_timeout_s
            check = time.monotonic() + STATE_CHECK_S
            while not self._call(lambda: future.wait(self.poll_s), what):
                self._still(what, gripper=gripper)
                if progress:
                    progress()
                    self._still(what, gripper=gripper)
                if time.monotonic() >= check:
                    self._call(lambda: gripper.width, f"{what}: reading the gripper state")
                    check = time.monotonic() + STATE_CHECK_S
                if time.monotonic() > deadline:
                    text = (f"{what} did not finish within {self.motion_timeout_s:.0f} s: the gripper does not "
                            "answer, and franky would start no other gripper command before it does")
                    self.close(text)
                    raise RobotError(f"{text} (connection dropped)")
            finished = True
        finally:
            if not finished:
                _abandon(future)
        if not self._call(future.get, what):
            raise RobotError(f"{what} failed (the gripper reported no success)")

    def gripper_width(self) -> float:
        _, gripper = self._need()
        return float(self._call(lambda: gripper.width, "reading the gripper width"))

    # ------------------------------------------------------------------------------------ state
    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        import franky
        robot, _ = self._need()

        def read():
            pose = robot.model.pose(franky.Frame.EndEffector, robot.state)
            return np.array(pose.translation, float).reshape(3), np.array(pose.quaternion, float).reshape(4)
        return self._call(read, "reading the robot state")

    def recover(self) -> bool:
        robot, _ = self._need()
        return bool(self._call(robot.recover_from_errors, "error recovery"))

