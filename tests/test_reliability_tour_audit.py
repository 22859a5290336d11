"""A running cell broken the way real life does (README "Reliability"): its terminal closed (SIGHUP) under
`up`, under a service and under `sculpt`, `up`'s output cut off (sculptbot/runtime/signals.py,
sculptbot/runtime/launch.py, sculptbot/apps/commands/sculpt.py), and a capture round whose frames the
cameras lost while the world restarted (sculptbot/apps/cell.py).

SIGHUP's default ended a process on the spot: `up` with no orderly stop (its children left to the parent-death
signal, its watchdog folder for the next `up` to clear), `sculpt` without its episode's log or PNG. And a
terminal that hung up fails every write with EIO, so a process that stops in order after it must not write
there: `up` failed in its own stop, and a pump relaying a child's lines died, leaving that child blocked on
a full pipe."""
from __future__ import annotations

import errno
import io
import os
import signal
import subprocess
import sys
import threading
import time

import psutil
import pytest

from sculptbot.runtime.launch import Output, WATCHDOG_DIR_PREFIX
from sculptbot.runtime.signals import detach_hung_up_terminal, on_stop_signal
from tests.conftest import ROOT, free_port, sculptbot_cmd, stop
from tests.test_launcher import service_pids, wait_for


@pytest.fixture(autouse=True)
def sighup_as_a_terminal_gives_it():
    """The suite itself may run with SIGHUP ignored (`nohup make test`), which its children inherit: these
    tests deliver SIGHUP as a closing terminal does, so they start from its default, and put it back."""
    previous = signal.signal(signal.SIGHUP, signal.SIG_DFL)
    yield
    signal.signal(signal.SIGHUP, previous)


def _hung_up_terminal() -> int:
    """The terminal side of a pty whose other side (the terminal window) has closed."""
    master, slave = os.openpty()
    os.close(master)
    return slave


def test_a_hung_up_terminal_is_pointed_at_dev_null_and_nothing_else_is():
    dead = _hung_up_terminal()
    with pytest.raises(OSError) as failed:
        os.write(dead, b"x")
    assert failed.value.errno == errno.EIO
    master, live = os.openpty()
    reader, writer = os.pipe()
    os.close(reader)   # a pipe whose reader left: EPIPE, not a terminal; left as it is
    try:
        assert detach_hung_up_terminal((dead, live, writer)) == [dead]
        assert os.write(dead, b"dropped\n") == 8   # /dev/null now
        assert os.readlink(f"/proc/self/fd/{dead}") == os.devnull
        assert os.readlink(f"/proc/self/fd/{live}").startswith("/dev/pts/")
    finally:
        for fd in (dead, live, master, writer):
            os.close(fd)


def test_sighup_stops_as_sigterm_does_unless_nohup_ignores_it():
    seen = threading.Semaphore(0)
    restore = on_stop_signal(seen.release)
    try:
        os.kill(os.getpid(), signal.SIGHUP)
        assert seen.acquire(timeout=10)
    finally:
        restore()
    previous = signal.signal(signal.SIGHUP, signal.SIG_IGN)   # as `nohup` starts a command
    try:
        restore = on_stop_signal(seen.release)
        assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
        restore()
        assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGHUP, previous)


STOPS_THEN_SAYS_SO = """
import sys, threading
sys.path.insert(0, sys.argv[1])
from sculptbot.runtime.signals import on_stop_signal
stop = threading.Event()
on_stop_signal(stop.set)
print("ready", flush=True)
stop.wait(60)
print("stopped: the file is finished", flush=True)   # as `record` ends
"""


def test_a_process_stopped_after_its_terminal_hung_up_ends_cleanly_not_at_its_last_line():
    """`sculpt` stops its recorder with SIGINT once its terminal has closed; the recorder finished its file and
    then failed at its last line (EIO): status 1, and `sculpt` said the recorder had failed."""
    master, terminal = os.openpty()
    job = subprocess.Popen([sys.executable, "-c", STOPS_THEN_SAYS_SO, ROOT], stdin=subprocess.DEVNULL,
                           stdout=terminal, stderr=terminal, start_new_session=True)
    os.close(terminal)
    try:
        said = b""
        while b"ready" not in said:
            said += os.read(master, 1024)
        os.close(master)   # the window closes
        master = None
        job.send_signal(signal.SIGINT)
        assert job.wait(30) == 0
    finally:
        if master is not None:
            os.close(master)
        stop(job)


class _Gone(io.StringIO):
    def write(self, text):
        raise OSError(errno.EIO, "Input/output error")


def test_ups_output_cut_off_loses_lines_not_the_pumps_that_drain_its_children():
    """A pump that raised at its first write stopped reading its child's pipe: 64 KiB of its logging later
    the child blocked for good, and `up`'s watchdog killed it, and again."""
    out = Output(8, _Gone(), _Gone())
    out.line("up", "said to no one")   # no exception
    reader, writer = os.pipe()
    pump = out.pump("chatty", os.fdopen(reader, "rb"), out.err)
    with os.fdopen(writer, "wb") as child:
        for _ in range(2000):   # 2000 x 100 bytes: three times a pipe's buffer, blocked were it not drained
            child.write(b"x" * 99 + b"\n")
    pump.join(30)
    assert not pump.is_alive()


def _watchdog_dirs(pid: int) -> list[str]:
    import tempfile
    base = tempfile.gettempdir()
    return [d for d in os.listdir(base) if d.startswith(f"{WATCHDOG_DIR_PREFIX}{pid}-")]


def test_up_whose_terminal_closed_stops_its_cell_in_order(tmp_path):
    """The terminal closes (its pty hangs up, the shell sends SIGHUP): `up` stops its services and router as on
    Ctrl-C, its lines going nowhere, exits 0, and leaves no process and no watchdog folder behind."""
    launch = tmp_path / "cell.yaml"
    launch.write_text(f"robot: hup{os.getpid()}\nrouter: tcp/127.0.0.1:{free_port()}\n"
                      "services: [{kind: adder}, {kind: ticker}]\n")
    master, terminal = os.openpty()
    job = subprocess.Popen(sculptbot_cmd("up", str(launch)), cwd=ROOT, stdin=subprocess.DEVNULL, stdout=terminal,
                           stderr=terminal, start_new_session=True)
    os.close(terminal)
    drained = threading.Thread(target=lambda: _read_all(master), daemon=True)   # the terminal window, reading
    drained.start()
    try:
        up = psutil.Process(job.pid)
        cell = wait_for(lambda: (lambda p: p if len(p) == 4 else None)(up.children()), 60,
                        "router, custodian, adder and ticker")
        wait_for(lambda: _watchdog_dirs(job.pid), 30, "up's watchdog folder")
        os.close(master)   # the window closes: the pty hangs up ...
        drained.join(10)
        os.kill(job.pid, signal.SIGHUP)   # ... and the terminal's session gets SIGHUP
        assert job.wait(60) == 0
        wait_for(lambda: not _alive(cell), 30, "the cell of an `up` whose terminal closed to exit")
        assert not _watchdog_dirs(job.pid)
    finally:
        stop(job)


def _alive(procs: list[psutil.Process]) -> list[psutil.Process]:
    out = []
    for p in procs:
        try:
            if p.is_running() and p.status() != psutil.STATUS_ZOMBIE:
                out.append(p)
        except psutil.NoSuchProcess:
            pass
    return out


def _read_all(fd: int) -> None:
    try:
        while os.read(fd, 65536):
            pass
    except OSError:   # closed
        pass


def test_sculpt_whose_terminal_closed_stops_the_cell_it_launched_and_says_so(tmp_path):
    """SIGHUP ended `sculpt` on the spot (the episode so far not kept); now it stops as on SIGTERM, its last
    line naming the hang-up, exit 129, and the cell it launched is stopped."""
    launch = tmp_path / "launch.yaml"
    launch.write_text(f"robot: hupsculpt{os.getpid()}\nrouter: tcp/127.0.0.1:{free_port()}\n"
                      "services: [{kind: adder}]\n")   # never the services awaited: it waits until stopped
    err = tmp_path / "stderr"
    with open(err, "w") as fh:
        job = subprocess.Popen(sculptbot_cmd("sculpt", "--target", "line", "--no-check", "--launch", str(launch),
                                             "--out", str(tmp_path / "out"), "--recording", str(tmp_path / "r.mcap")),
                               cwd=ROOT, stdout=subprocess.DEVNULL, stderr=fh, text=True, start_new_session=True)
    try:
        def launched():
            return next((p for p in psutil.Process(job.pid).children() if "up" in p.cmdline()), None)
        up = wait_for(launched, 60, "the `up` that sculpt launched")
        cell = wait_for(lambda: (lambda p: p if len(p) == 2 else None)(service_pids(up)), 60, "router and adder")
        os.kill(job.pid, signal.SIGHUP)
        rc = job.wait(90)
        pids = [up.pid, *cell.values()]
        alive = lambda: [p for p in pids if psutil.pid_exists(p)   # noqa: E731
                         and psutil.Process(p).status() != psutil.STATUS_ZOMBIE]
        wait_for(lambda: not alive(), 60, "the cell of a sculpt that hung up to exit")
        lines = err.read_text().strip().splitlines()
        assert rc == 128 + signal.SIGHUP and lines[-1] == "sculptbot sculpt: hung up (SIGHUP: its terminal closed)", \
            err.read_text()
    finally:
        stop(job)


def test_a_capture_round_whose_frame_a_camera_lost_ends_at_its_heartbeat_not_its_timeout(router):
    """A camera whose world does not render (restarting: every world restart in a sculpt) publishes no frame
    for that round, and says so only in its heartbeat ("missed"); the round waited out its whole timeout (60 s
    in observe, twice in a row in the tour). It ends at that heartbeat now, naming the camera and why, and
    observe starts a new round."""
    from sculptbot.apps.cell import Cell
    from sculptbot.interfaces import RenderRequest
    from sculptbot.runtime.bus import Bus
    from sculptbot.runtime.live import run_live
    from sculptbot.runtime.service import Refused
    from services.camera.service import CameraService

    def restarting(_request):
        raise Refused("the world is restarting")
    with Bus(router) as world, Cell(router, cameras=("cam1",)) as cell:
        world.serve("world/render", restarting, RenderRequest)
        service = CameraService(CameraService.Config(name="cam1", trigger=True), name="cam1")
        stop_camera = threading.Event()
        thread = threading.Thread(target=run_live, args=(service, router, stop_camera, False), daemon=True)
        thread.start()
        try:
            cell.wait_for(["cam1"], timeout=60)
            wait_for(lambda: "cam1" in cell._camera_losses, 30, "cam1's first heartbeat")
            t0 = time.monotonic()
            with pytest.raises(TimeoutError, match=r"\['cam1'\] lost their frame \(.*the world is restarting"):
                cell.capture(timeout=120)
            assert time.monotonic() - t0 < 60
            assert service.health()[1]["lost_frame"] == cell._round   # the camera says which round it lost
            # A loss said late, of an earlier round (heartbeats are 1 s apart), does not end a later round.
            # (camX: a name no live heartbeat writes over meanwhile.)
            before = {"camX": ("i", 3, "", 7)}
            cell._camera_losses["camX"] = ("i", 4, "round 7's, said late", 7)
            assert cell._lost_frames(before, ["camX"], 8) == {}
            cell._camera_losses["camX"] = ("i", 5, "this round's", 8)
            assert cell._lost_frames(before, ["camX"], 8) == {"camX": "this round's"}
        finally:
            stop_camera.set()
            thread.join(10)


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))
