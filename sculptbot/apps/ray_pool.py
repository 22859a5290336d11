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

import contextlib


class CellActor:
    """One cell; `run(job)` -> (job, result) as cell_pool's workers give them (a failed job gives
    {"error": ...}, and the next job gets a new cell)."""

    def __init__(self, job_fn: str, cell_kwargs: dict):
        from sculptbot.apps.cell_jobs import resolve_job
        from sculptbot.apps.local_cell import LocalCell
        self.fn, self.kwargs = resolve_job(job_fn), cell_kwargs
        self.cell = LocalCell(**cell_kwargs)

    def run(self, job: dict):
        from sculptbot.apps.cell_jobs import run_job
        from sculptbot.apps.local_cell import LocalCell
        job, result = run_job(self.fn, self.cell, job)
        if "error" in result:
            self.cell.close()
            self.cell = LocalCell(**self.kwargs)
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
        try:
            ray.init(address=None if address == "local" else address, include_dashboard=False,
                     log_to_driver=False, configure_logging=False)
        except (ConnectionError, RuntimeError, ValueError, ModuleNotFoundError) as exc:   # Ray's words, not ours
            raise SystemExit(f"--ray {address}: Ray could not start or reach a cluster there "
                             f"({type(exc).__name__}: {' '.join(str(exc).split())[:200]}); give `auto` (this "
                             "machine's cluster), ray://HOST:10001, or nothing (Ray on this machine)") from None
    try:
        yield ray
    finally:
        if started_here:
            ray.shutdown()


def run_jobs_on_ray(jobs: list[dict], job_fn: str, address: str, actors: int, cell_kwargs: dict):
    """Yield (job, result) as each job finishes, over `actors` Ray actors (one CPU and one cell each)."""
    with ray_session(address) as ray:
        from ray.util import ActorPool
        kwargs = {**cell_kwargs, "threads": 1}
        remote = ray.remote(num_cpus=1, max_restarts=0)(CellActor)
        n = max(1, min(actors or int(ray.cluster_resources().get("CPU", 1)), len(jobs)))
        pool = ActorPool([remote.remote(job_fn, kwargs) for _ in range(n)])
        yield from pool.map_unordered(lambda actor, job: actor.run.remote(job), jobs)
