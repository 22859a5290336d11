"""The planner service (kind "planner"): one MPC step (horizon 1, NOTES.md §1) per query.

- "planner/plan" (queryable): PlanRequest (state, target, step, seed, points) -> PlanReply. The active
  planner proposes candidate grasps from a generator seeded by (config seed, request seed, step), never the
  clock; its scorer scores them (the model service's "model/score"; the oracle's is the simulated world's
  "world/score", after the model has shortlisted options["keep"] of them); the best is chosen. stop is set when the best
  predicted CD is no better than the model's own rendition of the current state (ScoreReply.reconstructed_cd;
  the raw state's CD when the model does not give it) by more than `min_improvement` ("no_improvement"), or
  when step >= max_grasps ("max_grasps", nothing scored).
- "planner/use" (input): PlannerChoice swaps the planner (and its options) from the next request on. An
  unknown planner or bad options are logged and the old planner kept. The active planner is in every
  reply and in the heartbeat's details.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sculptbot.bus import QueryError
from sculptbot.schemas import PlannerChoice, PlanReply, PlanRequest, ScoreReply, ScoreRequest
from sculptbot.service import Endpoint, Input, Refused, Service
from services.planner.planners import Planner, load_planner
from services.planner.samplers import clip_actions


class PlannerService(Service):
    kind = "planner"

    @dataclass
    class Config:
        planner: str = "geometric"
        samples: int | None = None        # None: the planner's own default (35 geometric, 2500 random)
        options: dict | None = None       # further options of the planner (e.g. {"clusters": 45})
        seed: int = 0
        max_grasps: int = 16
        min_improvement: float = 0.0      # stop unless best CD < current CD - this (their code: 0.001)
        score_timeout_s: float = 300.0    # 2500 model candidates, or the oracle's simulated ones, on a shared CPU

    def __init__(self, config=None, name=None):
        super().__init__(config, name)
        self.inputs = {"use": Input("planner/use", PlannerChoice)}
        self.queryables = {"plan": Endpoint("planner/plan", PlanRequest, PlanReply)}
        # Fail at construction on a bad config: a service that cannot plan should not start.
        self.planner, self.options = self._choose(self.config.planner,
                                                  {**(self.config.options or {}), "samples": self.config.samples})
        self.plans = 0
        self.rejected = ""

    @staticmethod
    def _choose(name: str, options: dict | None) -> tuple[Planner, dict]:
        planner = load_planner(name)
        return planner, planner.resolve_options(options)

    def health(self):
        details = {"planner": self.planner.name, "options": self.options, "plans": self.plans}
        if self.rejected:
            details["rejected"] = self.rejected
        return "running", details

    def on_message(self, ctx, name, msg: PlannerChoice) -> None:
        try:
            self.planner, self.options = self._choose(msg.planner, msg.options)
        except (KeyError, ValueError, TypeError, ImportError, AttributeError) as exc:
            self.rejected = f"planner/use {msg.planner!r} refused, kept {self.planner.name!r}: {exc}"
            self.log.error(self.rejected)
            return
        self.rejected = ""
        self.log.info("planner is now %r with %s", self.planner.name, self.options)

    def on_query(self, ctx, name, req: PlanRequest) -> PlanReply:
        if name != "plan":
            raise Refused(f"planner has no queryable {name!r}")
        state, target = _cloud(req.state, "state"), _cloud(req.target, "target")
        if req.step < 0:
            raise Refused(f"step must be >= 0, got {req.step}")
        common = dict(planner=self.planner.name, options=self.options, step=req.step)
        if req.step >= self.config.max_grasps:
            nan = float("nan")
            return PlanReply(action=np.full(5, nan), predicted_cd=nan, current_cd=nan, stop=True,
                             reason="max_grasps", candidates=0, **common)
        rng = np.random.default_rng([self.config.seed, req.seed, req.step])
        actions = self._propose(state, target, rng)
        proposed = len(actions)
        prefilter, keep = getattr(self.planner, "prefilter", None), int(self.options.get("keep", 0) or 0)
        if prefilter and 0 < keep < len(actions):  # a cheap scorer shortlists for an expensive one
            ranked = self._score(ctx, prefilter, state, target, actions, req.points)
            actions = actions[np.argsort(ranked.cd, kind="stable")[:keep]]
        score = self._score(ctx, getattr(self.planner, "scorer", "model/score"), state, target, actions, req.points)
        best = int(score.best)
        # Compare like with like: the model's rendition of the current state carries the same decoder error
        # as every prediction (the raw state's CD is lower by about that error, so no prediction would beat
        # it). A model without that figure is compared with the raw state, as in the paper.
        baseline = score.reconstructed_cd if np.isfinite(score.reconstructed_cd) else score.current_cd
        improves = score.best_cd < baseline - self.config.min_improvement
        self.plans += 1
        return PlanReply(action=actions[best], predicted_cd=float(score.best_cd), current_cd=float(score.current_cd),
                         baseline_cd=float(baseline), stop=not improves,
                         reason="" if improves else "no_improvement", candidates=proposed,
                         variant=score.variant, frame=score.frame, **common)

    def _score(self, ctx, scorer: str, state, target, actions, points) -> ScoreReply:
        try:
            return ctx.query(scorer, ScoreRequest(state=state, target=target, actions=actions, points=points),
                             ScoreReply, self.config.score_timeout_s)
        except QueryError as exc:
            raise Refused(f"{scorer} failed: {exc}", kind="failed") from exc

    def _propose(self, state, target, rng) -> np.ndarray:
        actions = np.asarray(self.planner.propose(state, target, rng, dict(self.options)), np.float64)
        if actions.ndim != 2 or actions.shape[1] != 5 or len(actions) == 0 or not np.isfinite(actions).all():
            raise Refused(f"planner {self.planner.name!r} proposed no valid (B, 5) finite actions "
                          f"(got shape {actions.shape})", kind="failed")
        return clip_actions(actions)  # a third-party planner may stray out of range: the model would refuse


def _cloud(points, what: str) -> np.ndarray:
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] != 3:
        raise Refused(f"{what} must be (N, 3), got {p.shape}")
    if len(p) < 64:
        raise Refused(f"{what} has {len(p)} points; needs at least 64")
    if not np.isfinite(p).all():
        raise Refused(f"{what} contains NaN or inf")
    return np.asarray(p, np.float32)
