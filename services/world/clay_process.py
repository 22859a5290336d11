"""The clay simulation in a worker process.

A grasp is a few seconds of Taichi kernels, and Taichi holds the GIL while a kernel runs. In the world
process that starves the simulated robot's 1 kHz libfranka state stream (the franky client then times out
with "UDP receive: Timeout" in the middle of the close). So the world keeps the clay in a child process
and waits on a pipe, which releases the GIL: the robot thread keeps stepping while the clay is squeezed.

ClayProcess offers the subset of ClaySim's API the world uses; calls are synchronous and in order.
"""
from __future__ import annotations

import multiprocessing as mp
import threading


def _serve(conn, fidelity: str, threads: int | None) -> None:
    from services.world.clay import ClaySim
    sim = ClaySim(fidelity, threads=threads)
    # Taichi compiles a kernel on its first call (15-18 s cold): do that now, on a throwaway copy, rather
    # than in the first grasp, where the held gripper would wait for it.
    sim.fork().grasp([0.6, 0.0, 0.2, 0.0, 0.03])
    conn.send(("ok", {"n": sim.n, "spacing": sim.cfg.spacing}))
    while True:
        try:
            method, args = conn.recv()
        except (EOFError, ConnectionResetError):   # its owner is gone (ended, or killed: a reset)
            return
        if method == "close":
            conn.send(("ok", None))
            return
        try:
            reply = ("ok", getattr(sim, method)(*args))
        except Exception as exc:  # sent back and raised in the world, which reports it
            reply = ("error", f"{type(exc).__name__}: {exc}")
        try:
            conn.send(reply)
        except (BrokenPipeError, ConnectionResetError):   # the world that asked is gone (stopped, killed)
            return


class ClayProcess:
    def __init__(self, fidelity: str = "default", threads: int | None = None, start_timeout_s: float = 300.0):
        ctx = mp.get_context("spawn")  # a fresh interpreter: Taichi initialises on the worker's main thread
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child, fidelity, threads), daemon=True,
                                 name=f"clay-{fidelity}")
        self._proc.start()
        child.close()
        self._lock = threading.Lock()
        if not self._conn.poll(start_timeout_s):
            self._proc.kill()
            raise RuntimeError(f"the clay worker did not start within {start_timeout_s} s")
        info = self._result(self._conn.recv())
        self.n, self.spacing, self.fidelity = info["n"], info["spacing"], fidelity

    @staticmethod
    def _result(reply):
        status, value = reply
        if status != "ok":
            raise RuntimeError(f"clay simulation: {value}")
        return value

    def _call(self, method: str, *args):
        with self._lock:
            if not self._proc.is_alive():
                raise RuntimeError(f"the clay worker has exited (code {self._proc.exitcode})")
            self._conn.send((method, args))
            try:
                return self._result(self._conn.recv())
            except EOFError:
                raise RuntimeError(f"the clay worker died (code {self._proc.exitcode})") from None

    def reset(self) -> None:
        self._call("reset")

    def grasp(self, action) -> dict:
        return self._call("grasp", [float(a) for a in action])

    def try_actions(self, actions, n: int = 2048, seed: int = 0, prefix=None):
        prefix = None if prefix is None else [[float(v) for v in a] for a in prefix]
        return self._call("try_actions", [[float(v) for v in a] for a in actions], n, seed, prefix)

    def particles(self):
        return self._call("particles")

    def surface_points(self, n: int, seed: int = 0):
        return self._call("surface_points", n, seed)

    def get_state(self) -> dict:
        return self._call("get_state")

    def set_state(self, state: dict) -> None:
        self._call("set_state", state)

    def close(self) -> None:
        try:
            self._call("close")
        except Exception:
            pass
        self._proc.join(5)
        if self._proc.is_alive():
            self._proc.kill()
