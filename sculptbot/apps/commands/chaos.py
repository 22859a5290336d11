"""`sculptbot chaos`: a sculpt over the bus while its services are killed, its inputs fuzzed and its
recordings damaged; a table of what happened.

1. Kills. A simulated cell (`sculptbot up`, a launch file) sculpts a target with a fast planner. At each
   episode step one service is killed with SIGKILL at the moment that hurts most (the world and the arm
   mid-grasp, fusion and a camera mid-observation, the model and the planner mid-plan, the recorder
   mid-step, the router mid-plan, the custodian mid-step); `up` restarts it, the custodian gives it its
   state back, the sculpt loop rides it out. Per
   fault: did the service come back and how fast, what the episode did about it, whether the episode
   completed, whether the recording segment it fell in passes `replay --check`, and what was lost.
   `hang:NAME` stops the service instead (SIGSTOP: it answers nothing and sends no heartbeat; its liveliness
   token lapses with zenoh's lease, about 10 s on); `up`'s watchdog must kill and restart it (launch.py,
   `watchdog_s`). A deadlocked handler, whose token stays, is tests/test_launcher.py's.
   Across the episode: the world's grasp count must equal the grasps the episode executed (no grasp ran
   twice, no clay state lost).
2. Fuzz. Every input topic and queryable of every replayable-or-not service in the cell gets malformed and
   hostile-but-typed payloads (chaos_fuzz.py). Each query must get an error reply; every service must keep
   its instance (no crash) and still serve.
3. Damage. A copy of a recording truncated, and one with flipped bytes inside a chunk: `recordings info`
   must say so, `replay --check` must refuse the damaged one without blaming a service, `recordings
   recover` must keep every intact chunk.

The table is printed and written to OUT/README.md (with OUT/chaos.json). `make chaos` runs it all; the test
suite runs a short version (tests/test_chaos.py).
"""
from __future__ import annotations

import json
import logging
import os
import re
import signal
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from sculptbot.apps.arg_types import folder, int_in
from sculptbot.runtime.bus import BusConfig

from sculptbot.apps import REPO_ROOT as ROOT  # noqa: E402
CELL = ["world", "arm", "cam0", "cam1", "cam2", "cam3", "fusion", "model", "planner"]
# The world goes late, when there is squeezed clay to lose; the hang last (it takes the watchdog's minute).
# The router and the custodian are `up`'s own processes: the router has no liveliness token, so it is back
# when the cell's session is linked to a new one (Injector._kill_router). The custodian
# goes before the planner: the new planner must get its choice back from the new custodian.
ALL_FAULTS = ["arm", "cam1", "fusion", "router", "custodian", "model", "planner", "world", "recorder",
              "hang:model"]
NOT_HANGABLE = ("recorder", "router", "custodian")   # chaos's own process, and two `up`'s watchdog does not watch
HANG = "hang:"
# When to kill: (what the moment is, the topic to watch, a test on its message).
MOMENTS = {
    "world": ("mid-grasp (fingers descending)", "arm/state", lambda m: getattr(m, "phase", "") == "descend"),
    "arm": ("mid-grasp (moving above the clay)", "arm/state", lambda m: getattr(m, "phase", "") == "above"),
    "fusion": ("mid-observation (capture triggered)", "camera/trigger", None),
    "model": ("mid-plan (scoring)", "_trace/model/score", lambda m: getattr(m, "role", "") == "request"),
    "planner": ("mid-plan", "_trace/planner/plan", lambda m: getattr(m, "role", "") == "request"),
    "recorder": ("mid-step", None, None),
    "router": ("mid-plan (scoring)", "_trace/model/score", lambda m: getattr(m, "role", "") == "request"),
    "custodian": ("mid-step", None, None),
}
CAMERA_MOMENT = ("mid-observation (capture triggered)", "camera/trigger", None)


def register(sub) -> None:
    p = sub.add_parser("chaos", help="sculpt while killing services, fuzz every input, damage recordings; "
                                     "print what survived")
    p.add_argument("--launch", default=os.path.join(ROOT, "launch", "sim.yaml"), help="the cell to start")
    p.add_argument("--target", default="X")
    p.add_argument("--faults", default=",".join(ALL_FAULTS),
                   help=f"services to kill, one per episode step, in order (default {','.join(ALL_FAULTS)})")
    p.add_argument("--planner", default="random", help="planner for the episode (a fast one: this tests faults)")
    p.add_argument("--samples", type=int_in(1, 10000), default=200)
    p.add_argument("--no-fuzz", action="store_true")
    p.add_argument("--no-damage", action="store_true")
    p.add_argument("--out", type=folder, default=os.path.join(ROOT, "reports", "chaos"))
    p.set_defaults(func=cmd_chaos)  # the bus is the launched cell's (its launch file)


@dataclass
class Fault:
    service: str
    moment: str
    how: str = "kill"   # "kill": SIGKILL; "hang": SIGSTOP, left to `up`'s watchdog
    step: int = -1
    killed_at: float = 0.0
    back_after_s: float | None = None
    trigger_seen: bool = True
    segment: str = ""
    happened: list[str] = field(default_factory=list)
    lost: str = "none"


# ----------------------------------------------------------------------------------------- processes

def _children(up_pid: int) -> dict[str, int]:
    import psutil
    found = {}
    for child in psutil.Process(up_pid).children(recursive=True):
        try:
            cmd = child.cmdline()
        except psutil.Error:
            continue
        if "--name" in cmd:
            found[cmd[cmd.index("--name") + 1]] = child.pid
        elif "custodian" in cmd[3:4]:
            found["custodian"] = child.pid
        elif "router" in cmd[3:4]:
            found["router"] = child.pid
    return found


class Recorder:
    """The episode's recorder, restarted into a new segment file after each kill."""

    def __init__(self, cfg: BusConfig, out: str):
        self.cfg, self.out, self.segments, self.proc = cfg, out, [], None

    def start(self, cell, old: set[str] | None = None) -> str:
        from sculptbot.apps.cell import spawn_sculptbot
        path = os.path.join(self.out, f"chaos-{len(self.segments)}.mcap")
        self.segments.append(path)
        self.proc = spawn_sculptbot("record", "--overwrite", "-o", path, *self.cfg.to_args())
        if _wait_new_instance(cell, "recorder", old, 60) is None:
            raise RuntimeError("the recorder did not come up")
        return path

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait()

    def stop(self) -> None:
        from sculptbot.apps.cell import stop_process
        if self.proc is not None:
            stop_process(self.proc)


def _instances(cell, name: str) -> set[str]:
    return {i for s, i in cell.bus.live_services() if s == name}


def _wait_new_instance(cell, name: str, old: set[str] | None, timeout: float) -> float | None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        now = _instances(cell, name)
        if now and (old is None or now - old):
            return time.monotonic() - t0
        time.sleep(0.1)
    return None


# ----------------------------------------------------------------------------------------- the episode

class Injector(threading.Thread):
    """Kills faults[i] during episode step i, at its moment; waits for the service to come back."""

    def __init__(self, cell, up_pid: int, faults: list[Fault], recorder: Recorder):
        super().__init__(daemon=True, name="chaos-injector")
        self.cell, self.up_pid, self.faults, self.recorder = cell, up_pid, faults, recorder
        self.step = threading.Semaphore(0)
        self.events: dict[str, threading.Event] = {}
        self.stop_event = threading.Event()
        self.error = ""
        self.state_grasps: list[tuple[float, int]] = []  # world/state grasps as they were published
        from sculptbot.interfaces import ArmState, ClayState, QueryTrace, Tick
        types = {"arm/state": ArmState, "camera/trigger": Tick, "_trace/model/score": QueryTrace,
                 "_trace/planner/plan": QueryTrace}
        for topic, cls in types.items():
            cell.bus.subscribe(topic, lambda m, t=topic: self._seen(t, m), cls)
        cell.bus.subscribe("world/state", lambda m: self.state_grasps.append((time.monotonic(), m.grasps)),
                           ClayState)
        self._armed: tuple | None = None
        self._fired = threading.Event()

    def _seen(self, topic: str, msg) -> None:
        armed = self._armed
        if armed and armed[0] == topic and (armed[1] is None or armed[1](msg)):
            self._armed = None
            self._fired.set()

    def next_step(self) -> None:
        self.step.release()

    def run(self) -> None:
        try:
            for i, fault in enumerate(self.faults):
                self.step.acquire()  # the episode began step i
                if self.stop_event.is_set():
                    return
                fault.step = i
                _, topic, test = CAMERA_MOMENT if fault.service.startswith("cam") else MOMENTS[fault.service]
                if topic is not None:
                    self._fired.clear()
                    self._armed = (topic, test)
                    fault.trigger_seen = self._fired.wait(120)
                    self._armed = None
                self._kill(fault)
        except Exception as exc:  # reported in the table; the episode goes on
            self.error = f"{type(exc).__name__}: {exc}"

    def _kill(self, fault: Fault) -> None:
        fault.killed_at = time.monotonic()
        if fault.service == "recorder":
            fault.segment = self.recorder.segments[-1]
            old = _instances(self.cell, "recorder")
            self.recorder.kill()
            down = time.monotonic()
            self.recorder.start(self.cell, old)
            fault.back_after_s = time.monotonic() - down
            fault.lost = (f"what was published in the {fault.back_after_s:.1f} s between the segments; "
                          "the last unflushed chunk (flushed every 0.5 s) at most")
            fault.happened.append(f"recorder killed; a new one writes {os.path.basename(self.recorder.segments[-1])}")
            return
        fault.segment = self.recorder.segments[-1]
        if fault.service == "router":
            self._kill_router(fault)
            return
        old = _instances(self.cell, fault.service)
        pid = _children(self.up_pid).get(fault.service)
        if pid is None:
            raise RuntimeError(f"no process for {fault.service} under `up`")
        before = [g for _, g in self.state_grasps]
        import psutil
        proc = psutil.Process(pid)   # knows its start time: a later pid of the same number is not it
        proc.send_signal(signal.SIGSTOP if fault.how == "hang" else signal.SIGKILL)
        fault.back_after_s = _wait_new_instance(self.cell, fault.service, old, 180)
        if fault.how == "hang":
            if fault.back_after_s is None and proc.is_running():
                proc.send_signal(signal.SIGCONT)   # not left stopped for ever
            fault.happened.append("stopped, so hung (no answer, no heartbeat); "
                                  + ("`up`'s watchdog killed and restarted it" if fault.back_after_s is not None
                                     else "NOT restarted by the watchdog within 180 s"))
        if fault.service == "world":
            t_kill = fault.killed_at
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and not [g for t, g in self.state_grasps if t > t_kill + 0.5]:
                time.sleep(0.2)
            after = [g for t, g in self.state_grasps if t > t_kill + 0.5]
            if before and after:
                fault.happened.append(f"clay restored after {after[0]} grasps (had {before[-1]})")
                if after[0] != before[-1]:
                    fault.lost = f"clay state: {before[-1]} grasps before, {after[0]} after the restart"


    def _kill_router(self, fault: Fault) -> None:
        """SIGKILL the router. Back once the cell's own session is linked to a new router (another zenoh id:
        `up` restarted it on its port and the session reconnected), then every service of the cell must be
        heard. The services' peers may keep their links to one another meanwhile, so their liveliness alone
        would not show the router had gone."""
        import psutil
        pid = _children(self.up_pid).get("router")
        if pid is None:
            raise RuntimeError("no router process under `up` (a launch file with `router: false`?)")
        info = self.cell.bus.session.info
        old = {str(z) for z in info.routers_zid()}
        psutil.Process(pid).send_signal(signal.SIGKILL)
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            if {str(z) for z in info.routers_zid()} - old:
                fault.back_after_s = time.monotonic() - fault.killed_at
                missing = set(CELL) - {h.service for h in self.cell.heartbeats()}
                fault.happened.append("`up` restarted the router and the cell's session reconnected to it; "
                                      + (f"NOT heard from since: {', '.join(sorted(missing))}" if missing else
                                         "every service heard from since"))
                return
            time.sleep(0.1)
        fault.happened.append("the cell's session was NOT linked to a new router within 180 s")


def _run_episode(cell, target, faults, injector, log) -> dict:
    from sculptbot.apps.episode import run_episode
    steps_logged = []

    def on_line(line: str) -> None:
        log("  " + line)
        steps_logged.append(line)
        if line.startswith("step ") and "->" in line:
            injector.next_step()  # the step's grasp is done: arm the next fault

    injector.start()
    injector.next_step()  # step 0
    try:
        return run_episode(cell, target, max_grasps=len(faults) + 1, seed=0, log=on_line, keep_going=True,
                           max_failures=2 * len(faults))
    finally:
        injector.stop_event.set()
        for _ in faults:
            injector.next_step()


# ----------------------------------------------------------------------------------------- checks

def _check_segments(segments: list[str]) -> dict[str, tuple[int, str]]:
    from sculptbot.apps.commands.replay import render_check
    from sculptbot.runtime.replay_check import check
    results = {}
    for path in segments:
        result = check(path, ["fusion", "model", "planner"])
        results[path] = (result.rc, render_check(result))
    return results


def _segment_gaps(segments: list[str]) -> dict[str, str]:
    """segment -> what the recording lost between it and the next one: per (topic, publisher) stream present
    in both, the sequence numbers missing between the last message of one and the first of the next."""
    from sculptbot.runtime.messages import peek_schema
    from sculptbot.runtime.recordings import iter_messages
    from sculptbot.runtime.messages import MessageError

    def ends(path) -> tuple[dict, dict]:
        """(first, last) sequence number per (topic, publisher) stream, in one read of the file."""
        first: dict = {}
        last: dict = {}
        for rec in iter_messages(path):
            try:
                source = peek_schema(rec.payload)[2].source
            except MessageError:
                continue
            first.setdefault((rec.topic, source), rec.sequence)
            last[(rec.topic, source)] = rec.sequence
        return first, last
    seen = [ends(p) for p in segments]
    out = {}
    for a, (_, last), (first, _) in zip(segments, seen, seen[1:]):
        missing = {k: first[k] - last[k] - 1 for k in last.keys() & first.keys() if first[k] - last[k] > 1}
        topics = sorted({t for t, _ in missing})
        out[a] = (f"{sum(missing.values())} messages on {len(missing)} streams between the segments "
                  f"({', '.join(topics[:6])}{' ...' if len(topics) > 6 else ''})" if missing else
                  "no message of a stream in both segments was missed")
    return out


def fuzz_cell(cell, log) -> list[dict]:
    """Every input and queryable of every service in the cell: malformed and hostile payloads."""
    from sculptbot.runtime.bus import INFO
    from sculptbot.apps.commands.chaos_fuzz import payloads
    from sculptbot.runtime.messages import lookup
    from sculptbot.interfaces import ServiceInfo
    from sculptbot.runtime.service import load_service_class
    infos: dict[str, ServiceInfo] = {}
    for reply in cell.bus.session.get(cell.bus.key(f"{INFO}/*/*"), timeout=5.0):
        if reply.ok is not None:
            from sculptbot.runtime.messages import decode
            info = decode(reply.ok.payload.to_bytes(), expect=ServiceInfo)
            infos[info.service] = info
    before = {s: i for s, i in cell.bus.live_services()}
    errors_before = {h.service: h.errors for h in cell.heartbeats()}
    rows = []
    for name, info in sorted(infos.items()):
        service_class = load_service_class(info.kind)   # its ports only: not checked against this host
        svc = service_class(service_class.check_config(info.config, name=name), name=name)
        ports = [("input", i.topic, i.type) for i in svc.inputs.values()]
        ports += [("query", q.topic, q.request) for q in svc.queryables.values()]
        for kind, topic, cls in ports:
            if cls is None:
                continue
            sent = answered = 0
            timeouts = []
            pub = cell.bus.publisher(topic) if kind == "input" else None
            for why, payload in payloads(lookup(cls.SCHEMA, cls.VERSION)):
                sent += 1
                if pub is not None:
                    pub.put_raw(payload)
                    continue
                replies = list(cell.bus.session.get(cell.bus.key(topic), payload=payload, timeout=15.0))
                if replies and all(r.ok is None for r in replies):
                    answered += 1
                else:
                    timeouts.append(why)
            rows.append({"service": name, "port": f"{kind} {topic}", "payloads": sent,
                         "error_replies": answered if kind == "query" else None, "not_refused": timeouts})
            if pub is not None:
                pub.close()
            log(f"  fuzz {name} {kind} {topic}: {sent} payloads"
                + (f", {answered} error replies" if kind == "query" else "")
                + (f", NOT refused: {timeouts}" if timeouts else ""))
    time.sleep(2.0)
    after = {s: i for s, i in cell.bus.live_services()}
    errors_after = {h.service: h.errors for h in cell.heartbeats()}
    for row in rows:
        row["same_instance"] = before.get(row["service"]) == after.get(row["service"])
        # Every payload is refused and counted: the heartbeat's error count grew by at least what it was sent.
        sent = sum(r["payloads"] for r in rows if r["service"] == row["service"])
        row["errors_counted"] = errors_after.get(row["service"], 0) - errors_before.get(row["service"], 0)
        row["all_refused"] = row["errors_counted"] >= sent and not row["not_refused"]
    return rows


def damage(path: str, out: str) -> list[dict]:
    """A truncated copy and a copy with flipped bytes in a chunk: what info, check and recover make of them."""
    import io

    from mcap.reader import make_reader

    from sculptbot.runtime.recording_tools import recover, summarize
    from sculptbot.runtime.recordings import RecordingReader
    from sculptbot.apps.commands.replay import render_check
    from sculptbot.runtime.replay_check import check
    data = open(path, "rb").read()
    total = sum(1 for _ in RecordingReader(path).messages())
    summary = make_reader(io.BytesIO(data)).get_summary()  # a finished file: its chunk index says where chunks are
    chunks = sorted(c.chunk_start_offset for c in summary.chunk_indexes)
    victim = chunks[len(chunks) // 2]
    cases = {"truncated to 60 %": data[: int(len(data) * 0.6)],
             f"4 bytes flipped inside the chunk at byte {victim}": data[:victim + 64] + bytes(
                 b ^ 0xFF for b in data[victim + 64: victim + 68]) + data[victim + 68:]}
    rows = []
    for what, blob in cases.items():
        bad = os.path.join(out, "damaged.mcap")
        with open(bad, "wb") as fh:
            fh.write(blob)
        s = summarize(bad)
        result = check(bad, ["fusion"])
        rc, lines = result.rc, render_check(result)
        fixed = os.path.join(out, "recovered.mcap")
        r = recover(bad, fixed)
        rows.append({"damage": what, "info": (s["corrupt"][0] if s["corrupt"] else
                                              "NOT finished: " + s["error"] if not s["finished"] else "finished"),
                     "check_rc": rc, "check": lines[0] if lines else "", "recovered": r["messages"], "of": total})
        os.remove(bad)
        os.remove(fixed)
    return rows


# ----------------------------------------------------------------------------------------- the command

def cmd_chaos(args) -> int:
    import subprocess
    import sys

    from sculptbot.apps.cell import Cell, stop_process
    from services.planner.targets import load_target
    names = [f for f in args.faults.split(",") if f]
    target = lambda f: f[len(HANG):] if f.startswith(HANG) else f   # noqa: E731
    unknown = [f for f in names if (target(f) not in MOMENTS and not re.fullmatch(r"cam\d+", target(f)))
               or (f.startswith(HANG) and target(f) in NOT_HANGABLE)]
    if unknown or not names:
        raise ValueError(f"--faults: unknown {unknown or 'none given'}; known: {', '.join(ALL_FAULTS)} (any camera "
                         "camN; hang:NAME for any service but the recorder, the router and the custodian)")
    faults = [Fault(target(f), (CAMERA_MOMENT if target(f).startswith("cam") else MOMENTS[target(f)])[0],
                    "hang" if f.startswith(HANG) else "kill") for f in names]
    load_target(args.target)   # a bad --target or --planner: refused before the cell is launched
    from services.planner.planners import installed_planners
    if args.planner not in installed_planners():
        raise ValueError(f"--planner {args.planner!r}: no such planner (installed: "
                         f"{', '.join(sorted(installed_planners()))})")
    from sculptbot.runtime.launch import bus_config, load_launch
    cfg = bus_config(load_launch(args.launch), None)  # where the launched cell's router listens
    log = lambda line: print("chaos: " + line, flush=True)  # noqa: E731
    retries: list[tuple[float, str]] = []

    class Collect(logging.Handler):
        def emit(self, record):
            retries.append((time.monotonic(), record.getMessage()))
    logging.getLogger("sculptbot.cell").addHandler(Collect())
    os.makedirs(args.out, exist_ok=True)
    up_log = open(os.path.join(args.out, "up.log"), "w")  # the cell's own lines: kept out of the table
    up = subprocess.Popen([sys.executable, "-m", "sculptbot", "up", args.launch], stdout=up_log,
                          stderr=subprocess.STDOUT, start_new_session=True)
    recorder = Recorder(cfg, args.out)
    for old in os.listdir(args.out):
        if old.startswith("chaos-") and old.endswith(".mcap"):
            os.remove(os.path.join(args.out, old))
    report: dict = {"faults": [], "fuzz": [], "damage": []}
    t0 = time.monotonic()
    try:
        with Cell(cfg) as cell:
            log(f"starting the cell ({args.launch})")
            cell.wait_for(CELL, timeout=900)
            recorder.start(cell)
            time.sleep(1.0)
            cell.use_planner(args.planner, {"samples": args.samples})
            injector = Injector(cell, up.pid, faults, recorder)  # before the reset: it watches world/state
            time.sleep(0.5)
            cell.reset()
            completed, episode, error = False, None, ""
            try:
                episode = _run_episode(cell, np.asarray(load_target(args.target), np.float32), faults, injector, log)
                completed = True
            except Exception as exc:
                error = f"{type(exc).__name__}: {exc}"
                log(f"the episode failed: {error}")
            world_grasps = cell.ground_truth(surface_points=64).grasps
            executed = episode["grasps"] if episode else None
            for i, f in enumerate(faults):
                until = faults[i + 1].killed_at if i + 1 < len(faults) and faults[i + 1].killed_at else 1e18
                window = [m for t, m in retries if f.killed_at <= t < until]
                if window:
                    f.happened.append(f"{len(window)} retries by the sculpt loop, e.g. \"{window[0][:140]}\"")
                elif f.service in ("router", "custodian"):   # no query of the episode's goes to either
                    f.happened.append("the sculpt loop needed no retry")
                elif f.service != "recorder":
                    f.happened.append("no retry needed: the query in flight was re-sent until the new instance "
                                      "answered it")
            if episode:
                for failure in episode["failed_grasps"]:
                    step = int(failure.split()[1].rstrip(":"))
                    for f in faults:
                        if f.step == step:
                            f.happened.append("grasp re-planned: " + failure.split(": ", 1)[1][:160])
            report["episode"] = {"completed": completed, "error": error, "executed_grasps": executed,
                                 "world_grasps": world_grasps, "injector_error": injector.error,
                                 "failed_grasps": episode["failed_grasps"] if episode else []}
            # The planner's choice must have survived its restart.
            plans = [h for h in cell.heartbeats() if h.service == "planner"]
            report["episode"]["planner_after"] = (plans[-1].details or {}).get("planner") if plans else None
            recorder.stop()  # the fuzz is not part of the episode's recording
            if not args.no_fuzz:
                log("fuzzing every input and queryable")
                report["fuzz"] = fuzz_cell(cell, log)
                cell.observe()  # everything still serves
                report["after_fuzz"] = "a capture round fused into a clay cloud"
    finally:
        recorder.stop()
        stop_process(up, timeout=90)
    checks = _check_segments(recorder.segments)
    gaps = _segment_gaps(recorder.segments)
    for f in faults:
        rc, lines = checks.get(f.segment, (None, []))
        if f.service == "recorder" and f.segment in gaps:
            f.lost = gaps[f.segment]
        report["faults"].append({**f.__dict__, "check_rc": rc, "check": lines})
    report["segments"] = {os.path.basename(p): {"check_rc": rc, "check": lines} for p, (rc, lines) in checks.items()}
    if not args.no_damage and recorder.segments:
        report["damage"] = damage(recorder.segments[-1], args.out)  # the last segment: stopped cleanly, finished
    report["seconds"] = time.monotonic() - t0
    with open(os.path.join(args.out, "chaos.json"), "w") as fh:
        json.dump(report, fh, indent=1, default=str)
    text = render(report, args)
    with open(os.path.join(args.out, "README.md"), "w") as fh:
        fh.write(text)
    print(text)
    return 0 if survived(report) else 1


def survived(report: dict) -> bool:
    """Every fault survived: the episode completed with no grasp run twice and no clay lost, every killed
    service came back, every segment passes `replay --check`, every hostile payload was refused with the
    service left running, and damage was reported as damage."""
    ep = report.get("episode", {})
    ok = bool(ep.get("completed")) and ep.get("executed_grasps") == ep.get("world_grasps")
    ok = ok and not ep.get("injector_error")
    for f in report["faults"]:
        ok = ok and f["check_rc"] == 0 and f["back_after_s"] is not None
        ok = ok and (f["lost"] == "none" or f["service"] == "recorder")
    ok = ok and all(r["check_rc"] == 0 for r in report.get("segments", {}).values())
    ok = ok and all(r["same_instance"] and r["all_refused"] for r in report["fuzz"])
    for r in report["damage"]:
        if "flipped" in r["damage"]:
            ok = ok and r["check_rc"] == 2 and "corrupt at byte" in r["check"] and 0 < r["recovered"] < r["of"]
        else:
            ok = ok and r["info"].startswith("NOT finished") and r["recovered"] > 0
    return ok


def render(report: dict, args) -> str:
    ep = report["episode"]
    lines = ["# Chaos: a sculpt that survives its services being killed", "",
             f"`sculptbot chaos --faults {args.faults}` on {os.path.relpath(args.launch, ROOT)}, target "
             f"{args.target}, planner {args.planner} ({args.samples} samples); {report['seconds']:.0f} s. "
             "Each fault is a SIGKILL of that service's process at the moment named (`hang`: a SIGSTOP, which "
             "leaves it hung until `up`'s watchdog kills it); `up` restarts it.", "",
             f"Episode: {'completed' if ep['completed'] else 'FAILED: ' + ep['error']}; {ep['executed_grasps']} "
             f"grasps executed, the world counted {ep['world_grasps']} "
             f"({'no grasp ran twice, no clay state lost' if ep['executed_grasps'] == ep['world_grasps'] else 'MISMATCH'}); "
             f"planner after its restart: {ep.get('planner_after')}. `replay --check fusion model planner` per "
             f"segment: " + ", ".join(f"{name} {'OK' if r['check_rc'] == 0 else 'exit ' + str(r['check_rc'])}"
                                      for name, r in report.get("segments", {}).items()) + "."
             + (f" Injector: {ep['injector_error']}." if ep.get("injector_error") else ""), "",
             "| fault | when | back after | what happened | episode completed | `replay --check` (its segment) "
             "| data lost |", "|---|---|---|---|---|---|---|"]
    for f in report["faults"]:
        back = f"{f['back_after_s']:.1f} s" if f["back_after_s"] is not None else "NOT BACK"
        check = {0: "OK", 1: "DIVERGENCE", 2: "not checkable"}.get(f["check_rc"], "-")
        seg = os.path.basename(f["segment"]) if f["segment"] else "-"
        when = f"step {f['step']}, {f['moment']}" + ("" if f["trigger_seen"] else " (moment not seen: killed at 120 s)")
        what = f"kill -9 {f['service']}" if f.get("how", "kill") == "kill" else f"hang {f['service']} (SIGSTOP)"
        lines.append(f"| {what} | {when} | {back} | {'; '.join(f['happened']) or 'nothing visible'} "
                     f"| {'yes' if ep['completed'] else 'no'} | {check} ({seg}) | {f['lost']} |")
    if report["fuzz"]:
        total = sum(r["payloads"] for r in report["fuzz"])
        lines += ["", f"Fuzz: {total} malformed or hostile payloads on {len(report['fuzz'])} inputs and queryables; "
                      f"after them: {report.get('after_fuzz', '-')}.", "",
                  "| service | port | payloads | error replies | refused and counted (service total) "
                  "| service kept its instance |", "|---|---|---|---|---|---|"]
        for r in report["fuzz"]:
            replies = "-" if r["error_replies"] is None else f"{r['error_replies']}/{r['payloads']}"
            lines.append(f"| {r['service']} | {r['port']} | {r['payloads']} | {replies} "
                         f"| {'yes' if r['all_refused'] else 'NO'} ({r['errors_counted']}) "
                         f"| {'yes' if r['same_instance'] else 'NO'} |")
    if report["damage"]:
        lines += ["", "| damage | `recordings info` | `replay --check fusion` | `recordings recover` |", "|---|---|---|---|"]
        for r in report["damage"]:
            lines.append(f"| {r['damage']} | {r['info'][:90]} | exit {r['check_rc']}: {r['check'][:90]} "
                         f"| {r['recovered']} of {r['of']} messages kept |")
    lines.append("")
    lines.append(f"Survived: {'yes' if survived(report) else 'NO'}.")
    return "\n".join(lines) + "\n"


__all__ = ["cmd_chaos", "fuzz_cell", "damage", "survived"]
