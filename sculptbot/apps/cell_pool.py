"""Jobs spread over several in-process simulated cells (sculptbot/apps/local_cell.py), one per worker process.

    for job, result in run_jobs(jobs, "sculptbot.apps.commands.collect_demo:demo_job", workers=2, cell_kwargs={...}):
        ...   # results arrive as jobs finish, in any order; a failed job gives {"error": "..."}

Each worker process builds one LocalCell (its own world: its own clay simulation, cameras, fusion, model
and planner) and runs jobs on it one after another; `job_fn` ("module:function") is called as
fn(cell, job) -> dict. With workers=1 the jobs run in this process (no spawn; easier to debug). The clay's
Taichi threads are split between the workers (2 cores, 2 workers: one thread each).

A worker that dies (killed, out of memory) is replaced and the job it was running runs again on the new one;
a job that two workers died running gives {"error": ...} naming the last. A cell that cannot be built (bad
cell_kwargs) ends the pool with a RuntimeError naming the worker and why.
"""
from __future__ import annotations

import collections
import multiprocessing as mp
import multiprocessing.connection
import os
import signal
import threading
import time

from sculptbot.apps.cell_jobs import LOCAL_CELL, TRIES, describe_job, notice as _notice, resolve_job, run_job


def _worker(job_fn: str, cell_kwargs: dict, conn, cell_class: str = LOCAL_CELL) -> None:
    """A worker process: one cell, then the jobs the parent sends on `conn` until a None. Messages back:
    ("ready", None), ("done", (job, result)) per job, or ("failed", why) if the cell cannot be built. (Not a
    multiprocessing.Pool: pool workers are daemonic and may not start children, and the world's clay runs in
    a child process.)"""
    # Ctrl-C in a terminal reaches the whole process group: the parent stops the workers itself. Ignored
    # here, and so in the clay child (spawned with SIGINT ignored, Python leaves it so), it prints no
    # KeyboardInterrupt traceback per process.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _exit_with_parent()
    try:
        fn, make_cell = resolve_job(job_fn), resolve_job(cell_class)
        cell = make_cell(**cell_kwargs)
    except Exception as exc:
        conn.send(("failed", f"{type(exc).__name__}: {exc}"))
        return
    try:
        conn.send(("ready", None))
        while (job := conn.recv()) is not None:
            job, result = run_job(fn, cell, job)
            conn.send(("done", (job, result)))
            if "error" in result:  # the cell may be broken (a dead clay worker): the next job gets a new one
                cell.close()
                cell = make_cell(**cell_kwargs)
    except (EOFError, BrokenPipeError):   # the parent is gone or stopped the pool
        pass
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


class _Worker:
    """A worker process, this end of its pipe, and the index of the job it runs (None: none)."""

    def __init__(self, ctx, name: str, job_fn: str, cell_kwargs: dict, cell_class: str):
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker, args=(job_fn, cell_kwargs, child, cell_class), name=name)
        self.proc.start()
        child.close()   # only the worker holds its end: its death reads as end of file here
        self.name, self.job, self.ready, self.stopping = name, None, False, False

    def send(self, message) -> None:
        try:
            self.conn.send(message)
        except (BrokenPipeError, ConnectionResetError):   # it died: its sentinel says so next
            pass

    def death(self) -> str:
        self.proc.join(5)
        code = self.proc.exitcode
        how = (f"was killed by {signal.Signals(-code).name}" if code is not None and code < 0
               else f"exited with code {code}")
        return f"cell worker {self.name} (pid {self.proc.pid}) {how}"


def _pool(jobs: list[dict], job_fn: str, workers: int, kwargs: dict, cell_class: str = LOCAL_CELL):
    ctx = mp.get_context("spawn")  # Taichi and torch start cleanly in a fresh interpreter
    todo, tries, left = collections.deque(range(len(jobs))), collections.Counter(), len(jobs)
    started = 0

    def start() -> _Worker:
        nonlocal started
        started += 1
        return _Worker(ctx, f"cell-{started - 1}", job_fn, kwargs, cell_class)

    def give(w: _Worker) -> None:   # the next job, or None: the worker exits
        w.job = todo.popleft() if todo else None
        w.stopping = w.job is None
        w.send(None if w.job is None else jobs[w.job])

    pool = [start() for _ in range(min(workers, len(jobs)))]
    finished = False
    try:
        while left:
            if not pool:
                raise RuntimeError("every cell worker has exited with jobs left")
            ready = mp.connection.wait([w.conn for w in pool] + [w.proc.sentinel for w in pool])
            for w in list(pool):
                if w.conn in ready:
                    try:
                        kind, value = w.conn.recv()
                    except (EOFError, ConnectionResetError):
                        kind, value = "died", None
                elif w.proc.sentinel in ready:
                    kind, value = "died", None
                else:
                    continue
                if kind == "failed":
                    raise RuntimeError(f"cell worker {w.name} could not build its cell: {value}")
                if kind == "ready":
                    w.ready = True
                    give(w)
                elif kind == "done":
                    left -= 1
                    yield value
                    give(w)
                elif kind == "died":
                    pool.remove(w)
                    if w.stopping:   # given its None: a normal exit
                        continue
                    dead = w.death()
                    if w.job is not None:
                        tries[w.job] += 1
                        what = describe_job(jobs[w.job])
                        if tries[w.job] < TRIES:
                            todo.appendleft(w.job)
                            _notice(f"{dead} running {what}: it runs again on a new worker")
                        else:
                            left -= 1
                            yield jobs[w.job], {"error": f"{dead} running it, the second worker to die on it"}
                    else:
                        _notice(f"{dead} before its cell was ready")
                    if todo and w.ready:   # a worker that died starting is not replaced: it may die again
                        pool.append(start())
        finished = True
    finally:
        # Stopped early (Ctrl-C, SIGTERM, a failure): the workers are stopped now. Waited for in turn, they
        # went on taking queued jobs whose results no one would save, 10 s each, past a process manager's
        # grace period. A finished run's workers have their None and exit by themselves.
        for w in pool:
            if finished and not w.stopping:
                w.send(None)
            elif not finished and w.proc.is_alive():
                w.proc.terminate()
        for w in pool:
            w.proc.join(10 if finished else 5)
            if w.proc.is_alive():
                w.proc.kill()
            w.conn.close()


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
    yield from _pool(jobs, job_fn, workers, kwargs)
