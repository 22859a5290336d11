"""Ctrl-C of `sculptbot sculpt` and `sculptbot demo` as a terminal sends it (SIGINT to the whole foreground
process group), and a second Ctrl-C while `sculpt` keeps what it did (sculptbot/apps/commands/sculpt.py);
and a demo grasp the arm would refuse, refused before any cell is launched (demo.py).

A job started in the background (`make test &`, a CI runner) inherits SIGINT ignored, and so would the
commands started here: each is started in its own process group with SIGINT's default handler put back,
as a terminal's foreground job has it."""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess

import numpy as np
import psutil
import pytest

from sculptbot.apps.episode import run_episode
from tests.conftest import ROOT, free_port, sculptbot_cmd, stop
from tests.test_episode import TARGET, InterruptedCell
from tests.test_launcher import service_pids, wait_for


def _foreground_job(argv: list[str], stderr) -> subprocess.Popen:
    """A command as a terminal's foreground job: its own process group, SIGINT acted on."""
    return subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=stderr, text=True,
                            start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


@pytest.mark.parametrize("command", ["sculpt", "demo"])
def test_ctrl_c_of_the_whole_job_stops_the_cell_it_launched(tmp_path, command):
    """The group's SIGINT reaches the command (the cell it launched runs in a session of its own, so the
    command stops it in order): exit 130, its last line says so, nothing of the cell is left, and a rerun
    into the same --out is not refused (no lock or half-written file left in the way)."""
    launch = tmp_path / "launch.yaml"
    launch.write_text(f"robot: ctrlc{command}{os.getpid()}\nrouter: tcp/127.0.0.1:{free_port()}\n"
                      "services: [{kind: adder}]\n")   # never the services awaited: it waits until stopped
    args = ["--target", "line", "--no-check"] if command == "sculpt" else []
    for attempt in range(2):   # the second run: the same --out and --recording folder
        err = tmp_path / f"stderr{attempt}"
        with open(err, "w") as fh:
            job = _foreground_job(sculptbot_cmd(command, *args, "--launch", str(launch), "--out", str(tmp_path / "out"),
                                                "--recording", str(tmp_path / f"run{attempt}.mcap")), fh)
        try:
            def launched():
                return next((p for p in psutil.Process(job.pid).children() if "up" in p.cmdline()), None)
            up = wait_for(launched, 60, f"the `up` that {command} launched")
            cell = wait_for(lambda: (lambda p: p if len(p) == 2 else None)(service_pids(up)), 60, "router and adder")
            pids = [up.pid, *cell.values()]
            os.killpg(job.pid, signal.SIGINT)
            rc = job.wait(90)
            alive = lambda: [p for p in pids if psutil.pid_exists(p)   # noqa: E731
                             and psutil.Process(p).status() != psutil.STATUS_ZOMBIE]
            wait_for(lambda: not alive(), 60, f"the cell of a {command} stopped by Ctrl-C to exit")
            lines = err.read_text().strip().splitlines()
            assert rc == 130 and lines[-1] == f"sculptbot {command}: interrupted", err.read_text()
        finally:
            stop(job)


def test_a_second_ctrl_c_while_the_png_is_drawn_keeps_the_log_and_no_stale_png(tmp_path, capsys, monkeypatch):
    """Keeping an interrupted episode drew the PNG (seconds) before writing the log: a second Ctrl-C in those
    seconds left neither, silently, and an older run's PNG of the same name beside no log."""
    from sculptbot.apps.commands import sculpt
    with pytest.raises(KeyboardInterrupt) as interrupted:
        run_episode(InterruptedCell([0.010, 0.008, 0.006, 0.005]), TARGET, max_grasps=16, log=lambda _: None)
    so_far = interrupted.value.episode_so_far
    png, log = tmp_path / "s.png", tmp_path / "s.json"
    png.write_bytes(b"an older run's picture")

    def drawing(*_, **__):
        raise KeyboardInterrupt   # the second Ctrl-C
    monkeypatch.setattr(sculpt, "save_figure", drawing)
    sculpt._keep_interrupted(argparse.Namespace(target="line", patience=0, keep_going=False, launch=None), "line",
                             TARGET, so_far, str(png), str(log), world_live=True)
    err = capsys.readouterr().err
    kept = json.loads(log.read_text())
    assert kept["stop"] == "interrupted (KeyboardInterrupt)" and sum(1 for s in kept["steps"] if s["executed"]) == 2
    assert not png.exists()
    assert "after 2 grasps" in err and "no PNG (interrupted again while drawing it)" in err and str(log) in err


def test_a_grasp_under_way_when_interrupted_is_said_and_logged(tmp_path, capsys):
    """The PNG's result is the clay last observed; the grasp that was being made may have squeezed it since
    (the arm goes on with a grasp its caller stopped waiting for)."""
    from sculptbot.apps.commands.sculpt import _keep_interrupted
    with pytest.raises(KeyboardInterrupt) as interrupted:
        run_episode(InterruptedCell([0.010, 0.008, 0.006, 0.005]), TARGET, max_grasps=16, log=lambda _: None)
    so_far = interrupted.value.episode_so_far
    png, log = tmp_path / "s.png", tmp_path / "s.json"
    _keep_interrupted(argparse.Namespace(target="line", patience=0, keep_going=False, launch=None), "line", TARGET,
                      so_far, str(png), str(log), world_live=True)
    assert np.allclose(json.loads(log.read_text())["grasp_under_way"], so_far["steps"][-1]["action"])
    assert "was under way: the clay may have been squeezed by it after the last observation" in capsys.readouterr().err


@pytest.mark.parametrize("grasp, expect", [
    (["nan", "0", "0.2", "30", "0.015"], "must be numbers, not NaN or infinity"),
    (["600", "0", "200", "30", "15"], "x=600 outside [0.55, 0.63]; z=200 outside [0.19, 0.25]; d=15 outside"),
    (["0.6", "0", "0.2", "30", "0.03"], "d=0.03 outside [0.005, 0.02]"),   # the launch file's own limit
])
def test_a_demo_grasp_the_arm_would_refuse_is_refused_before_the_cell_is_launched(tmp_path, capsys, grasp, expect):
    """Such a grasp launched the cell, observed, and failed minutes later at the arm's refusal."""
    from sculptbot.apps.cli import main
    launch = tmp_path / "launch.yaml"
    launch.write_text(f"robot: grasp{os.getpid()}\nrouter: tcp/127.0.0.1:{free_port()}\n"
                      "services: [{name: arm, kind: arm, backend: franky, config: {d_range: [0.005, 0.02]}}]\n")
    assert main(["demo", "--launch", str(launch), "--out", str(tmp_path), "--grasp", *grasp]) == 2
    err = capsys.readouterr().err
    assert err.startswith("sculptbot demo: error: --grasp ") and expect in err, err
    assert not any(tmp_path.glob("*.mcap")) and not (tmp_path / "before_after.png").exists()
