"""The cell pool on a Ray cluster (`--ray [ADDRESS]` of `collect random --in-process`, `collect demo` and
`eval sculpt`): each Ray actor holds one in-process simulated cell (sculptbot/apps/local_cell.py), as a
worker process of sculptbot/apps/cell_pool.py does, and runs jobs on it one after another.

ADDRESS: "local" (no address given) starts a Ray instance on this machine; "auto" joins the cluster this
machine is part of (`ray start --address HEAD:6379` on each node first); "ray://HEAD:10001" connects as a
client. Every node needs this checkout and its environment installed the same way (`pip install -e
'.[cluster]'`). Results do not depend on where a job ran: a job's data follow from its seeds, each cell is
reset per job, and the output files order what they store (sculptbot/apps/dataset_file.py).
Ray is optional (`pip install '.[cluster]'`; `make test` installs it) and imported only here.
"""
from __future__ import annotations

import collections
import contextlib
import re
import signal
import threading

from sculptbot.apps.cell_jobs import LOCAL_CELL, TRIES, describe_job, notice as _notice


class CellActor:
    """One cell; `run(job)` -> (job, result) as cell_pool's workers give them (a failed job gives
    {"error": ...}, and the next job gets a new cell). The cell is built by the first `run`, so that a cell
    that cannot be built raises there (a RayTaskError with its cause) rather than in Ray's actor start."""

    def __init__(self, job_fn: str, cell_kwargs: dict, cell_class: str):
        self.job_fn, self.kwargs, self.cell_class, self.cell = job_fn, cell_kwargs, cell_class, None

    def run(self, job: dict):
        from sculptbot.apps.cell_jobs import resolve_job, run_job
        if self.cell is None:
            self.fn, self.make_cell = resolve_job(self.job_fn), resolve_job(self.cell_class)
            self.cell = self.make_cell(**self.kwargs)
        job, result = run_job(self.fn, self.cell, job)
        if "error" in result:
            self.cell.close()
            self.cell = self.make_cell(**self.kwargs)
        return job, result


def _ray():
    try:
        import ray
    except ImportError:
        raise SystemExit("--ray needs Ray: pip install -e '.[cluster]' (make test installs it)") from None
    return ray


@contextlib.contextmanager
def ray_session(address: str):
    """Ray, initialised for `address` ("local": start one here) unless the caller already did; shut down
    again only if it was started here."""
    ray = _ray()
    started_here = not ray.is_initialized()
    if started_here:
        on_main = threading.current_thread() is threading.main_thread()
        sigterm = signal.getsignal(signal.SIGTERM) if on_main else None
        try:
            ray.init(address=None if address == "local" else address, include_dashboard=False,
                     log_to_driver=False, configure_logging=False)
            # Ray's own SIGTERM handler (sys.exit(15) under a C stack dump, exit 1) replaced the command's:
            # SIGTERM ends the run with one line again (sculptbot/apps/cli.py; "interrupted", exit 130, when
            # it arrives inside ray.wait, which turns what a handler raises into a KeyboardInterrupt).
            if sigterm is not None:
                signal.signal(signal.SIGTERM, sigterm)
        except (ConnectionError, RuntimeError, ValueError, ModuleNotFoundError) as exc:   # Ray's words, not ours
            raise SystemExit(f"--ray {address}: Ray could not start or reach a cluster there "
                             f"({type(exc).__name__}: {' '.join(str(exc).split())[:200]}); give `auto` (this "
                             "machine's cluster), ray://HOST:10001, or nothing (Ray on this machine)") from None
    try:
        yield ray
    finally:
        if started_here:
            ray.shutdown()


def _death(exc: Exception) -> str:
    """Ray's many lines on a dead actor in a few words: its pid and the reason Ray gives."""
    text = str(exc)
    pid, why = re.search(r"\bpid: (\d+)", text), re.search(r"Worker exit detail: ([^.]*)", text)
    return ", ".join(filter(None, [pid and f"pid {pid[1]}", why and why[1]])) or text.splitlines()[0]


def run_jobs_on_ray(jobs: list[dict], job_fn: str, address: str, actors: int, cell_kwargs: dict,
                    cell_class: str = LOCAL_CELL):
    """Yield (job, result) as each job finishes, over `actors` Ray actors (one CPU and one cell each; no more
    than the cluster's CPUs: an actor holds its CPU while it lives, so one more would never start, and the
    jobs given to it would wait for ever). As in cell_pool, an actor that dies is replaced and its job runs
    again, once; a cell that cannot be built ends the run with a RuntimeError."""
    with ray_session(address) as ray:
        kwargs = {**cell_kwargs, "threads": 1}
        remote = ray.remote(num_cpus=1, max_restarts=0)(CellActor)
        cpus = max(1, int(ray.cluster_resources().get("CPU", 1)))
        if actors > cpus:
            _notice(f"--workers {actors}: the Ray cluster has {cpus} CPUs, so {cpus} actors run the jobs")
        todo, tries, running = collections.deque(range(len(jobs))), collections.Counter(), {}

        def give(actor) -> None:
            i = todo.popleft()
            running[actor.run.remote(jobs[i])] = (actor, i)
        for _ in range(min(actors or cpus, cpus, len(jobs))):
            give(remote.remote(job_fn, kwargs, cell_class))
        while running:
            [ref], _ = ray.wait(list(running), num_returns=1)
            actor, i = running.pop(ref)
            try:
                job, result = ray.get(ref)
            except ray.exceptions.RayTaskError as exc:   # raised by CellActor.run itself: its cell
                raise RuntimeError(f"a Ray actor could not build its cell: {type(exc.cause).__name__}: "
                                   f"{exc.cause}") from None
            except ray.exceptions.RayActorError as exc:   # its process died (killed, out of memory, node lost)
                tries[i] += 1
                actor = None   # a new one takes its place if there are jobs left
                if tries[i] < TRIES:
                    _notice(f"the Ray actor running {describe_job(jobs[i])} died ({_death(exc)}): it runs again "
                            "on a new one")
                    todo.appendleft(i)
                    give(remote.remote(job_fn, kwargs, cell_class))
                    continue
                job, result = jobs[i], {"error": f"the Ray actor running it died ({_death(exc)}), the second "
                                                 "to die on it"}
            yield job, result
            if todo:
                give(actor or remote.remote(job_fn, kwargs, cell_class))
