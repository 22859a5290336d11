"""Jobs spread over several in-process simulated cells (sculptbot/apps/local_cell.py), one per worker process.

    for job, result in run_jobs(jobs, "sculptbot.apps.commands.collect_demo:demo_job", workers=2, cell_kwargs={...}):
        ...   # results arrive as jobs finish, in any order; a failed job gives {"error": "..."}

Each worker process builds one LocalCell (its own world: its own clay simulation, cameras, fusion, model
and planner) and runs jobs on it one after another; `job_fn` ("module:function") is called as
fn(cell, job) -> dict. With workers=1 the jobs run in this process (no spawn; easier to debug). The clay's
Taichi threads are split between the workers (2 cores, 2 workers: one thread each).
"""
from __future__ import annotations

import multiprocessing as mp
import os
import queue
import threading
import time

from sculptbot.apps.cell_jobs import resolve_job, run_job




def _worker(job_fn: str, cell_kwargs: dict, jobs, results) -> None:
    """A worker process: one cell, jobs until a None arrives. (Not a multiprocessing.Pool: pool workers are
    daemonic and may not start children, and the world's clay runs in a child process.)"""
    from sculptbot.apps.local_cell import LocalCell
    _exit_with_parent()
    fn = resolve_job(job_fn)
    cell = LocalCell(**cell_kwargs)
    try:
        while (job := jobs.get()) is not None:
            job, result = run_job(fn, cell, job)
            results.put((job, result))
            if "error" in result:  # the cell may be broken (a dead clay worker): the next job gets a new one
                cell.close()
                cell = LocalCell(**cell_kwargs)
    finally:
        cell.close()


def _exit_with_parent() -> None:
    """A worker whose parent is gone (killed, Ctrl-C) would wait for jobs forever: end it. (Its clay
    worker ends by itself when its pipe closes.)"""
    parent = os.getppid()

    def watch():
        while os.getppid() == parent:
            time.sleep(2.0)
        os._exit(1)
    threading.Thread(target=watch, daemon=True, name="parent-watch").start()




def run_jobs(jobs: list[dict], job_fn: str, workers: int = 1, cell_kwargs: dict | None = None,
             ray: str | None = None):
    """Yield (job, result) as each job finishes. ray: a Ray address ("local", "auto", "ray://..."): the jobs
    run on Ray actors instead (sculptbot/apps/ray_pool.py; workers = actors, 0 for one per cluster CPU)."""
    kwargs = dict(cell_kwargs or {})
    if not jobs:
        return
    if ray is not None:
        from sculptbot.apps.ray_pool import run_jobs_on_ray
        yield from run_jobs_on_ray(jobs, job_fn, ray, workers, kwargs)
        return
    if workers <= 1:
        from sculptbot.apps.local_cell import LocalCell
        fn = resolve_job(job_fn)
        with LocalCell(**kwargs) as cell:
            for job in jobs:
                yield run_job(fn, cell, job)
        return
    kwargs.setdefault("threads", max(1, (os.cpu_count() or 2) // workers))
    ctx = mp.get_context("spawn")  # Taichi and torch start cleanly in a fresh interpreter
    jobs_q, results_q = ctx.Queue(), ctx.Queue()
    for job in jobs:
        jobs_q.put(job)
    procs = [ctx.Process(target=_worker, args=(job_fn, kwargs, jobs_q, results_q), name=f"cell-{i}")
             for i in range(min(workers, len(jobs)))]
    for p in procs:
        jobs_q.put(None)
        p.start()
    finished = False
    try:
        for _ in range(len(jobs)):
            while True:
                try:
                    yield results_q.get(timeout=5.0)
                    break
                except queue.Empty:
                    if not any(p.is_alive() for p in procs):
                        raise RuntimeError("every cell worker has exited with jobs left") from None
        finished = True
    finally:
        # Stopped early (Ctrl-C, SIGTERM, a failure): the workers are stopped now. Waited for in turn, they
        # went on taking queued jobs whose results no one would save, 10 s each, past a process manager's
        # grace period. A finished run's workers have their None and exit by themselves.
        if not finished:
            for p in procs:
                if p.is_alive():
                    p.terminate()
        for p in procs:
            p.join((10 if finished else 5) if p.is_alive() else 0)
            if p.is_alive():
                p.kill()
