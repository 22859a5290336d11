"""The cell pools under faults (sculptbot/apps/cell_pool.py, sculptbot/apps/ray_pool.py): a worker killed under
a job is replaced and the job runs again (a job that kills two gives {"error"} alone), a cell that cannot be
built ends the pool in one line naming the worker, Ctrl-C to the process group prints one line and leaves no
worker, and on Ray more --workers than CPUs no longer waits for ever. The pools' own behaviour is under
test, not the simulation: the workers build a light cell (cell_class), so each test takes seconds."""
from __future__ import annotations

import multiprocessing as mp
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from sculptbot.apps import cell_pool
from tests.conftest import ROOT, wait_until

HERE = __name__   # "module:name" of the cells and jobs below, as the workers import them


class LightCell:
    """Stands in for sculptbot/apps/local_cell.py's LocalCell: builds at once, holds nothing."""

    def __init__(self, **kwargs):
        self.kwargs = kwargs

    def close(self) -> None:
        pass


class UnbuildableCell:
    def __init__(self, **kwargs):
        raise ValueError("fidelity must be one of ['default', 'fast'], got 'bogus'")


def hold_job(cell, job: dict) -> dict:
    """Says it started (a file `started-TRAJECTORY-PID`), then holds until the test's `go` file exists."""
    folder = job["folder"]
    open(os.path.join(folder, f"started-{job['trajectory']}-{os.getpid()}"), "w").close()
    deadline = time.monotonic() + 60
    while not os.path.exists(os.path.join(folder, "go")) and time.monotonic() < deadline:
        time.sleep(0.02)
    return {"pid": os.getpid()}


def quick_job(cell, job: dict) -> dict:
    return {"pid": os.getpid()}


def kill_on_one_job(cell, job: dict) -> dict:
    """Trajectory 1 kills the process running it, every time (as a crash in the simulation would)."""
    if job["trajectory"] == 1:
        os.kill(os.getpid(), signal.SIGKILL)
    return {"pid": os.getpid()}


def raise_on_one_job(cell, job: dict) -> dict:
    if job["trajectory"] == 1:
        raise ValueError("no such target 'zz'")
    return {"pid": os.getpid(), "cell": id(cell)}


def _started(folder) -> list[tuple[int, int]]:
    """(trajectory, pid) of every hold_job that has started."""
    return sorted((int(t), int(pid)) for _, t, pid in
                  (n.split("-") for n in os.listdir(folder) if n.startswith("started-")))


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _kill_first_then_go(folder, killed: list) -> threading.Thread:
    """In the background: once two jobs hold, SIGKILL the worker of trajectory 0, wait for trajectory 0 to
    start again elsewhere, then let every job finish (in any case, so that the pool ends)."""
    def run():
        try:
            holding = wait_until(lambda: len(_started(folder)) >= 2 and _started(folder), 60, "two jobs holding")
            victim = dict(holding)[0]
            os.kill(victim, signal.SIGKILL)
            killed.append(victim)
            wait_until(lambda: any(t == 0 and pid != victim for t, pid in _started(folder)), 60,
                       "trajectory 0 started again on another worker")
        finally:
            open(os.path.join(folder, "go"), "w").close()
    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def test_a_killed_worker_is_replaced_and_its_job_runs_again(tmp_path, capsys):
    jobs = [{"trajectory": t, "folder": str(tmp_path)} for t in range(3)]
    killed: list[int] = []
    thread = _kill_first_then_go(tmp_path, killed)
    results = {job["trajectory"]: result
               for job, result in cell_pool._pool(jobs, f"{HERE}:hold_job", 2, {}, cell_class=f"{HERE}:LightCell")}
    thread.join(10)
    assert killed and sorted(results) == [0, 1, 2] and not any("error" in r for r in results.values())
    assert results[0]["pid"] != killed[0]                  # redone, on the new worker
    err = capsys.readouterr().err
    assert f"(pid {killed[0]}) was killed by SIGKILL running trajectory 0: it runs again on a new worker" in err
    assert mp.active_children() == [] and not _alive(killed[0])


def test_a_job_that_kills_every_worker_it_runs_on_fails_alone(capsys):
    jobs = [{"trajectory": t} for t in range(3)]
    results = {job["trajectory"]: result for job, result in
               cell_pool._pool(jobs, f"{HERE}:kill_on_one_job", 2, {}, cell_class=f"{HERE}:LightCell")}
    assert sorted(results) == [0, 1, 2] and "error" not in results[0] and "error" not in results[2]
    assert "was killed by SIGKILL running it, the second worker to die on it" in results[1]["error"]
    assert capsys.readouterr().err.count("running trajectory 1: it runs again") == 1
    assert mp.active_children() == []


def test_a_job_that_raises_fails_alone_and_its_worker_goes_on_with_a_new_cell():
    jobs = [{"trajectory": t} for t in range(4)]
    results = {job["trajectory"]: result for job, result in
               cell_pool._pool(jobs, f"{HERE}:raise_on_one_job", 2, {}, cell_class=f"{HERE}:LightCell")}
    assert sorted(results) == [0, 1, 2, 3] and results[1]["error"] == "ValueError: no such target 'zz'"
    assert all("error" not in results[t] for t in (0, 2, 3)) and mp.active_children() == []


def test_a_cell_that_cannot_be_built_ends_the_pool_naming_the_worker():
    jobs = [{"trajectory": t} for t in range(3)]
    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match=r"^cell worker cell-\d could not build its cell: ValueError: fidelity "
                                           r"must be one of \['default', 'fast'\], got 'bogus'$"):
        list(cell_pool._pool(jobs, f"{HERE}:hold_job", 2, {}, cell_class=f"{HERE}:UnbuildableCell"))
    assert time.monotonic() - t0 < 30   # at once, not after a poll's timeout
    assert mp.active_children() == []


def test_ctrl_c_to_the_process_group_prints_one_line_and_leaves_no_worker(tmp_path):
    """A terminal's Ctrl-C reaches the pool's parent and every worker: the workers ignore it (so do their
    children, the clay's), the parent stops them."""
    # SIGINT's handler set here: a child of a shell's background job starts with SIGINT ignored, and Python
    # then installs none (the CLI installs its own: sculptbot/apps/cli.py).
    script = (f"import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler)\n"
              f"from sculptbot.apps import cell_pool\n"
              f"jobs = [{{'trajectory': t, 'folder': {str(tmp_path)!r}}} for t in range(4)]\n"
              f"try:\n"
              f"    list(cell_pool._pool(jobs, '{HERE}:hold_job', 2, {{}}, cell_class='{HERE}:LightCell'))\n"
              f"except KeyboardInterrupt:\n"
              f"    print('interrupted', file=sys.stderr); sys.exit(130)\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([ROOT, os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, env=env, start_new_session=True,
                            stderr=subprocess.PIPE, text=True)
    try:
        holding = wait_until(lambda: len(_started(tmp_path)) >= 2 and _started(tmp_path), 60, "two jobs holding")
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130 and err == "interrupted\n", err   # no KeyboardInterrupt traceback per worker
    wait_until(lambda: not any(_alive(pid) for _, pid in holding), 15, "the workers gone")


# ---------------------------------------------------------------------------------------------------- Ray

@pytest.fixture(scope="module")
def ray_here():
    """Ray started by ray_session (on this machine's CPUs) under a SIGTERM handler of the caller's, as
    sculptbot/apps/cli.py installs one; kept for the module's tests."""
    pytest.importorskip("ray", reason="Ray is the optional [cluster] extra (make test installs it)")
    from sculptbot.apps import ray_pool

    def on_sigterm(signum, frame):
        raise KeyboardInterrupt
    previous = signal.signal(signal.SIGTERM, on_sigterm)
    try:
        with ray_pool.ray_session("local") as ray:
            yield ray, signal.getsignal(signal.SIGTERM) is on_sigterm
    finally:
        signal.signal(signal.SIGTERM, previous)


def test_ray_leaves_the_caller_s_sigterm_handler(ray_here):
    assert ray_here[1]   # Ray's own would end a run with its C stack dump and exit 1, not the command's line


def test_more_ray_actors_than_cpus_run_every_job(ray_here, capsys):
    from sculptbot.apps.ray_pool import run_jobs_on_ray
    ray = ray_here[0]
    cpus = int(ray.cluster_resources()["CPU"])
    jobs = [{"trajectory": t} for t in range(cpus + 1)]
    results = [job["trajectory"] for job, result in
               run_jobs_on_ray(jobs, f"{HERE}:quick_job", "local", cpus + 1, {},
                               cell_class=f"{HERE}:LightCell")]
    assert sorted(results) == list(range(cpus + 1))
    assert f"--workers {cpus + 1}: the Ray cluster has {cpus} CPUs, so {cpus} actors run the jobs" in \
        capsys.readouterr().err


def test_a_killed_ray_actor_s_job_runs_again(ray_here, tmp_path, capsys):
    from sculptbot.apps.ray_pool import run_jobs_on_ray
    jobs = [{"trajectory": t, "folder": str(tmp_path)} for t in range(3)]
    killed: list[int] = []
    thread = _kill_first_then_go(tmp_path, killed)
    results = {job["trajectory"]: result for job, result in
               run_jobs_on_ray(jobs, f"{HERE}:hold_job", "local", 2, {}, cell_class=f"{HERE}:LightCell")}
    thread.join(10)
    assert killed and sorted(results) == [0, 1, 2] and not any("error" in r for r in results.values())
    assert results[0]["pid"] != killed[0]
    assert f"the Ray actor running trajectory 0 died (pid {killed[0]}" in capsys.readouterr().err


def test_a_cell_that_cannot_be_built_on_ray_ends_the_run_in_one_line(ray_here):
    from sculptbot.apps.ray_pool import run_jobs_on_ray
    with pytest.raises(RuntimeError, match=r"^a Ray actor could not build its cell: ValueError: fidelity must be "
                                           r"one of \['default', 'fast'\], got 'bogus'$"):
        list(run_jobs_on_ray([{"trajectory": 0}], f"{HERE}:hold_job", "local", 1, {},
                             cell_class=f"{HERE}:UnbuildableCell"))


def test_ray_not_installed_is_a_usage_error_before_anything_is_written(tmp_path):
    """`--ray` where Ray is not importable: exit 2 at the command line, no output folder or lock made."""
    hide = tmp_path / "site"
    hide.mkdir()
    (hide / "sitecustomize.py").write_text("import sys\nsys.modules['ray'] = None   # as if not installed\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(hide), ROOT, os.environ.get("PYTHONPATH", "")]))
    out = tmp_path / "runs" / "random.npz"
    for args in (["collect", "random", "--in-process", "--ray", "--trajectories", "1", "--out", str(out)],
                 ["eval", "sculpt", "--ray", "auto", "--report", str(tmp_path / "report")]):
        done = subprocess.run([sys.executable, "-m", "sculptbot", *args], cwd=ROOT, env=env, capture_output=True,
                              text=True, timeout=120)
        assert done.returncode == 2 and "--ray needs Ray: pip install" in done.stderr, done.stderr
    assert not (tmp_path / "runs").exists() and not (tmp_path / "report").exists()
