"""Command errors are one line on stderr naming what was wrong, exit 2 for bad input and 1 for a runtime
failure, no traceback unless --log-level DEBUG; a query to a namespace where nothing runs fails fast."""
from __future__ import annotations

import dataclasses
import re
import signal
import subprocess
import time

import numpy as np
import pytest

from tests.conftest import sculptbot_cmd


def run(*args, timeout=120):
    return subprocess.run(sculptbot_cmd(*args), capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def bad_targets(tmp_path_factory):
    d = tmp_path_factory.mktemp("targets")
    np.save(d / "nan.npy", np.full((100, 3), np.nan))
    np.save(d / "flat.npy", np.zeros((100, 2)))
    np.save(d / "three.npy", np.array([[0.6, 0.0, 0.24]] * 3))
    np.save(d / "off_stage.npy", np.random.default_rng(0).random((100, 3)) * 1000)
    (d / "text.npy").write_text("hello world")
    (d / "bad.ply").write_text("ply\nformat nonsense\n")
    np.save(d / "floating.npy", np.random.default_rng(1).random((2048, 3)) * [0.06, 0.06, 0.025] + [0.57, -0.03, 0.3])
    return d


@pytest.mark.parametrize("name, expect", [("nan.npy", "NaN"), ("flat.npy", "(N, 3)"), ("three.npy", "3 points"),
                                          ("off_stage.npy", "not on the stage"), ("text.npy", "not a readable"),
                                          ("bad.ply", "no points"), ("floating.npy", "above the stage top"),
                                          ("missing.npy", "neither a library"),
                                          ("no-such-shape", "neither a library")])
def test_bad_sculpt_targets_are_one_line_errors(bad_targets, name, expect):
    r = run("sculpt", "--target", str(bad_targets / name) if name.endswith((".npy", ".ply")) else name)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and expect in r.stderr
    assert len([line for line in r.stderr.splitlines() if line.startswith("sculptbot sculpt: error")]) == 1



@pytest.mark.parametrize("command", ["sculpt", "demo"])
def test_a_recording_that_cannot_be_written_is_refused_before_launching(tmp_path, command):
    """Before: the cell's cold start (a minute or more), then 60 s waiting for a recorder that had failed at
    once, then "services not up after 60 s: ['recorder']". Now one line, before anything is launched."""
    full = tmp_path / "full.mcap"
    full.write_bytes(b"x" * 10)
    target = ["--target", "line"] if command == "sculpt" else []
    for path, expect in [(tmp_path / "no" / "dir.mcap", "no such directory"), (full, "exists (10 bytes)"),
                         (tmp_path, "is a directory")]:
        t0 = time.monotonic()
        r = run(command, *target, "--launch", "launch/sim.yaml", "--recording", str(path))
        assert r.returncode == 2 and f"sculptbot {command}: error: --recording: " in r.stderr, r.stderr
        assert expect in r.stderr and "launching" not in r.stdout and time.monotonic() - t0 < 60


def test_waiting_for_a_service_ends_when_its_process_has_exited(router):
    from sculptbot.apps.cell import Cell
    exited = subprocess.Popen(["python3", "-c", "raise SystemExit(3)"])
    exited.wait(30)
    t0 = time.monotonic()
    with Cell(router) as cell, pytest.raises(RuntimeError, match=r"the recorder this command started exited "
                                                                 r"\(status 3\) before coming up"):
        cell.wait_for(["recorder"], timeout=60, started={"recorder": exited})
    assert time.monotonic() - t0 < 20


def test_a_launched_cell_that_exits_ends_the_wait_and_one_already_serving_the_namespace_is_not_launched_on(router):
    """`sculpt --launch` on a robot namespace another cell serves used to drive that cell (its own `up` had
    exited on the taken port); and an `up` refusing its launch file left sculpt waiting 900 s."""
    import threading

    from sculptbot.apps.cell import Cell
    from sculptbot.runtime.example_services import Adder
    from sculptbot.runtime.live import run_live
    from tests.test_recorder import wait_live
    started = []
    with Cell(router) as cell:
        up = cell.launch(lambda: started.append(1) or subprocess.Popen(["python3", "-c", "raise SystemExit(2)"]))
        t0 = time.monotonic()
        with pytest.raises(RuntimeError, match=r"the cell this command launched \(`sculptbot up`\) exited "
                                               r"\(status 2\)"):
            cell.wait_for(["world", "arm"], timeout=60)
        assert time.monotonic() - t0 < 20 and up.returncode == 2
    stop = threading.Event()
    thread = threading.Thread(target=run_live, args=(Adder(), router), kwargs={"stop": stop, "install_signals": False})
    thread.start()
    try:
        wait_live(router, "adder")
        with Cell(router) as cell, pytest.raises(RuntimeError, match=r"already has live services \(adder\)"):
            cell.launch(lambda: started.append(2))
    finally:
        stop.set()
        thread.join(20)
    assert started == [1]   # the second launch never started anything


def test_sigusr1_prints_every_threads_stack_and_the_command_goes_on(tmp_path):
    """`kill -USR1 PID` on any sculptbot process: where each thread is (what a hang shows), without stopping it."""
    from tests.conftest import free_port, stop, wait_port
    port = free_port()
    err = open(tmp_path / "stderr", "w+")
    proc = subprocess.Popen(sculptbot_cmd("router", "--listen", f"tcp/127.0.0.1:{port}"), stdout=subprocess.DEVNULL,
                            stderr=err, text=True)
    try:
        wait_port(port, 60)
        proc.send_signal(signal.SIGUSR1)
        deadline = time.monotonic() + 20
        while "most recent call first" not in (tmp_path / "stderr").read_text() and time.monotonic() < deadline:
            time.sleep(0.2)
        dump = (tmp_path / "stderr").read_text()
        # Our own frames, wherever the router is then (opening its session, or waiting in its command).
        assert "most recent call first" in dump and re.search(r'sculptbot/(runtime|apps)/\S+\.py", line \d+', dump), dump
        assert proc.poll() is None                  # still routing
    finally:
        stop(proc)
        err.close()

def test_unknown_service_kind_and_debug_traceback():
    r = run("run", "no-such-kind")
    assert r.returncode == 2 and "unknown service kind 'no-such-kind'" in r.stderr and "Traceback" not in r.stderr
    # bad input ends with what was wrong: the exception's type and the traceback hint are for failures
    assert "--log-level DEBUG" not in r.stderr and "(ValueError" not in r.stderr, r.stderr
    r = run("--log-level", "DEBUG", "run", "no-such-kind")
    assert r.returncode != 0 and "Traceback" in r.stderr


def test_no_router_at_connect_is_said_without_zenohs_source_paths():
    from tests.conftest import free_port
    r = run("status", "--mode", "client", "--connect", f"tcp/127.0.0.1:{free_port()}")
    line = r.stderr.strip().splitlines()[-1]
    assert r.returncode == 1 and line.startswith("sculptbot status: failed: Unable to connect"), r.stderr
    assert line.endswith("; --log-level DEBUG shows the traceback)"), line   # a failure says how to see where
    assert ".rs:" not in line and "is `sculptbot up` or `sculptbot router` running" in line, line


def test_shared_memory_a_file_size_limit_refuses_is_named_with_the_way_round():
    """zenoh's shared-memory segment is a file: under `ulimit -f` every command that opens the bus failed with
    "Unable to create POSIX shm segment: OS error 27", naming neither the cause nor --no-shm."""
    import resource

    def limited():
        resource.setrlimit(resource.RLIMIT_FSIZE, (1024, 1024))
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)   # the write fails (EFBIG) instead of killing the process
    out = subprocess.run(sculptbot_cmd("status", "--timeout", "1"), capture_output=True, text=True, timeout=60,
                         preexec_fn=limited)
    assert out.returncode == 1 and "Unable to create POSIX shm segment" in out.stderr and "a file-size limit, `ulimit -f`, or a full /dev/shm?): --no-shm runs without it" \
        in out.stderr, out.stderr
    out = subprocess.run(sculptbot_cmd("status", "--timeout", "1", "--no-shm"), capture_output=True, text=True,
                         timeout=60, preexec_fn=limited)
    assert "shm" not in out.stderr, out.stderr


def test_query_to_an_empty_namespace_fails_fast_naming_it(router):
    t0 = time.monotonic()
    nobody = dataclasses.replace(router, robot="nobody")
    r = run("arm", "grasp", "0.6", "0", "0.23", "0", "0.02", "--timeout", "120", *nobody.to_args())
    elapsed = time.monotonic() - t0
    assert r.returncode != 0 and "'nobody'" in (r.stdout + r.stderr) and "no service is running" in r.stdout + r.stderr
    assert elapsed < 40                     # the query itself gives up after 8 s (process start-up aside)


def test_up_dry_run_validates_kinds_and_config_keys(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("services:\n  - kind: no-such-kind\n  - kind: planner\n    config: {bogus: 1}\n")
    r = run("up", "--dry-run", str(bad))
    assert r.returncode == 2 and "unknown kind 'no-such-kind'" in r.stderr and "unknown config keys ['bogus']" in r.stderr
    for shipped in ("launch/sim.yaml", "launch/hardware.yaml"):
        assert run("up", "--dry-run", shipped).returncode == 0


def test_query_to_a_missing_service_names_it_and_the_namespace(router):
    """Other services are live (an adder), the arm is not: the grasp fails after 8 s naming what is missing."""
    import threading

    from sculptbot.runtime.example_services import Adder
    from sculptbot.runtime.live import run_live
    from tests.test_recorder import wait_live
    stop = threading.Event()
    thread = threading.Thread(target=run_live, args=(Adder(), router), kwargs={"stop": stop, "install_signals": False})
    thread.start()
    try:
        wait_live(router, "adder")
        t0 = time.monotonic()
        r = run("arm", "grasp", "0.6", "0", "0.23", "0", "0.02", "--timeout", "120", *router.to_args())
        elapsed = time.monotonic() - t0
    finally:
        stop.set()
        thread.join(20)
    out = r.stdout + r.stderr
    assert r.returncode != 0 and "serves arm/grasp" in out and f"'{router.robot}'" in out and "adder" in out, out
    assert "Traceback" not in out and elapsed < 40, (elapsed, out)


def test_other_libraries_speak_from_warning_up_unless_verbose(monkeypatch):
    """What a person reads is SculptBot's own progress (franky-sim logs every motion at INFO)."""
    import logging
    import os

    from sculptbot.apps.cli import VERBOSE_ENV, _QuietLibraries
    quiet = _QuietLibraries()
    record = lambda name, level: logging.LogRecord(name, level, __file__, 1, "x", None, None)
    assert quiet.filter(record("sculptbot.arm", logging.INFO))
    assert not quiet.filter(record("franky_sim.franka_server", logging.INFO))
    assert quiet.filter(record("franky_sim.franka_server", logging.WARNING))
    monkeypatch.delenv(VERBOSE_ENV, raising=False)
    r = subprocess.run([*sculptbot_cmd("--verbose", "run", "--list")], capture_output=True, text=True, timeout=60,
                       env={**os.environ})
    assert r.returncode == 0 and "viewer" in r.stdout  # (and --verbose is a global flag)


def test_up_quiet_starts_services_at_warning_in_one_line():
    from sculptbot.runtime.launch import Entry, Supervisor, _with_log_level
    cmd = ["python", "-m", "sculptbot", "run", "adder", "--name", "a"]
    assert _with_log_level(cmd, "WARNING") == ["python", "-m", "sculptbot", "--log-level", "WARNING", "run",
                                                "adder", "--name", "a"]
    sup = Supervisor([Entry("a", cmd)], quiet=True)
    assert sup.children[0].entry.cmd[3:5] == ["--log-level", "WARNING"]
    assert Supervisor([Entry("a", cmd)]).children[0].entry.cmd == cmd
