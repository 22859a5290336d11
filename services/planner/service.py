"""The planner service (kind "planner"): one MPC step (horizon 1, docs/NOTES.md §1) per query.

- "planner/plan" (queryable): PlanRequest (state, target, step, seed, points) -> PlanReply. The active
  planner proposes candidate grasps from a generator seeded by (config seed, request seed, step), never the
  clock; its scorer scores them (the model service's "model/score"; the oracle's is the simulated world's
  "world/score", after the model has shortlisted options["keep"] of them); the best is chosen. stop is set when the best
  predicted CD is no better than the model's own rendition of the current state (ScoreReply.reconstructed_cd;
  the raw state's CD when the model does not give it) by more than `min_improvement` ("no_improvement"), or
  when step >= max_grasps ("max_grasps", nothing scored).
- A planner with a `search` method (cem, horizon: services/planner/planners.py) scores as often as it needs
  through `ModelAccess` ("model/score" from any state, "model/predict" for lookahead), and its own
  min_gain stops the episode when the best predicted gain is below the observation noise.
- A planner that plans the grasp after the chosen one (oracle-ahead) replies it as PlanReply.then; the
  episode sends it back in the next PlanRequest.then, and such a planner (`continues`) weighs it beside its
  own candidates, so the second grasp a first grasp was chosen for is not lost to a fresh draw. On the
  budget's last grasp (step + 1 == max_grasps) every planner is judged by its grasps' own CDs: no
  second grasp follows.
- "planner/use" (input): PlannerChoice swaps the planner (and its options) from the next request on. An
  unknown planner or bad options (a null among them) are logged and the old planner kept. The active planner
  is in every reply and in the heartbeat's details, with the choices last taken and refused (by their
  header's source/seq: taken_id, refused_id, and the last RECENT_CHOICES of each, so that of two sent at
  once each sender finds its own answer).
- "planner/state" (retained output): the active PlannerChoice, at start and after every change. The
  custodian (sculptbot/runtime/custodian.py) keeps it, so a restarted planner carries on with the same choice.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from sculptbot.runtime import config_types
from sculptbot.runtime.bus import QueryError
from sculptbot.interfaces import (PlannerChoice, PlanReply, PlanRequest, PredictReply, PredictRequest, ScoreReply,
                               ScoreRequest)
from sculptbot.runtime.service import Input, Output, Queryable, Refused, Service
from services.planner.planners import Planner, Searched, load_planner
from services.planner.samplers import clip_actions
from sculptbot.interfaces.topics import (MODEL_PREDICT, MODEL_SCORE, PLANNER_PLAN, PLANNER_STATE, PLANNER_USE,
                                         WORLD_SCORE)
from sculptbot.interfaces.cloud import checked_cloud
from sculptbot.interfaces.planner import MAX_STEPS, choice_id_of
from sculptbot.interfaces.model import SCORE_RESOLUTIONS


def _passing_on(exc: QueryError) -> str:
    """The kind of the planner's refusal when a service it needs failed: "unavailable" while that service is
    missing or restarting (the caller may ask again, sculptbot/apps/cell.py does), "failed" otherwise."""
    return "unavailable" if exc.kind in ("timeout", "missing", "unavailable", "busy", "running") else "failed"


# Grasps per model/predict query: the model service's default max_predict_batch (services/model/service.py).
PREDICT_BATCH = 512
RECENT_CHOICES = 8   # planner/use messages taken and refused that the heartbeat names (details taken_ids, refused)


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

        def __post_init__(self):   # where the config is built, so `up --dry-run` refuses a bad planner or option
            given = self.options or {}
            if self.samples is not None and "samples" in given:   # one would win without a word
                raise ValueError(f"samples is given twice: {self.samples} and options.samples {given['samples']}; "
                                 "keep one")
            nulls = sorted(k for k, v in given.items() if v is None)
            if nulls:   # the planner would keep its default without a word
                raise ValueError(f"options {nulls}: null is no value (leave an option out to keep its default)")
            options = {**given, **({"samples": self.samples} if self.samples is not None else {})}
            try:
                load_planner(self.planner).resolve_options(options)
            except KeyError as exc:
                raise ValueError(exc.args[0]) from None
            config_types.at_least(self, 0, "seed", "min_improvement")
            config_types.at_least(self, 1, "max_grasps")
            config_types.at_most(self, MAX_STEPS, "max_grasps")   # what a PlanRequest's step counts to, as the CLI's
            config_types.above(self, 0, "score_timeout_s")
            # The sculpt loop waits 600 s for a plan (sculptbot/apps/cell.py): a longer score would outlast it.
            config_types.at_most(self, 600.0, "score_timeout_s")

    def __init__(self, config=None, name=None):
        super().__init__(config, name)
        self.inputs = {"use": Input(PLANNER_USE, handler=self.use)}
        self.outputs = {"state": Output(PLANNER_STATE)}
        self.queryables = {"plan": Queryable(PLANNER_PLAN, self.plan)}
        # Fail at construction on a bad config: a service that cannot plan should not start.
        options = dict(self.config.options or {})
        if self.config.samples is not None:
            options["samples"] = self.config.samples
        self.planner, self.options = self._choose(self.config.planner, options)
        self.plans = 0
        self.rejected = ""
        # The planner/use message last taken and last refused, as "SOURCE/SEQ" of its header: a client
        # (`sculptbot planner use`, Cell.use_planner) matches its own, not a heartbeat sent before the
        # choice was handled nor an older refusal of the same name.
        self.taken_id = self.refused_id = ""
        # The last few of each, so that a sender whose choice was handled and then followed by another before
        # a heartbeat went out (two `planner use` at once; beats are 1 s apart) still finds its answer.
        self.taken_ids: deque[str] = deque(maxlen=RECENT_CHOICES)
        self.refusals: deque[tuple[str, str]] = deque(maxlen=RECENT_CHOICES)

    @staticmethod
    def _choose(name: str, options: dict | None) -> tuple[Planner, dict]:
        planner = load_planner(name)
        return planner, planner.resolve_options(options)

    def health(self):
        details = {"planner": self.planner.name, "options": self.options, "plans": self.plans}
        if self.rejected:
            details["rejected"] = self.rejected
        for key, value in (("taken_id", self.taken_id), ("refused_id", self.refused_id)):
            if value:
                details[key] = value
        if self.taken_ids:
            details["taken_ids"] = list(self.taken_ids)
        if self.refusals:
            details["refused"] = dict(self.refusals)
        return "running", details

    def restore(self, ctx, output, state: PlannerChoice | None) -> None:
        """The choice the previous instance had (the custodian kept it): a restart does not lose it. None: a
        fresh start, announce the configured one."""
        if state is None:
            self._announce(ctx)
            return
        try:
            self.use(ctx, state, restored=True)
        except Refused:  # the kept choice no longer loads (say a planner was uninstalled): the configured one
            self._announce(ctx)

    def _announce(self, ctx) -> None:
        ctx.publish("state", PlannerChoice(planner=self.planner.name, options=dict(self.options)))

    def use(self, ctx, msg: PlannerChoice, restored: bool = False) -> None:
        """Switch planners (a PlannerChoice on planner/use, or the kept one at a restart)."""
        name = "restored" if restored else "use"
        choice_id = "" if restored else choice_id_of(msg)
        try:
            nulls = sorted(k for k, v in (msg.options or {}).items() if v is None)
            if nulls:   # resolve_options would keep the defaults without a word (the Config refuses them too)
                raise ValueError(f"options {nulls}: null is no value (leave an option out to keep its default)")
            self.planner, self.options = self._choose(msg.planner, msg.options)
        except (KeyError, ValueError, TypeError, OverflowError, ImportError, AttributeError) as exc:
            self.rejected = f"planner/{name} {msg.planner!r} refused, kept {self.planner.name!r}: {exc}"
            self.refused_id = choice_id or self.refused_id
            if choice_id:
                self.refusals.append((choice_id, self.rejected[:300]))   # eight in every heartbeat: bounded
            raise Refused(self.rejected) from None  # counted in the heartbeat; the old choice stays
        self.rejected = ""
        self.taken_id = choice_id or self.taken_id
        if choice_id:
            self.taken_ids.append(choice_id)
        self.log.info("planner is now %r with %s%s", self.planner.name, self.options,
                      " (restored from before the restart)" if restored else "")
        self._announce(ctx)

    def plan(self, ctx, req: PlanRequest) -> PlanReply:
        state, target = _cloud(req.state, "state"), _cloud(req.target, "target")
        if req.step < 0:
            raise Refused(f"step must be >= 0, got {req.step}")
        if req.points not in SCORE_RESOLUTIONS:   # refused here, as bad input, not as the model's failure
            raise Refused(f"points must be one of {list(SCORE_RESOLUTIONS)}, got {req.points}")
        common = dict(planner=self.planner.name, options=self.options, step=req.step)
        if req.step >= self.config.max_grasps:
            nan = float("nan")
            return PlanReply(action=np.full(5, nan), predicted_cd=nan, current_cd=nan, stop=True,
                             reason="max_grasps", candidates=0, **common)
        rng = np.random.default_rng([self.config.seed, req.seed, req.step])
        then = _then(req.then)
        if callable(getattr(self.planner, "search", None)):
            found = self._search(ctx, state, target, rng, req.points, then)
        else:
            found = self._propose_and_score(ctx, state, target, rng, req.points)
        # On the budget's last grasp no second grasp follows: a planner that values grasps by what comes
        # after them is judged by the grasp's own outcome there.
        last = req.step + 1 >= self.config.max_grasps
        if last:
            found.value, found.then = found.cd, None
        best = int(np.argmin(found.value))
        min_gain = max(self.config.min_improvement, self.planner.min_gain(found.baseline_cd, self.options))
        improves = found.value[best] < found.baseline_cd - min_gain
        self.plans += 1
        follow = None if found.then is None else np.asarray(found.then, np.float64)[best]
        return PlanReply(action=found.actions[best], predicted_cd=float(found.cd[best]),
                         current_cd=float(self._last.current_cd), baseline_cd=float(found.baseline_cd),
                         stop=not improves, reason="" if improves else "no_improvement", candidates=found.scored,
                         variant=self._last.variant, frame=self._last.frame,
                         then=follow[None] if follow is not None and np.isfinite(follow).all() else None, **common)

    def _propose_and_score(self, ctx, state, target, rng, points) -> Searched:
        """The paper's step: propose once, (shortlist,) score once."""
        actions = self._propose(state, target, rng)
        proposed = len(actions)
        prefilter, keep = getattr(self.planner, "prefilter", None), int(self.options.get("keep", 0) or 0)
        if prefilter and 0 < keep < len(actions):  # a cheap scorer shortlists for an expensive one
            ranked = self._score(ctx, prefilter, state, target, actions, points)
            actions = actions[np.argsort(ranked.cd, kind="stable")[:keep]]
        score = self._score(ctx, getattr(self.planner, "scorer", "model/score"), state, target, actions, points)
        cd = np.asarray(score.cd, np.float64)
        return Searched(actions=actions, cd=cd, value=cd, baseline_cd=ModelAccess.like_for_like(score), scored=proposed)

    def _search(self, ctx, state, target, rng, points, then=None) -> Searched:
        probes = int(getattr(self.planner, "noop_probes", 0))
        model = ModelAccess(lambda s, a, noop=False, views=None: self._score(ctx, MODEL_SCORE.topic, s, target, a, points,
                                                                             probes if noop else 0, views),
                            lambda s, a: self._predict(ctx, s, a), use_noop=probes > 0,
                            simulate=lambda a, prefix=None, clouds=False: self._score(
                                ctx, WORLD_SCORE.topic, state, target, a, points, prefix=prefix, clouds=clouds))
        if getattr(self.planner, "continues", False):   # it weighs the last plan's next grasp (PlanRequest.then)
            found = self.planner.search(state, target, rng, dict(self.options), model, then=then)
        else:
            found = self.planner.search(state, target, rng, dict(self.options), model)
        acts = np.asarray(found.actions, np.float64)
        if acts.ndim != 2 or acts.shape[1] != 5 or len(acts) == 0 or len(found.value) != len(acts) \
                or len(found.cd) != len(acts):
            raise Refused(f"planner {self.planner.name!r} searched no valid (B, 5) actions with a value each",
                          kind="failed")
        # NaN would be chosen by argmin and sent to the arm (clipping keeps NaN): a third-party search's bug.
        if not np.isfinite(acts).all() or np.isnan(np.asarray(found.value, np.float64)).any() \
                or np.isnan(np.asarray(found.cd, np.float64)).any():
            raise Refused(f"planner {self.planner.name!r} searched NaN or infinite actions, or NaN values",
                          kind="failed")
        # The stop rule and the reply compare with the current state as the first scoring saw it (the world's,
        # where the planner simulated: its figures, not the model's shortlist, decide).
        self._last = model.first_simulated if model.first_simulated is not None else model.first
        if found.then is not None and np.shape(found.then) != acts.shape:
            raise Refused(f"planner {self.planner.name!r} gave `then` of shape {np.shape(found.then)} for "
                          f"{len(acts)} actions", kind="failed")
        return Searched(actions=clip_actions(acts), cd=np.asarray(found.cd, np.float64),
                        value=np.asarray(found.value, np.float64), baseline_cd=float(found.baseline_cd),
                        scored=int(found.scored), then=found.then)

    def _predict(self, ctx, state, actions) -> np.ndarray:
        actions = np.asarray(actions, np.float64)
        clouds = []
        # In parts the model takes: cem-rim's outline band may hold up to `rerank` grasps, and a plan that
        # asked for them at once failed at the model's limit after all its scoring.
        for i in range(0, len(actions), PREDICT_BATCH):
            try:
                reply = ctx.query(MODEL_PREDICT, PredictRequest(state=np.asarray(state, np.float32),
                                                                  actions=actions[i:i + PREDICT_BATCH]),
                                  PredictReply, self.config.score_timeout_s)
            except QueryError as exc:
                raise Refused(f"model/predict failed: {exc}", kind=_passing_on(exc)) from exc
            clouds.append(np.asarray(reply.clouds, np.float32))
        return np.concatenate(clouds) if clouds else np.zeros((0, 0, 3), np.float32)

    def _score(self, ctx, scorer: str, state, target, actions, points, noop_probes: int = 0, views=None,
               prefix=None, clouds: bool = False) -> ScoreReply:
        try:
            reply = ctx.query(scorer, ScoreRequest(state=np.asarray(state, np.float32), target=target,
                                                   actions=np.asarray(actions, np.float64), points=points,
                                                   noop_probes=noop_probes,
                                                   views=None if views is None else np.asarray(views, np.float64),
                                                   z_weight=float(self.options.get("z_weight", 1.0)),
                                                   prefix=None if prefix is None else np.asarray(prefix, np.float64),
                                                   clouds=clouds),
                              ScoreReply, self.config.score_timeout_s)
        except QueryError as exc:
            raise Refused(f"{scorer} failed: {exc}", kind=_passing_on(exc)) from exc
        cd = np.asarray(reply.cd)
        if cd.shape != (len(actions),) or np.isnan(cd).any():   # a broken or foreign scorer: never pick from it
            raise Refused(f"{scorer} returned {cd.size} CDs for {len(actions)} actions"
                          + (f", {int(np.isnan(cd).sum())} of them NaN" if np.isnan(cd).any() else ""), kind="failed")
        self._last = reply
        return reply

    def _propose(self, state, target, rng) -> np.ndarray:
        actions = np.asarray(self.planner.propose(state, target, rng, dict(self.options)), np.float64)
        if actions.ndim != 2 or actions.shape[1] != 5 or len(actions) == 0 or not np.isfinite(actions).all():
            raise Refused(f"planner {self.planner.name!r} proposed no valid (B, 5) finite actions "
                          f"(got shape {actions.shape})", kind="failed")
        return clip_actions(actions)  # a third-party planner may stray out of range: the model would refuse


class ModelAccess:
    """What a searching planner may ask the model: score(state, actions) -> ScoreReply (CD of each predicted
    next state to the step's target) and predict(state, actions) -> (B, 2048, 3) next clouds. `first` is
    the first score reply (the current state's figures); baseline(reply) what a candidate must beat.
    In the simulated cell a planner may also ask the world: simulate(actions, prefix, clouds) is
    "world/score" on the true clay (after the grasps of prefix; with each outcome's cloud if asked), and
    `first_simulated` its first reply."""

    def __init__(self, score, predict, use_noop: bool = False, simulate=None):
        self._score, self.predict, self.first, self.use_noop = score, predict, None, use_noop
        self._simulate, self.first_simulated = simulate, None

    def simulate(self, actions, prefix=None, clouds: bool = False) -> ScoreReply:
        if self._simulate is None:
            raise RuntimeError("this planner simulates candidates: it needs the simulated world's world/score")
        reply = self._simulate(actions, prefix, clouds)
        if self.first_simulated is None:
            self.first_simulated = reply
        return reply

    def score(self, state, actions, noop: bool = False, views=None) -> ScoreReply:
        """noop: also ask for the state's no-contact baseline (the first scoring of each state should); views:
        yaw angles (deg) to score from, the CDs averaged over them (ScoreRequest.views; None: as sent)."""
        reply = self._score(state, actions, noop and self.use_noop, views)
        if self.first is None:
            self.first = reply
        return reply

    def baseline(self, reply: ScoreReply) -> float:
        return self.like_for_like(reply, self.use_noop)

    @staticmethod
    def like_for_like(reply: ScoreReply, use_noop: bool = False) -> float:
        """What a candidate must beat. The paper's planners: the model's rendition of the state (it carries the
        same decoder error as every prediction; the raw state's CD is lower by about that error, so no
        prediction would beat it), or the raw state for a model without that figure, as in the paper. With
        use_noop: the best prediction of a grasp that touches nothing, where the model gives it."""
        if use_noop and np.isfinite(reply.noop_cd):
            return float(reply.noop_cd)
        return float(reply.reconstructed_cd if np.isfinite(reply.reconstructed_cd) else reply.current_cd)


def _then(then) -> np.ndarray | None:
    """PlanRequest.then checked: None, or finite (K >= 1, 5) grasps in the paper's ranges."""
    if then is None:
        return None
    from sculptbot.interfaces.action import ACTION_HIGH, ACTION_LOW, in_range
    then = np.asarray(then, np.float64)
    if then.ndim != 2 or then.shape[1] != 5 or not len(then) or not np.isfinite(then).all() or not in_range(then).all():
        raise Refused(f"then must be finite (K, 5) grasps, K >= 1, in the ranges [{ACTION_LOW.tolist()}, "
                      f"{ACTION_HIGH.tolist()}], got {then.tolist() if then.size <= 40 else then.shape}")
    return clip_actions(then)   # in_range's tolerance into the ranges exactly, as the world checks them


def _cloud(points, what: str) -> np.ndarray:
    return checked_cloud(points, what)
