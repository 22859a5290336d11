"""The arm service: executes grasp actions [x, y, z, rz, d] and reports what the robot actually did.

Queryable `arm/grasp` (GraspRequest -> GraspResult). A grasp: open, move above the point with the hand down at
yaw rz, descend to z, close to d (force-controlled, `grasp_force`), open, lift, retreat to the observation pose.
The reply comes when the arm is back, with the executed action measured from the robot (fingertip position
and yaw at the bottom, gripper width when closed) and per-phase timings. `arm/state` carries ArmState at
`1/state_period_s` while it moves.

Refused with an error reply, before anything moves: a malformed or non-finite action, one outside the
workspace limits (the paper's ranges by default), a grasp_id that is blank or holds control or invisible
characters, a grasp while another runs (kind "busy"), any grasp while the robot is not connected (kind
"unavailable": the caller may retry once it reconnects).

A named grasp (GraspRequest.grasp_id) runs at most once: a repeat (its action checked first, and the same
as the first time: a used id asking for another action is refused; asked while it still runs, kind
"running") is answered from the grasp ledger
(services/arm/ledger.py), retained on "arm/ledger/state" so that it survives a restart of the arm, and a
grasp the previous instance was running when it died is answered as interrupted, with whether the clay
was squeezed. With `ledger_file` set the ledger is kept on disk as well (LedgerFile), so a restart with no
custodian (`sculptbot run arm`), or one slower than the restore timeout, still knows every grasp id; with
neither, the start says loudly that earlier grasp ids are unknown. A robot failure during a grasp (reflex,
motion exception, lost connection, a gripper that never answers) gives GraspResult(ok=False, error=...), is
counted in the heartbeat, and is followed by error recovery; the fingertips then rise straight up to
`safe_height` (opening first, so they never carry clay up), and a grasp that starts below it does the same
before anything else, so no move cuts diagonally through the clay.

A dropped connection is opened again by itself (the backend lets go of the old one first); while idle, a
state read every `reconnect_period_s` finds a robot gone between grasps. While it stays down the heartbeat
is degraded and says why, and after `connect_grace_s` what to do. Connected after a restart that
interrupted a grasp (or after one an earlier instance had not cleared yet: the ledger marks it), the fingertips
open and rise clear of the clay before anything else. When calls into the
robot's SDK are still stuck past their deadline (native state this process cannot free) and the robot has
not been reached for `wedged_exit_s`, the process exits with status 3 so that its supervisor (`sculptbot
up`) starts a fresh one, which the ledger keeps from repeating a grasp.

Not replayable: it drives hardware and measures wall-clock phase timings.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from sculptbot.interfaces import ArmState, GraspLog, GraspRequest, GraspResult, cell
from sculptbot.runtime import config_types
from sculptbot.runtime.backends import BackendService
from sculptbot.runtime.bus import QueryError
from sculptbot.runtime.messages import MessageError
from sculptbot.runtime.ports import NAME
from sculptbot.runtime.schemas import RetainedRequest
from sculptbot.runtime.service import RESTORE_TIMEOUT_S, Output, Pending, Queryable, Refused, retained_selector
from services.arm.backend import ArmBackend, RobotError, quat_to_yaw_deg, wrap_yaw_deg
from services.arm.ledger import AFTER_SQUEEZE, KEEP, GraspLedger, LedgerFile
from sculptbot.interfaces.topics import arm_grasp, arm_ledger, arm_state

# Timing keys are the grasp's steps; ArmState.phase uses the schema's coarser names.
STATE_PHASE = {"release": "open", "lift": "retreat", "rise": "retreat"}
# A repeat of a grasp id asks for the same action as the first time within this (m, degrees): a retry
# re-sends the same numbers, so this only absorbs rounding; anything more is another grasp under a used id.
SAME_ACTION_TOLERANCE = 1e-6
LOW_TOLERANCE = 0.01  # m: fingertips lower than safe_height by more than this rise before moving sideways
CUSTODIAN_RETRY_S = 3.0  # a second, longer ask for the kept ledger when the first found none in time
WEDGED_EXIT_STATUS = 3
RESTART_ADVICE = ("if the robot is on, its FCI active and its address right, restart the arm service "
                  "(`sculptbot up` restarts it if you stop it; under `sculptbot run arm`, run it again)")

# The FR3's reach: 0.855 m from its shoulder (joint 2, 0.333 m above the base; Franka's FR3 datasheet). The
# limits are in the robot base frame, in metres (DEVELOPERS.md "Cell geometry"; docs/NOTES.md §1): a point
# farther than this from the shoulder is none the arm can reach, so a workspace corner out there is a typo
# or a limit in other units (`x_range: [0, 5]`), refused rather than warned about, since check_action would
# let the arm try for it. The fingertips sit a hand's length below the flange, which only shortens the reach.
FR3_SHOULDER = np.array([0.0, 0.0, 0.333])
FR3_REACH_M = 0.855
ARM_RANGES = ("x_range", "y_range", "z_range", "rz_range", "d_range")


def outside_workspace(config, action) -> list[str]:
    """Each value of a finite action [x, y, z, rz, d] outside its range of the arm's Config, as "x=0.9 outside
    [0.5, 0.7]" (empty: within). The arm refuses such a grasp (check_action); `demo --grasp` asks first."""
    return [f"{n}={_outside_text(v, lo, hi)} outside [{lo:g}, {hi:g}]"
            for n, v, (lo, hi) in zip(("x", "y", "z", "rz", "d"), action, (getattr(config, k) for k in ARM_RANGES))
            if not lo <= v <= hi]


def _outside_text(value, lo, hi) -> str:
    """`value` as :g writes it, or in full where :g would round it into [lo, hi] ("rz=-90 outside [-90, 90]"
    said of -90.0000001 reads as a refusal of a value within the limits)."""
    text = f"{value:g}"
    return text if not lo <= float(text) <= hi else repr(float(value))


def check_workspace(c) -> None:
    """ValueError naming the first ArmService.Config value that is of the wrong form or range: each range two
    finite numbers, low < high, within the FR3's reach (with the approach above it and the observation pose);
    widths within the Franka Hand's opening; periods positive and not so short they flood the bus."""
    for key in ARM_RANGES:
        value = getattr(c, key)
        if (not isinstance(value, (list, tuple)) or len(value) != 2
                or not all(_is_number(v) for v in value)):
            raise ValueError(f"{key} must be [low, high], two finite numbers, got {value!r}")
        if not value[0] < value[1]:
            raise ValueError(f"{key} must be [low, high] with low < high, got {list(value)}: every grasp would "
                             f"be refused")
    obs = c.observation
    if not isinstance(obs, (list, tuple)) or len(obs) != 3 or not all(_is_number(v) for v in obs):
        raise ValueError(f"observation must be the fingertips' [x, y, z] between grasps, three finite numbers, "
                         f"got {obs!r}")
    config_types.finite(c)
    # The Franka Hand opens to 0.08 m (DEVELOPERS.md "Cell geometry"): it can neither open nor close wider.
    if not 0 < c.open_width <= cell.OPEN_WIDTH:
        raise ValueError(f"open_width must be in (0, {cell.OPEN_WIDTH:g}] m (the Franka Hand's opening), got "
                         f"{c.open_width}")
    if c.d_range[0] < 0 or c.d_range[1] > c.open_width:
        raise ValueError(f"d_range must lie within [0, open_width {c.open_width:g}] m (the fingertip separation "
                         f"when closed), got {list(c.d_range)}")
    config_types.at_least(c, cell.TABLE_Z, "stage_top")   # the stage is a pedestal on the table (z = 0)
    config_types.at_least(c, 0, "stage_clearance", "safe_height", "hold_closed_s", "connect_grace_s",
                          "wedged_exit_s")
    config_types.at_most(c, 0.05, "stage_clearance")
    if c.stage_top + c.stage_clearance >= c.z_range[1]:
        raise ValueError(f"z_range {list(c.z_range)} lies under stage_top + stage_clearance "
                         f"({c.stage_top + c.stage_clearance:g} m): every grasp would be clamped to that height")
    config_types.above(c, 0, "approach_height")   # 0: the hand would move sideways at the grasp's own height
    if c.safe_height and c.safe_height <= c.stage_top:
        raise ValueError(f"safe_height must be 0 (the observation's z) or above stage_top {c.stage_top:g} m, "
                         f"got {c.safe_height}")
    if obs[2] <= c.stage_top:
        raise ValueError(f"observation z must be above stage_top {c.stage_top:g} m, got {list(obs)}")
    # One state message per millisecond is the FR3's own control rate; faster would only flood the bus.
    config_types.at_least(c, 0.001, "state_period_s")
    config_types.at_most(c, 10.0, "state_period_s")
    config_types.at_least(c, 0.1, "reconnect_period_s")   # each try opens a connection to the control box
    config_types.at_most(c, 600.0, "reconnect_period_s")
    config_types.at_most(c, 60.0, "hold_closed_s")   # a grasp query waits 120 s in all (README.md, "The arm")
    corners = np.array([[x, y, z] for x in c.x_range for y in c.y_range
                        for z in (c.z_range[0], c.z_range[1] + c.approach_height)], dtype=float)
    for key, points in (("the workspace (x_range, y_range, z_range + approach_height)", corners), ("observation", np.array([obs], float)),
                        ("safe_height", np.array([[*obs[:2], c.safe_height]]) if c.safe_height else None)):
        if points is None:
            continue
        far = points[np.argmax(np.linalg.norm(points - FR3_SHOULDER, axis=1))]
        distance = float(np.linalg.norm(far - FR3_SHOULDER))
        if distance > FR3_REACH_M:
            raise ValueError(f"{key}: {np.round(far, 4).tolist()} is {distance:.3g} m from the FR3's shoulder "
                             f"{FR3_SHOULDER.tolist()}, beyond its {FR3_REACH_M} m reach (robot base frame, "
                             f"metres: DEVELOPERS.md \"Cell geometry\")")
    if not isinstance(c.topic, str) or not c.topic or c.topic.startswith("_") or not all(
            NAME.fullmatch(chunk) for chunk in c.topic.split("/")):
        raise ValueError(f"topic must be a key prefix such as 'arm' (chunks of letters, digits, _ . - joined by "
                         f"'/', not starting with '_'), got {c.topic!r}")


def ledger_file_problem(path: str) -> str | None:
    """Why the grasp ledger cannot be kept at `path` on this machine, or None. A file not there yet is made,
    and so are the folders above it (LedgerFile, services/arm/ledger.py), where they can be."""
    if path.endswith(os.sep) or os.path.isdir(os.path.expanduser(path)):
        return "a folder here, not a file (the ledger is one file of JSON lines)"
    full = os.path.realpath(os.path.expanduser(path))   # a link is followed, as the ledger's writes follow it
    if os.path.exists(full) and not os.access(full, os.R_OK):
        return "cannot be read here (no permission)"
    if os.path.exists(full) and not os.access(full, os.W_OK):   # each grasp appends to it (ledger.py)
        return "cannot be written here (read-only)"
    folder = os.path.dirname(full)
    made = folder
    while not os.path.exists(made):   # the nearest folder that is there, in which the rest would be made
        made = os.path.dirname(made)
    if not os.path.isdir(made):
        return f"its folder cannot be made here: {made} is a file"
    if not os.access(made, os.W_OK | os.X_OK):
        return (f"folder {made} is not writable here" if made == folder
                else f"its folder {folder} cannot be made here: {made} is not writable")
    return None


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


class ArmService(BackendService):
    """The grasp primitive on a robot; the robot is a backend (services/arm/backend.py), chosen by `backend`,
    with the backend's own settings beside the service's in one flat config (sculptbot/runtime/backends.py)."""
    kind = "arm"
    replayable = False
    backend_group = "sculptbot.arm_backends"

    @dataclass
    class Config:
        backend: str = "franky"  # an entry point of "sculptbot.arm_backends"
        topic: str = "arm"  # arm/grasp (queryable), arm/state (output)
        # Workspace limits, checked before anything moves (docs/NOTES.md section 1).
        x_range: tuple = (0.55, 0.63)
        y_range: tuple = (-0.035, 0.035)
        z_range: tuple = (0.19, 0.25)
        rz_range: tuple = (-90.0, 90.0)  # inclusive, then wrapped to [-90, 90)
        d_range: tuple = (0.005, 0.05)
        stage_top: float = 0.2275  # fingertips never go below stage_top + stage_clearance
        stage_clearance: float = 0.001
        observation: tuple = (0.6, 0.0, 0.325)  # fingertip centre between grasps
        observation_yaw_deg: float = 0.0
        approach_height: float = 0.05  # "above" = executed z + this
        safe_height: float = 0.0  # fingertips below this rise straight up to it first (0: the observation's z)
        open_width: float = 0.08
        hold_closed_s: float = 0.0  # pause with the fingers closed before opening
        reconnect_period_s: float = 2.0
        connect_grace_s: float = 30.0  # failures this long after the robot went down (or the start) are INFO
        # Down this long while SDK calls are still stuck: exit (status 3) for the supervisor to restart it; 0: never
        wedged_exit_s: float = 60.0
        ledger_file: str = ""  # the grasp ledger on disk too (JSON lines, see ledger.py); "": custodian only
        state_period_s: float = 0.066  # ArmState at ~15 Hz while moving
        backend_config: object = None  # the backend's own Config (FrankyBackend.Config); None: its defaults

        def __post_init__(self):
            # Here, not at the first grasp: `up --dry-run` builds Configs, never services, and a limit check_action
            # cannot read (`x_range: [0.5]`, text) failed every grasp, a reversed one refused them all.
            check_workspace(self)

        def check_here(self) -> None:
            """ValueError naming `ledger_file` where this machine cannot keep it (a folder, a folder that cannot
            be made or written): the arm would serve without it, a repeated grasp id free to run again. Asked
            by `up` for the arm it starts here (sculptbot/runtime/launch.py) and by `sculptbot run`."""
            problem = self.ledger_file and ledger_file_problem(self.ledger_file)
            if problem:
                raise config_types.NotHere(f"ledger_file {self.ledger_file}: {problem}")

    def __init__(self, config=None, name=None):
        super().__init__(config, name)
        t = self.config.topic
        self.queryables = {"grasp": Queryable(arm_grasp(t), self.grasp)}
        self.outputs = {"state": Output(arm_state(t)), "ledger": Output(arm_ledger(t))}
        self.ledger = GraspLedger()
        self.backend: ArmBackend = self.backend_class(self.config.backend_config)
        self._lock = threading.Lock()  # one user of the robot at a time: a grasp, or a (re)connection
        self._lock_ledger = threading.Lock()  # the ledger: read by the loop, written by the grasp worker
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="arm-grasp")
        self._busy = False
        self._stop = threading.Event()
        self._connected = threading.Event()
        self._reconnector: threading.Thread | None = None
        self.connect_error = "not connected yet"
        self.robot_errors = 0
        self.last_robot_error = ""
        self.unrecovered = False  # the last robot error was not recovered: degraded until it is, or a reconnect
        self.grasps = 0
        self.down_since: float | None = None  # monotonic time the robot was last found not connected
        self.ledger_file = LedgerFile(self.config.ledger_file) if self.config.ledger_file else None
        self.ledger_file_error = ""
        self._ledger_loaded = False  # the file was read at restore (until then, or when it could not be, unwritten)
        self._exit_process = os._exit  # the wedged exit (a test replaces it)
        self._interrupted: list[str] = []  # grasps the previous instance died in: the hand is cleared at connect
        self._ctx = None   # the loop's context, set at start(): the reconnector publishes the ledger through it

    # ------------------------------------------------------------------------------------ lifecycle
    def start(self, ctx) -> None:
        # Connecting may take seconds (or fail: no robot); it happens in the background, so the service serves
        # (and refuses grasps with a clear reason) from the first moment.
        self._ctx = ctx
        self._reconnector = threading.Thread(target=self._keep_connected, name="arm-connect", daemon=True)
        self._reconnector.start()

    def restore(self, ctx, output, state: GraspLog | None) -> None:
        """The grasps the previous instance ran (the custodian's copy, and the ledger file's, which wins for
        an id both know: it is written before every publish); the one it was running when it died is now
        interrupted. None and no file: a fresh start, an empty ledger, said loudly unless a custodian
        answered that it keeps none."""
        if output != "ledger":
            return
        custodian_said_none = False
        if state is None and self.ledger_file is None:
            state, custodian_said_none = self._ask_custodian_again(ctx)
        if state is not None:
            self.ledger = GraspLedger.from_message(state, on_dropped=self._dropped_from_ledger)
        if self.ledger_file is not None:
            self._merge_ledger_file()
        elif state is None and not custodian_said_none:
            self.log.warning("no grasp ledger was restored (no custodian answered within %g s, and no ledger_file "
                             "is set): grasp ids sent before this start are unknown, so a repeat of one would run "
                             "the grasp again. Run the arm under `sculptbot up` with a custodian, or set ledger_file",
                             RESTORE_TIMEOUT_S + CUSTODIAN_RETRY_S)
        for gid in self.ledger.interrupt_running():
            self.log.warning("grasp %s was running when the previous arm instance stopped (phase %r): a repeat "
                             "is answered as interrupted, never run again", gid, self.ledger.entries[gid]["phase"])
        # With those, the grasps an earlier instance found interrupted but stopped before it cleared the hand.
        self._interrupted = self.ledger.awaiting_clear()
        if self.ledger_file is not None:
            self._write_ledger_file(lambda: self.ledger_file.rewrite(self.ledger))
        ctx.publish("ledger", self.ledger.message())

    def _ask_custodian_again(self, ctx) -> tuple[GraspLog | None, bool]:
        """The first ask (RESTORE_TIMEOUT_S) found no kept ledger: ask once more, longer, since a busy custodian
        may answer late. (the ledger or None, whether a custodian answered that it keeps none)."""
        topic = arm_ledger(self.config.topic).topic
        try:
            return ctx.query(retained_selector(topic, GraspLog), RetainedRequest(service=self.name, topic=topic),
                             GraspLog, timeout=CUSTODIAN_RETRY_S), False
        except QueryError as exc:
            return None, exc.kind == "none"
        except MessageError as exc:   # the kept ledger does not decode as one: as good as none
            self.log.warning("the custodian's grasp ledger is not a GraspLog (%s): not using it", exc)
            return None, True

    def _merge_ledger_file(self) -> None:
        path = self.ledger_file.path
        try:
            on_disk = self.ledger_file.load(
                on_bad_line=lambda n, why: self.log.warning("grasp ledger file %s: line %d skipped (%s)", path, n, why),
                on_dropped=self._dropped_from_ledger)
        except OSError as exc:  # and it is not written either: a rewrite would lose what it holds
            self.ledger_file_error = f"cannot read {path}: {exc}"
            self.log.error("grasp ledger file %s cannot be read (%s): grasp ids it holds are unknown, so a repeat "
                           "of one would run the grasp again; it is left as it is", path, exc)
            return
        self._ledger_loaded = True
        for gid, entry in on_disk.entries.items():
            self.ledger.entries[gid] = entry
            self.ledger.entries.move_to_end(gid)
        while len(self.ledger.entries) > KEEP:
            self.ledger.entries.popitem(last=False)
        if on_disk.entries:
            self.log.info("grasp ledger: %d grasp ids from %s", len(on_disk.entries), path)

    def _write_ledger_file(self, write) -> None:
        if not self._ledger_loaded:
            return
        try:
            write()
            if self.ledger_file_error:
                self.log.info("grasp ledger file %s is written again", self.ledger_file.path)
            self.ledger_file_error = ""
        except OSError as exc:
            text = f"cannot write {self.ledger_file.path}: {exc}"
            if text != self.ledger_file_error:
                self.log.error("grasp ledger file: %s; after a restart without the custodian a repeat of a grasp "
                               "id could run again", text)
            self.ledger_file_error = text

    def _dropped_from_ledger(self, gid: str, problem: str) -> None:
        self.log.warning("the kept grasp ledger's entry for %r is malformed (%s): dropped, so a repeat of that "
                         "grasp id runs as a new grasp", gid, problem)

    def stop(self, ctx) -> None:
        self._stop.set()
        self._executor.shutdown(wait=False, cancel_futures=True)
        if self._reconnector is not None:
            self._reconnector.join(self.backend.longest_call_s + 1)
        with self._lock:
            self.backend.close()

    def wait_connected(self, timeout: float) -> bool:
        return self._connected.wait(timeout)

    def _keep_connected(self) -> None:
        """Connect, and reconnect whenever the connection is lost. For the first `connect_grace_s` the robot is
        down (from the start, or since it was lost) a failure is only INFO (a simulated robot still starting or
        restarting, a robot being switched on); after that the same failure again and again is a WARNING once,
        then every 30th try. The heartbeat says it all along. Connected, the hand is first cleared of the clay
        where the previous instance died mid-grasp (_clear_after_restart)."""
        last, repeats, warned = "", 0, False
        ever = False
        while not self._stop.is_set():
            if not self.backend.connected:
                self._connected.clear()
                if self.down_since is None:
                    self.down_since = time.monotonic()
                with self._lock:
                    try:
                        self.backend.connect()
                        self.connect_error = ""
                    except RobotError as exc:
                        self.connect_error = f"robot not reachable: {exc}"
                    except Exception as exc:  # e.g. the SDK is not installed: report, keep serving, retry
                        self.connect_error = f"cannot connect: {type(exc).__name__}: {exc}"
                    if self.backend.connected and self._interrupted and not self._busy:   # before it says connected
                        self._clear_after_restart()
                if self.connect_error:
                    repeats = repeats + 1 if self.connect_error == last else 0
                    last = self.connect_error
                    # From when it went down, not from the start: a robot lost mid-session and coming back
                    # (the simulated world restarting) is waited for as quietly as one still starting up.
                    if time.monotonic() - self.down_since < self.config.connect_grace_s:
                        self.log.info("waiting for the robot: %s", self.connect_error)
                    elif repeats % 30 == 0 or not warned:
                        warned = True
                        self.log.warning("%s%s (retrying every %g s); %s", self.connect_error,
                                         f" [{repeats + 1} tries]" if repeats else "", self.config.reconnect_period_s,
                                         RESTART_ADVICE)
                    if self._wedged():
                        return
                if self.backend.connected:
                    if ever:
                        self.log.info("reconnected to the robot at %s after %.1f s", self.backend.address,
                                      time.monotonic() - self.down_since)
                    # connect() cleared the robot's errors: an error that was not recovered is now
                    self.unrecovered = False
                    ever, self.down_since = True, None
                    last, repeats, warned = "", 0, False
                    self._connected.set()
            elif not self._busy and self._lock.acquire(blocking=False):
                # Idle, nothing tells a robot gone (the simulated world killed between grasps) from one that
                # is there: a state read does. Lost, the connection is dropped and opened again now, so the
                # heartbeat says so and the next grasp is refused "unavailable" (nothing moved) rather than
                # failing on its first read. The hand is cleared here too, not only at a connect: restore()
                # (which finds the interrupted grasps) may end after the first connect (a slow custodian).
                try:
                    if self._interrupted:
                        self._clear_after_restart()
                    self.backend.tcp_pose()
                except RobotError:
                    pass   # a lost connection is dropped by the backend (below); anything else the grasp meets
                except Exception:   # this thread is the arm's only reconnector: it must not end on a backend bug
                    self.log.exception("reading the idle robot's state failed")
                finally:
                    self._lock.release()
                if not self.backend.connected:
                    continue
            self._stop.wait(self.config.reconnect_period_s)

    def _clear_after_restart(self) -> None:
        """The previous instance died mid-grasp (restore): the hand stands where it was left, perhaps low in the
        clay with the fingers closed on it, in the cameras' view. Open them and rise straight up to
        safe_height, as after a failed grasp, rather than leave it there until the next grasp. Once: on a
        failure the next grasp rises first (_grasp), and a grasp that starts first does so itself (grasp()
        drops the list). Called with the robot lock held, idle and connected."""
        ids, self._interrupted = self._interrupted, []
        if not ids:   # a grasp began meanwhile (grasp() emptied the list): it rises first itself
            return
        grasps = ", ".join(ids)
        try:
            if self._below_safe_height():   # said before it moves: a real arm moving unasked is announced
                self.log.warning("the previous arm instance stopped during grasp %s with the fingertips low: "
                                 "opening them and rising straight up to z=%g", grasps, self.safe_height)
                self._rise_clear(None)
            self._drop_clear_marks(ids)
        except RobotError as exc:
            self.log.error("the previous arm instance stopped during grasp %s; the fingertips could not rise clear "
                           "of the clay (%s): the next grasp rises first", grasps, exc)
        except Exception:   # called from the reconnector, which must not end on a backend bug
            self.log.exception("clearing the hand after grasp %s failed: the next grasp rises first", grasps)

    @property
    def down_reason(self) -> str:
        """Why the robot is not connected: the last try's error, or, before the reconnector has tried again
        (up to reconnect_period_s after a grasp lost the connection), why the connection was dropped."""
        if self.connect_error:
            return self.connect_error
        lost = self.backend.lost_reason
        return f"connection lost: {lost}; reconnecting" if lost else "connection lost; reconnecting"

    def _wedged(self) -> bool:
        """Down for wedged_exit_s with SDK calls still stuck: exit for the supervisor to start afresh (True
        only where the exit is replaced, in a test). In-process nothing frees a native call that never returns,
        nor what it holds, and a fresh process is the one sure way back to the robot; the ledger (custodian,
        ledger_file) keeps the fresh process from repeating a grasp."""
        stuck = self.backend.stuck_calls()
        limit = self.config.wedged_exit_s
        if not stuck or limit <= 0 or self._busy or time.monotonic() - self.down_since < limit:
            return False
        self.log.error("the robot at %s has not been reached for %.0f s (%s) and %d call(s) of the dropped "
                       "connection are still stuck (%s): this process cannot free them, so it exits with status "
                       "%d for its supervisor to start a fresh one (`sculptbot up` does; under `sculptbot run "
                       "arm`, run it again)", self.backend.address, time.monotonic() - self.down_since,
                       self.connect_error, len(stuck), "; ".join(stuck)[:300], WEDGED_EXIT_STATUS)
        for handler in logging.getLogger().handlers + self.log.handlers:
            handler.flush()
        self._exit_process(WEDGED_EXIT_STATUS)
        return True

    def health(self):
        details = {"host": self.backend.address, "connected": self.backend.connected, "busy": self._busy,
                   "grasps": self.grasps, "robot_errors": self.robot_errors,
                   "last_robot_error": self.last_robot_error[:300]}
        stuck = self.backend.stuck_calls()
        if stuck:
            details["stuck_calls"] = "; ".join(stuck)[:300]
        if self.ledger_file is not None:
            details["ledger_file"] = str(self.ledger_file.path)
        if not self.backend.connected:
            down = time.monotonic() - self.down_since if self.down_since is not None else 0.0
            advice = f"; {RESTART_ADVICE}" if down >= self.config.connect_grace_s else ""
            details["robot"] = (f"not connected for {down:.0f} s: {self.down_reason}"[:300] + advice)
            return "degraded", details
        if self.ledger_file_error:
            details["ledger"] = f"{self.ledger_file_error}; a repeat after a restart may run again"[:300]
            return "degraded", details
        if self.unrecovered:
            details["robot"] = "the last robot error was not recovered (see last_robot_error)"
            return "degraded", details
        return "running", details

    # ------------------------------------------------------------------------------------ queries
    def grasp(self, ctx, request: GraspRequest):
        """Start a grasp on the worker thread (Pending: answered when it ends), or answer a repeat."""
        action = self.check_action(request.action)  # first: a bad action is refused, named or not
        requested = np.array(request.action, dtype=float)
        gid = request.grasp_id
        if gid and (not gid.strip() or not gid.isprintable()):
            # A blank id reads as "" (no id) in every log and reply, and one with a newline or another control
            # character splits or garbles the log lines that name it: refused, as `arm grasp --id` refuses blanks.
            raise Refused(f"grasp_id {gid!r} must be printable text: not blank, and no control or invisible "
                          f"characters (e.g. '<episode>:<step>:<attempt>'); nothing moved")
        if gid:
            known = self._repeat(gid, requested)
            if known is not None:
                self.log.info("grasp %s asked again: answered from the ledger (%s), nothing moved", gid, known.status)
                return known
        if self._busy:
            raise Refused("a grasp is already running; this one was not started", kind="busy")
        if not self.backend.connected:
            raise Refused(f"robot at {self.backend.address} is not connected ({self.down_reason}); nothing moved",
                          kind="unavailable")
        self._busy = True
        self._interrupted = []   # this grasp rises clear first itself (_grasp), wherever the hand stands
        if gid:
            self._note(ctx, gid, lambda: self.ledger.begin(gid, requested))
        future = self._executor.submit(self._run_grasp, ctx, requested, action, gid)
        future.add_done_callback(lambda _f: setattr(self, "_busy", False))
        return Pending(future)

    def _repeat(self, gid: str, requested: np.ndarray) -> GraspResult | None:
        """What the ledger answers for grasp `gid` (nothing moves), or None when it is new. Refused when it is
        still running, or when `gid` was used for another action: answering that from the ledger would
        report a grasp that never happened as done."""
        with self._lock_ledger:
            first = self.ledger.requested(gid)
            if first is not None and not np.allclose(first, requested, rtol=0, atol=SAME_ACTION_TOLERANCE):
                raise Refused(f"grasp_id {gid!r} was already used for action {_action_text(first)}; this request "
                              f"asks for {_action_text(requested)}; nothing moved (a new grasp needs a new id)")
            if self.ledger.running(gid):
                # Its own kind: a client asking again for that grasp waits for it (apps/commands/arm.py).
                raise Refused(f"grasp {gid} is still running; ask again for its result", kind="running")
            return self.ledger.answer(gid)

    def check_action(self, action) -> np.ndarray:
        """The action to execute, or Refused naming every violated limit. z is clamped at the stage."""
        a = np.asarray(action, dtype=float)
        if a.shape != (5,):
            raise Refused(f"action must be [x, y, z, rz, d], got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise Refused(f"action contains NaN or infinity: {a.tolist()}; nothing moved")
        c = self.config
        bad = outside_workspace(c, a)
        if bad:
            raise Refused("action outside the workspace limits: " + "; ".join(bad) + "; nothing moved")
        return np.array([a[0], a[1], max(a[2], c.stage_top + c.stage_clearance), wrap_yaw_deg(a[3]), a[4]])

    # ------------------------------------------------------------------------------------ the grasp
    def _drop_clear_marks(self, ids) -> None:
        """The hand is clear after the interrupted grasps `ids` (or a new grasp's entry now stands for it)."""
        for gid in ids:
            self._note(self._ctx, gid, lambda gid=gid: self.ledger.cleared(gid))

    def _forget(self, ctx, gid: str) -> None:
        """Grasp `gid` never started: as if never asked, so the caller's retry of it runs (the ledger file is
        rewritten without it: its appended lines would bring the entry back at a restart)."""
        with self._lock_ledger:
            self.ledger.entries.pop(gid, None)
            if self.ledger_file is not None:
                self._write_ledger_file(lambda: self.ledger_file.rewrite(self.ledger))
            log = self.ledger.message()
        ctx.publish("ledger", log)

    def _note(self, ctx, gid: str, change) -> None:
        """Change grasp `gid`'s ledger entry, write it to the ledger file (if any), publish the ledger
        (retained): from the loop or the grasp worker."""
        with self._lock_ledger:
            change()
            if self.ledger_file is not None:
                self._write_ledger_file(lambda: self.ledger_file.append(self.ledger, gid))
            log = self.ledger.message()
        ctx.publish("ledger", log)

    def _run_grasp(self, ctx, requested: np.ndarray, action: np.ndarray, gid: str = "") -> GraspResult:
        with self._lock:
            if not self.backend.connected:
                # The idle poll held the robot when this grasp was accepted, and its read lost the connection:
                # refused as one asked while down is (the caller retries it), not failed on the robot.
                self._interrupted = self.ledger.awaiting_clear()   # the reconnect clears after them, as before
                if gid:
                    self._forget(ctx, gid)
                raise Refused(f"robot at {self.backend.address} is not connected ({self.down_reason}); nothing "
                              f"moved", kind="unavailable")
            result = self._grasp(ctx, requested, action, gid)
        status = "failed" if not result.ok else "failed_after_squeeze" if result.error else "executed"
        result = dataclasses.replace(result, grasp_id=gid, status=status)
        if gid:
            self._note(ctx, gid, lambda: self.ledger.finish(gid, result))
        return result

    def _grasp(self, ctx, requested: np.ndarray, action: np.ndarray, gid: str = "") -> GraspResult:
        """`action` is the checked one (z clamped, rz wrapped); the reply echoes `requested` as sent."""
        c, b = self.config, self.backend
        x, y, z, rz, d = action
        executed = np.full(5, np.nan)
        timings: dict = {}
        state = _StatePublisher(ctx, b, c.state_period_s)
        above, observation = [x, y, z + c.approach_height], list(c.observation)
        steps = [("open", lambda p: self._open_if_needed(p)),
                 ("above", lambda p: b.move_cartesian(above, rz, p)),
                 ("descend", lambda p: b.move_cartesian([x, y, z], rz, p)),
                 ("close", lambda p: b.gripper_grasp(d, p)),
                 ("release", lambda p: b.gripper_move(c.open_width, p)),
                 ("lift", lambda p: b.move_cartesian(above, rz, p)),
                 ("retreat", lambda p: b.move_cartesian(observation, c.observation_yaw_deg, p))]
        t_start = time.monotonic()
        phase = ""
        try:
            phase = "rise"
            if self._below_safe_height():  # e.g. left low by a failure it could not rise from
                steps.insert(0, ("rise", lambda p: self._rise_clear(p)))
            else:
                self._drop_clear_marks(self.ledger.awaiting_clear())
            for phase, step in steps:
                t0 = time.monotonic()
                state.phase = STATE_PHASE.get(phase, phase)
                state.publish(force=True)
                if gid:
                    self._note(ctx, gid, lambda: self.ledger.phase(gid, phase))
                step(state.tick)
                if phase == "rise":   # clear of the clay: what an earlier instance left low is dealt with
                    self._drop_clear_marks(self.ledger.awaiting_clear())
                if phase == "descend":  # the executed pose: measured at the bottom
                    pos, quat = b.tcp_pose()
                    executed[:4] = [*pos, quat_to_yaw_deg(quat)]
                elif phase == "close":
                    if c.hold_closed_s > 0:
                        time.sleep(c.hold_closed_s)
                    executed[4] = b.gripper_width()
                timings[phase] = time.monotonic() - t0
            timings["total"] = time.monotonic() - t_start
            self.grasps += 1
            self.unrecovered = False
            state.phase = "idle"
            state.publish(force=True)
            return GraspResult(requested=requested, executed=executed, timings_s=timings)
        except RobotError as exc:
            return self._failed(state, requested, executed, timings, phase, exc, t_start)

    def _open_if_needed(self, progress) -> None:
        if self.backend.gripper_width() < self.config.open_width - 0.005:
            self.backend.gripper_move(self.config.open_width, progress)

    @property
    def safe_height(self) -> float:
        return self.config.safe_height or self.config.observation[2]

    def _below_safe_height(self) -> bool:
        return float(self.backend.tcp_pose()[0][2]) < self.safe_height - LOW_TOLERANCE

    def _rise_clear(self, progress) -> bool:
        """From below the safe height: open the fingers (rising with them closed would lift the clay), then go
        straight up to it at the same x, y and yaw. False when already high enough."""
        if not self._below_safe_height():
            return False
        self._open_if_needed(progress)
        self.backend.move_vertical(self.safe_height, progress)
        return True

    def _failed(self, state, requested, executed, timings, phase, exc, t_start) -> GraspResult:
        self.robot_errors += 1
        text = f"robot error during {phase!r}: {exc}"
        recovered = False
        if self.backend.connected:
            try:
                recovered = self.backend.recover()
            except RobotError as rexc:
                text += f"; error recovery failed: {rexc}"
        if recovered:  # out of the clay before anything else moves sideways
            state.phase = "retreat"
            try:
                if self._rise_clear(state.tick):
                    text += f"; rose straight up to z={self.safe_height:g}"
            except RobotError as rexc:
                text += f"; could not rise clear of the clay ({rexc}): the next grasp rises first"
                try:
                    recovered = self.backend.connected and self.backend.recover()
                except RobotError:
                    recovered = False
        text += "; recovered" if recovered else "; not recovered"
        self.last_robot_error, self.unrecovered = text, not recovered
        self.log.error(text)
        timings["total"] = time.monotonic() - t_start
        state.phase = "error"
        state.publish(force=True)
        # After the fingers closed to d, the clay is shaped as the grasp meant, whatever failed on the way out:
        # the grasp is made (ok, as the ledger says of one interrupted there), its error kept.
        squeezed = phase in AFTER_SQUEEZE
        # While they closed nobody knows how far they got, as of a grasp a restart interrupted there (ledger.py).
        made = ("; the squeeze was made before it" if squeezed else
                "; the clay may be squeezed (the fingers were closing)" if phase == "close" else "")
        return GraspResult(requested=requested, executed=executed, timings_s=timings, ok=squeezed, error=text + made)


def _action_text(action) -> str:
    return "[" + ", ".join(f"{v:g}" for v in action) + "]"


class _StatePublisher:
    """ArmState from the grasp worker, at most every `period` s (and at every phase change)."""

    def __init__(self, ctx, backend: ArmBackend, period: float):
        self.ctx, self.backend, self.period = ctx, backend, period
        self.phase, self.last, self.width = "idle", -math.inf, None   # None: not read yet

    def tick(self) -> None:
        self.publish()

    def publish(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self.last < self.period:
            return
        self.last = now
        try:
            pos, quat = self.backend.tcp_pose()
            # The fingers only move in these phases; the first message reads it too (a grasp may start by
            # rising with the fingers still closed: it said 0.0 m there, whatever their opening).
            if self.width is None or self.phase in ("open", "close", "release", "idle"):
                self.width = self.backend.gripper_width()
        except RobotError:
            return  # the grasp itself will report it
        self.ctx.publish("state", ArmState(position=pos, quaternion_xyzw=quat, gripper_width=self.width,
                                           phase=self.phase))
