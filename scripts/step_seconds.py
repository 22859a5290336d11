"""Seconds of one planning step per planner, on one model: the planner and model services in harnesses, as
benchmarks/bench_model.py times `cem` and `cem-rim`, the planners alternated round by round so that a change
of the machine's load falls on all of them.

    python -m scripts.step_seconds --weights dynamics_rim_w128.pt --threads 2 cem-rim cem-rim-ahead

State: data/random.npz's first state (the fused start cylinder); target: the library's line (make demo's).
Prints each planner's median and range over the rounds and the candidates it scored.
"""
from __future__ import annotations

import argparse
import time

import numpy as np


def main(argv: list[str] | None = None) -> None:
    from sculptbot.interfaces import PlanRequest
    from sculptbot.runtime.service import Harness
    from services.model import dataset as ds
    from services.model.service import ModelService
    from services.planner.service import PlannerService
    from services.planner.targets import load_target

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("planners", nargs="+")
    p.add_argument("--weights", default="dynamics_rim_w128.pt")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--rounds", type=int, default=3)
    args = p.parse_args(argv)
    model = Harness(ModelService(ModelService.Config(weights=args.weights, threads=args.threads)))
    responders = {"model/score": lambda r: model.query("score", r), "model/predict": lambda r: model.query("predict", r)}
    req = PlanRequest(state=ds.load("data/random.npz").states[0].astype(np.float32),
                      target=load_target("line").astype(np.float32))
    services = {name: Harness(PlannerService(PlannerService.Config(planner=name)), responders) for name in args.planners}
    scored = {name: int(s.query("plan", req).candidates) for name, s in services.items()}   # warm-up
    seconds: dict[str, list[float]] = {name: [] for name in args.planners}
    for _ in range(args.rounds):
        for name, service in services.items():
            t0 = time.perf_counter()
            service.query("plan", req)
            seconds[name].append(time.perf_counter() - t0)
    for name, s in seconds.items():
        print(f"{name}: {np.median(s):.2f} s (range {min(s):.2f}-{max(s):.2f} s over {args.rounds} rounds), "
              f"{scored[name]} candidates scored; weights {args.weights}, threads {args.threads}")
    model.service.stop(None)


if __name__ == "__main__":
    main()
