"""Planners: what proposes the candidate grasps of one MPC step.

A planner is a class with a `name`, `defaults` (its options and their default values, "samples" among them),
`scorer` (the queryable that scores its candidates: "model/score", the learned model, unless it says
otherwise), optionally `prefilter` (a cheaper scorer that shortlists the best options["keep"] candidates
first) and `propose(state, target, rng, options) -> (B, 5) actions`. The built-ins are registered in the
entry-point group "sculptbot.planners" (pyproject.toml); another package adds its own planner the same way:

    [project.entry-points."sculptbot.planners"]
    mine = "mypkg.planning:MyPlanner"

`load_planner(name)` finds it by name; `resolve_options` checks a caller's options against the defaults.
"""
from __future__ import annotations

from importlib.metadata import entry_points

import numpy as np

from services.planner import samplers

GROUP = "sculptbot.planners"


class Planner:
    name = "planner"
    defaults: dict = {"samples": 1}
    scorer = "model/score"  # ScoreRequest -> ScoreReply

    def propose(self, state: np.ndarray, target: np.ndarray, rng: np.random.Generator, options: dict) -> np.ndarray:
        raise TypeError(f"{type(self).__name__} does not implement propose()")

    def resolve_options(self, options: dict | None) -> dict:
        """defaults updated with options (None values keep the default); unknown keys are an error."""
        options = {k: v for k, v in (options or {}).items() if v is not None}
        unknown = set(options) - set(self.defaults)
        if unknown:
            raise ValueError(f"planner {self.name!r}: unknown options {sorted(unknown)} "
                             f"(known: {sorted(self.defaults)})")
        merged = {**self.defaults, **options}
        if int(merged["samples"]) < 1:
            raise ValueError(f"planner {self.name!r}: samples must be >= 1, got {merged['samples']}")
        return merged


class GeometricPlanner(Planner):
    """The paper's geometric sampler (Algorithm 1), 35 candidates per step."""
    name = "geometric"
    defaults = {"samples": 35, "clusters": 45, "ee_width": samplers.FINGER_WIDTH}

    def propose(self, state, target, rng, options):
        return samplers.geometric(state, target, rng, int(options["samples"]), int(options["clusters"]),
                                  float(options["ee_width"]))


class GeometricCodePlanner(Planner):
    """The authors' deployed geometric sampler (rz converted to degrees once), 35 candidates per step."""
    name = "geometric-code"
    defaults = {"samples": 35, "clusters": 45}

    def propose(self, state, target, rng, options):
        return samplers.geometric_code(state, target, rng, int(options["samples"]), int(options["clusters"]))


class RandomPlanner(Planner):
    """Random shooting: 2500 uniform candidates per step."""
    name = "random"
    defaults = {"samples": 2500}

    def propose(self, state, target, rng, options):
        return samplers.random_shooting(rng, int(options["samples"]))


class OraclePlanner(Planner):
    """The simulated world as the model (the stand-in for the paper's human teleoperation). Its candidates
    are Algorithm 1's (`geometric`, 35) and random shooting's (`samples`, 2500), i.e. both other planners'
    sets; the learned model ranks them and the best `keep` (5) are simulated by the world, each on a copy
    of the true clay state ("world/score"), which picks the grasp and decides the stop. A simulated
    candidate costs one grasp of MPM (2.3 s at the default fidelity), which is why the model shortlists.
    keep = 0: no model, every candidate is simulated (keep samples + geometric small). Simulation only."""
    name = "oracle"
    defaults = {"samples": 2500, "geometric": 35, "keep": 5, "clusters": 45, "ee_width": samplers.FINGER_WIDTH}
    scorer = "world/score"
    prefilter = "model/score"  # ranks the candidates first when options["keep"] > 0

    def propose(self, state, target, rng, options):
        parts = []
        if int(options["geometric"]) > 0:
            parts.append(samplers.geometric(state, target, rng, int(options["geometric"]), int(options["clusters"]),
                                            float(options["ee_width"])))
        parts.append(samplers.random_shooting(rng, int(options["samples"])))
        return np.concatenate(parts)


BUILTINS = {p.name: p for p in (GeometricPlanner, GeometricCodePlanner, RandomPlanner, OraclePlanner)}


def installed_planners() -> dict:
    """name -> entry point (or built-in class when the package's entry points are not installed)."""
    found: dict = dict(BUILTINS)
    found.update({ep.name: ep for ep in entry_points(group=GROUP)})
    return found


def load_planner(name: str) -> Planner:
    found = installed_planners()
    if name not in found:
        raise KeyError(f"unknown planner {name!r}; installed planners: {', '.join(sorted(found))}")
    cls = found[name]
    cls = cls.load() if hasattr(cls, "load") else cls
    planner = cls()
    if not callable(getattr(planner, "propose", None)):
        raise TypeError(f"planner {name!r} ({cls!r}) has no propose() method")
    planner.name = name
    return planner
