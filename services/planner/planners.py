"""Planners: what proposes the candidate grasps of one MPC step.

A planner is a class with a `name`, `defaults` (its options and their default values, "samples" among them),
`scorer` (the queryable that scores its candidates: "model/score", the learned model, unless it says
otherwise), optionally `prefilter` (a cheaper scorer that shortlists the best options["keep"] candidates
first) and `propose(state, target, rng, options) -> (B, 5) actions`. The built-ins are registered in the
entry-point group "sculptbot.planners" (pyproject.toml); another package adds its own planner the same way:

    [project.entry-points."sculptbot.planners"]
    mine = "mypkg.planning:MyPlanner"

`load_planner(name)` finds it by name; `resolve_options` checks a caller's options against the defaults.

A planner that scores more than once per step (refining its candidates, or looking several grasps ahead)
implements `search(state, target, rng, options, model) -> Searched` instead of `propose`: `model` scores
actions from any state and predicts next clouds (services/planner/service.py, `ModelAccess`); a planner
that sets `noop_probes` asks the model, on the first scoring of each state, for the best prediction of a
grasp that touches nothing, and `model.baseline(reply)` is then that figure. In the simulated cell,
`model.simulate` is the world's "world/score" (the oracles'). A planner that sets `continues` is called
`search(..., model, then=...)` with the grasps the last plan expected to make next (PlanRequest.then), and
returns the grasp it expects after each action as `Searched.then` (the reply's PlanReply.then).
"""
from __future__ import annotations

from dataclasses import dataclass
from importlib.metadata import entry_points

import numpy as np

from sculptbot.interfaces.shape_metrics import silhouette, silhouette_iou
from services.planner import samplers

GROUP = "sculptbot.planners"
MAX_WHOLE = 2 ** 31 - 1  # the largest whole-number option any planner takes (typed_option)
MAX_SAMPLES = 10000       # candidates per step: the model service's max_batch (services/model/service.py)

# The stop rule of the planners of our own (cem, horizon): a predicted gain smaller than the observation
# noise is no gain. Measured on the simulated cell (fast clay, six fused observations of one clay state, CD
# to X, T, line and cylinder, before and after a grasp): the observed CD's standard deviation is 0.3-1.1 %
# of its value (1.6e-5 to 1.6e-4 dm^2), so two observations of one state differ by up to ~2 % (about two
# standard deviations of a difference). A candidate must beat the model's rendition of the current state
# by more than that fraction, and by at least the absolute part for targets already almost reached.
NOISE_GAIN_REL = 0.02
NOISE_GAIN_ABS = 5e-5


@dataclass
class Searched:
    """What a searching planner found: candidate actions (B, 5), the model's one-step CD for each (what its
    next state is predicted to score) and the value the planner ranks by (the one-step CD, or the best CD
    reachable within its horizon through that first grasp). baseline_cd: the like-for-like "do nothing"
    CD (the model's rendition of the current state); scored: how many actions were scored in all."""
    actions: np.ndarray
    cd: np.ndarray
    value: np.ndarray
    baseline_cd: float
    scored: int
    then: np.ndarray | None = None   # (B, 5): the grasp planned after each action (NaN rows: none), or None

    def joined(self, more: "Searched") -> "Searched":
        """This search's candidates and another's from the same state, as one (the first one's baseline)."""
        def then(s):
            return s.then if s.then is not None else np.full(s.actions.shape, np.nan)
        return Searched(actions=np.concatenate([self.actions, more.actions]), cd=np.concatenate([self.cd, more.cd]),
                        value=np.concatenate([self.value, more.value]), baseline_cd=self.baseline_cd,
                        scored=self.scored + more.scored,
                        then=None if self.then is None and more.then is None else np.concatenate([then(self), then(more)]))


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
        merged = {k: typed_option(self.name, k, v, self.defaults[k]) for k, v in {**self.defaults, **options}.items()}
        for key, (lo, hi) in SHARED_RANGES.items():
            if key in merged and not lo <= merged[key] <= hi:
                raise ValueError(f"planner {self.name!r}: {key} must be in {lo}..{hi}, got {merged[key]}")
        return merged

    def min_gain(self, baseline_cd: float, options: dict) -> float:
        """How much a candidate must beat the baseline by to be worth a grasp (0: the paper's rule)."""
        return 0.0


# Options several planners share, and their bounds (the rest are checked by the planner that has them).
SHARED_RANGES = {"samples": (1, MAX_SAMPLES), "geometric": (0, MAX_SAMPLES), "clusters": (1, 1000),
                 "ee_width": (0.001, 0.08),             # Algorithm 1's end-effector width, metres
                 "min_gain_rel": (0.0, 1.0), "min_gain_abs": (0.0, 1.0)}


def typed_option(planner: str, key: str, value, default):
    """value as its default's kind, or a ValueError naming the option: a whole number where the default is
    an int (1000, 1e3 and "1000" are; 1.5, True and "abc" are not), a finite number where it is a float, text
    where it is text (YAML reads `on` as True and `1e3` as text: both reach here)."""
    if isinstance(default, bool) or not isinstance(default, (int, float)):
        if type(value) is not type(default):
            raise ValueError(f"planner {planner!r}: {key} must be {type(default).__name__}, got {value!r}")
        return value
    try:
        number = None if isinstance(value, bool) else float(value)
    except (TypeError, ValueError, OverflowError):
        number = None
    if number is None or not np.isfinite(number):
        raise ValueError(f"planner {planner!r}: {key} must be a finite number, got {value!r}")
    if isinstance(default, int):
        if not number.is_integer():
            raise ValueError(f"planner {planner!r}: {key} must be a whole number, got {value!r}")
        if abs(number) > MAX_WHOLE:   # every count here is far smaller; 1e30 would not even encode in a reply
            raise ValueError(f"planner {planner!r}: {key} must be within +-{MAX_WHOLE}, got {value!r}")
        return int(number)
    return number


class GeometricPlanner(Planner):
    """The paper's geometric sampler (Algorithm 1), 35 candidates per step, read literally in our frame:
    z = the state cluster's height as the fingertip-bottom height, d = 1/2 |target centroid - position|.
    Options `z_reading` / `d_reading` select the other readings measured in reports/sculpt/NOTES.md
    ("The geometric sampler"): z "hand" (the authors' robot executes z - 0.035 m: their z is the hand's
    frame, 3.5 cm above the fingertips) or "uniform" (drawn from the paper's range), d "uniform"."""
    name = "geometric"
    defaults = {"samples": 35, "clusters": 45, "ee_width": samplers.FINGER_WIDTH, "z_reading": "cluster",
                "d_reading": "half-distance"}
    Z_READINGS, D_READINGS = ("cluster", "hand", "uniform"), ("half-distance", "uniform")
    HAND_OFFSET = -0.035

    def resolve_options(self, options):
        o = super().resolve_options(options)
        if o["z_reading"] not in self.Z_READINGS or o["d_reading"] not in self.D_READINGS:
            raise ValueError(f"planner {self.name!r}: z_reading must be one of {self.Z_READINGS} and d_reading "
                             f"one of {self.D_READINGS}, got {o['z_reading']!r}, {o['d_reading']!r}")
        return o

    def propose(self, state, target, rng, options):
        a = samplers.geometric(state, target, rng, int(options["samples"]), int(options["clusters"]),
                               float(options["ee_width"]))
        lo, hi = samplers.ACTION_LOW, samplers.ACTION_HIGH
        if options["z_reading"] == "hand":
            a[:, 2] += self.HAND_OFFSET
        elif options["z_reading"] == "uniform":
            a[:, 2] = rng.uniform(lo[2], hi[2], len(a))
        if options["d_reading"] == "uniform":
            a[:, 4] = rng.uniform(lo[4], hi[4], len(a))
        return samplers.clip_actions(a)


class GeometricHandPlanner(GeometricPlanner):
    """Algorithm 1 with z in the authors' hand frame (z - 0.035 m): squeezes from the stage up."""
    name = "geometric-hand"
    defaults = {**GeometricPlanner.defaults, "z_reading": "hand"}


class GeometricRangesPlanner(GeometricPlanner):
    """Algorithm 1 chooses where and along which direction to squeeze; how deep (z) and how far (d) are
    drawn from the paper's ranges, and the model picks among the 35."""
    name = "geometric-ranges"
    defaults = {**GeometricPlanner.defaults, "z_reading": "uniform", "d_reading": "uniform"}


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
    POOL = ("geometric", "rim", "extent", "widths", "samples")  # the pool's parts, in _proposals' order
    MAX_SIMULATED = 64   # world/score's max_score_actions (services/world/service.py)

    def resolve_options(self, options):
        """Each part of the pool this oracle has is a count >= 0, and the whole pool is one model batch; the
        world simulates `keep` of it, or all of it with keep 0, in one world/score query."""
        parts = [k for k in self.POOL if k in self.defaults]
        o = super().resolve_options(options)
        pool = sum(o[k] for k in parts)
        if min(o[k] for k in parts) < 0 or pool > MAX_SAMPLES:
            raise ValueError(f"planner {self.name!r}: {', '.join(parts)} must be >= 0, together at most "
                             f"{MAX_SAMPLES}")
        if not 0 <= o["keep"] <= self.MAX_SIMULATED:
            raise ValueError(f"planner {self.name!r}: keep must be in 0..{self.MAX_SIMULATED} (one world/score "
                             f"query), got {o['keep']}")
        if o["keep"] == 0 and pool > self.MAX_SIMULATED:
            raise ValueError(f"planner {self.name!r}: keep 0 simulates the whole pool, {pool} candidates; at most "
                             f"{self.MAX_SIMULATED} (one world/score query): lower {', '.join(parts)}")
        return o

    def propose(self, state, target, rng, options):
        n = sum(int(options.get(k, 0)) for k in self.POOL)
        return _proposals(state, target, rng, options, n)   # Algorithm 1's, outline grasps, squeezes, pinches, random


class OracleRimPlanner(OraclePlanner):
    """The oracle with `rim` (1000) more candidates on the clay's outline (samplers.rim) in the pool the model
    shortlists from: the grasps that change the silhouette, which uniform sampling seldom draws
    (reports/sculpt/NOTES.md, "cem-rim"). An upper bound over a better shortlist, not over every grasp."""
    name = "oracle-rim"
    defaults = {**OraclePlanner.defaults, "rim": 1000}


class OracleExtentPlanner(OracleRimPlanner):
    """oracle-rim with `extent` (300) more candidates squeezing the clay to the target's widths
    (samplers.extent): the full-height squeezes that square a disc or narrow it into a bar, which the
    learned models under-rank (reports/sculpt/NOTES.md, "Squeezes to the target's width"); the world, not
    the model, then judges the shortlist. `widths` (0) more pinch the clay to the target's own width at
    a grasp line (samplers.widths)."""
    name = "oracle-extent"
    defaults = {**OracleRimPlanner.defaults, "extent": 300, "widths": 0}


class _SimulatingOracle(OracleExtentPlanner):
    """What oracle-ahead and oracle-cem share: the model shortlists `keep` of oracle-extent's pool for the
    world to simulate, each world/score query at most MAX_SIMULATED grasps."""

    def resolve_options(self, options):
        o = super().resolve_options(options)
        if not 1 <= o["keep"] <= self.MAX_SIMULATED:
            raise ValueError(f"planner {self.name!r}: keep must be in 1..{self.MAX_SIMULATED} (one world/score "
                             f"query), got {o['keep']}")
        return o

    def _shortlist(self, state, target, rng, options, model) -> tuple[np.ndarray, int]:
        """(the `keep` best of the pool by the model's CD, how many the pool held)."""
        pool = self.propose(state, target, rng, options)
        return pool[np.argsort(model.score(state, pool).cd, kind="stable")[:int(options["keep"])]], len(pool)


class OracleAheadPlanner(_SimulatingOracle):
    """oracle-extent two grasps deep, on the true clay. The model shortlists `keep` (5) of the pool, the world
    simulates them and returns each outcome's cloud; from the `beam` (3) best outcomes, the model shortlists
    `next_keep` (4) of `next_samples` (1500) second grasps proposed from that simulated cloud (the same
    pool's parts: Algorithm 1's, outline grasps, squeezes to the target's widths, random), and the world
    simulates each after its first grasp (ScoreRequest.prefix). A first grasp is worth the lower of its own
    CD and its best second grasp's, so a grasp that only pays off at the next one passes the stop rule:
    every oracle-extent run ended where none of its simulated grasps lowered the CD
    (reports/oracle-extent/NOTES.md). The chosen grasp's best second grasp is the reply's `then`, and the
    next step simulates it beside its own shortlist (`continues`): the world is deterministic, so where the
    grasp executed is the one planned (the in-process cell of `eval sculpt`; the simulated arm executes
    about 1 mm off in z) the value the first grasp was chosen for can be had. Searched afresh, the next
    step missed it in 8 of 20 such steps (reports/oracle-ahead-fresh/NOTES.md). On the last grasp of the
    budget there is no next one: the planner service ranks by the grasp's own CD there. keep + beam *
    (1 + next_keep) simulated grasps a step (20 by default, one more with a `then`). Its first pool holds
    `widths` (300) pinches to the target's width at a grasp line (samplers.widths), the grasps the reachable
    targets were made of, and each second-grasp pool of `next_samples` (1500) what the other parts leave of
    them (165, and no random grasps): with them 1.44x the reachable floor, without 1.52x (reports/oracle-ahead-widths/NOTES.md).
    Where no simulated grasp or pair lowers the CD, up to `retries` (0) fresh pools are drawn, shortlisted
    and simulated the same way before the step gives up: the stop then means no grasp of several shortlists
    helps, not one. "Lowers" is judged as the oracles' stop is, by the value (a pair counts) against a margin
    of 0; a planner service configured with a `min_improvement` > 0, or the budget's last grasp (where the
    service ranks by each grasp's own CD), can still stop at a pool this judged a success. 0 by default: with 3, the 18 reachable runs end at
    1.44x the floor either way, at about twice the time; 15 of 26 stuck steps found nothing in 3 more
    pools (reports/oracle-ahead-retries/NOTES.md).
    Simulation only."""
    name = "oracle-ahead"
    continues = True
    defaults = {**OracleExtentPlanner.defaults, "widths": 300, "beam": 3, "next_samples": 1500, "next_keep": 4,
                "retries": 0}

    def resolve_options(self, options):
        o = super().resolve_options(options)
        if not 0 <= o["retries"] <= 8:
            raise ValueError(f"planner {self.name!r}: retries must be in 0..8, got {o['retries']}")
        if not 0 <= o["beam"] <= o["keep"] or not 1 <= o["next_keep"] <= self.MAX_SIMULATED:
            raise ValueError(f"planner {self.name!r}: next_keep must be in 1..{self.MAX_SIMULATED} (one world/score "
                             f"query) and beam in 0..keep, got {o['next_keep']}, {o['beam']}")
        if not 1 <= o["next_samples"] <= MAX_SAMPLES:
            raise ValueError(f"planner {self.name!r}: next_samples must be in 1..{MAX_SAMPLES}, got {o['next_samples']}")
        return o

    def search(self, state, target, rng, options, model, then=None) -> Searched:
        found = self._search_pool(state, target, rng, options, model, then)
        for _ in range(int(options["retries"])):   # stuck: a fresh pool, until one of its grasps lowers the CD
            if found.value.min() < found.baseline_cd:
                break
            found = found.joined(self._search_pool(state, target, rng, options, model))
        return found

    def _search_pool(self, state, target, rng, options, model, then=None) -> Searched:
        """One pool drawn, shortlisted, simulated and looked two deep."""
        shortlist, scored = self._shortlist(state, target, rng, options, model)
        if then is not None:   # the last plan's second grasp, simulated beside the shortlist
            room = self.MAX_SIMULATED - len(shortlist)
            shortlist = np.concatenate([shortlist, np.asarray(then, np.float64)[:room]])
        first = model.simulate(shortlist, clouds=True)
        if first.clouds is None:
            raise RuntimeError("world/score sent no clouds: oracle-ahead needs a world that returns them")
        cd = np.asarray(first.cd, np.float64)
        value, follow = cd.copy(), np.full(shortlist.shape, np.nan)
        for i in np.argsort(cd, kind="stable")[:int(options["beam"])]:
            if not np.isfinite(cd[i]):   # the simulation could not compute this grasp: no cloud to go on from
                continue
            after = np.asarray(first.clouds[i], np.float32)
            second = _proposals(after, target, rng, options, int(options["next_samples"]))
            second = second[np.argsort(model.score(after, second).cd, kind="stable")[:int(options["next_keep"])]]
            cd2 = np.asarray(model.simulate(second, prefix=shortlist[i:i + 1]).cd, np.float64)
            if cd2.min() < cd[i]:
                value[i], follow[i] = float(cd2.min()), second[int(np.argmin(cd2))]
            scored += int(options["next_samples"])
        return Searched(actions=shortlist, cd=cd, value=value, baseline_cd=float(first.current_cd), scored=scored,
                        then=follow)


class OracleCEMPlanner(_SimulatingOracle):
    """oracle-extent whose shortlist the world then refines by cross-entropy: after the `keep` (5) grasps the
    model shortlisted are simulated, `rounds` (2) times `per_round` (5) more are drawn around the `elites`
    (2) best simulated so far (a Gaussian per elite, `sigma` (0.05) of each action range, halved each round;
    yaw wraps) and simulated too; the best of all decides the grasp and the stop. Near a target the model
    cannot tell grasps a few millimetres apart, and the world can. keep + rounds * per_round simulated
    grasps a step (15 by default). Simulation only."""
    name = "oracle-cem"
    defaults = {**OracleExtentPlanner.defaults, "rounds": 2, "per_round": 5, "elites": 2, "sigma": 0.05}

    def resolve_options(self, options):
        o = super().resolve_options(options)
        if not 1 <= o["per_round"] <= self.MAX_SIMULATED or not 0 <= o["rounds"] <= 8:
            raise ValueError(f"planner {self.name!r}: per_round must be in 1..{self.MAX_SIMULATED} (one world/score "
                             f"query) and rounds in 0..8, got {o['per_round']}, {o['rounds']}")
        if not 1 <= o["elites"] <= o["keep"] or not 0 < o["sigma"] <= 1:
            raise ValueError(f"planner {self.name!r}: elites must be in 1..keep and sigma in (0, 1] (a fraction "
                             f"of each range), got {o['elites']}, {o['sigma']}")
        return o

    def search(self, state, target, rng, options, model) -> Searched:
        actions, pooled = self._shortlist(state, target, rng, options, model)
        first = model.simulate(actions)
        cd = np.asarray(first.cd, np.float64)
        span = samplers.ACTION_HIGH - samplers.ACTION_LOW
        for r in range(int(options["rounds"])):
            elites = actions[np.argsort(cd, kind="stable")[:int(options["elites"])]]
            centre = elites[rng.integers(len(elites), size=int(options["per_round"]))]
            sigma = float(options["sigma"]) * span / 2 ** r
            drawn = samplers.clip_actions(centre + rng.standard_normal(centre.shape) * sigma)
            actions, cd = np.concatenate([actions, drawn]), np.concatenate([cd, model.simulate(drawn).cd])
        return Searched(actions=actions, cd=cd, value=cd, baseline_cd=float(first.current_cd),
                        scored=pooled + len(actions) - len(first.cd))   # the pool, and every grasp drawn


class NoiseAwareStop:
    """The stop rule of the planners of our own: stop when the best predicted gain is below the observation
    noise (NOISE_GAIN_REL of the baseline, at least NOISE_GAIN_ABS), rather than running out the budget.
    The gain is measured against the best prediction of grasps that touch nothing (ScoreReply.noop_cd):
    measured on four states of data/random.npz with the state as its own target, the best of 2500
    predictions lies 20 % below the model's plain reconstruction even when no grasp can help, and the best
    no-contact prediction sits at that same level; against the reconstruction no episode ever stops."""
    noop_probes = 128

    def min_gain(self, baseline_cd: float, options: dict) -> float:
        return max(float(options["min_gain_rel"]) * baseline_cd, float(options["min_gain_abs"]))


def _proposals(state, target, rng, options, n: int) -> np.ndarray:
    """n first candidates: Algorithm 1's options["geometric"] (toward the target), options.get("rim", 0) on
    the clay's outline (samplers.rim), options.get("extent", 0) squeezing the clay to the target's widths
    (samplers.extent), options.get("widths", 0) pinching it to the target's width at a grasp line
    (samplers.widths), and random shooting's rest."""
    g = min(int(options["geometric"]), n)
    k = min(int(options.get("rim", 0)), n - g)
    e = min(int(options.get("extent", 0)), n - g - k)
    w = min(int(options.get("widths", 0)), n - g - k - e)
    parts = [samplers.geometric(state, target, rng, g, int(options["clusters"]), float(options["ee_width"]))] if g else []
    parts += [samplers.rim(state, rng, k)] if k else []
    parts += [samplers.extent(state, target, rng, e)] if e else []
    parts += [samplers.widths(state, target, rng, w)] if w else []
    return np.concatenate(parts + [samplers.random_shooting(rng, n - g - k - e - w)])


class CEMPlanner(NoiseAwareStop, Planner):
    """Cross-entropy refinement around the best candidates. A first population of `initial` candidates
    (Algorithm 1's `geometric`, random shooting's rest) is scored by the model; then `iterations` times, the
    `elites` best so far each seed a Gaussian (a mixture, one component per elite, so separate good regions
    are refined separately) whose width starts at `sigma` of each action range and halves every iteration,
    and the rest of the `samples` budget is drawn from it and scored. Yaw wraps (the gripper is symmetric)."""
    name = "cem"
    defaults = {"samples": 1500, "initial": 600, "geometric": 35, "iterations": 3, "elites": 16, "sigma": 0.1,
                "clusters": 45, "ee_width": samplers.FINGER_WIDTH,
                "min_gain_rel": NOISE_GAIN_REL, "min_gain_abs": NOISE_GAIN_ABS}

    def resolve_options(self, options):
        o = super().resolve_options(options)
        if not 1 <= int(o["initial"]) <= int(o["samples"]):
            raise ValueError(f"planner {self.name!r}: initial must be in 1..samples ({o['samples']}), got {o['initial']}")
        if not 0 <= int(o["iterations"]) <= 20:
            raise ValueError(f"planner {self.name!r}: iterations must be in 0..20, got {o['iterations']}")
        if not 1 <= int(o["elites"]) <= int(o["initial"]):
            raise ValueError(f"planner {self.name!r}: elites must be in 1..initial ({o['initial']}), got {o['elites']}")
        if not 0 < float(o["sigma"]) <= 1:
            raise ValueError(f"planner {self.name!r}: sigma must be in (0, 1] (a fraction of each range), got {o['sigma']}")
        return o

    def search(self, state, target, rng, options, model) -> Searched:
        actions = _proposals(state, target, rng, options, int(options["initial"]))
        reply = model.score(state, actions, noop=True)
        cds, baseline = [np.asarray(reply.cd)], model.baseline(reply)
        iters = int(options["iterations"])
        per_iter = (int(options["samples"]) - len(actions)) // max(iters, 1)
        span = samplers.ACTION_HIGH - samplers.ACTION_LOW
        every = [actions]
        for it in range(iters if per_iter > 0 else 0):
            pool, cd = np.concatenate(every), np.concatenate(cds)
            elites = pool[np.argsort(cd, kind="stable")[:int(options["elites"])]]
            centre = elites[rng.integers(len(elites), size=per_iter)]
            sigma = float(options["sigma"]) * span / 2 ** it
            batch = samplers.clip_actions(centre + rng.standard_normal((per_iter, 5)) * sigma)
            every.append(batch)
            cds.append(np.asarray(model.score(state, batch).cd))
        pool, cd = np.concatenate(every), np.concatenate(cds)
        return Searched(actions=pool, cd=cd, value=cd, baseline_cd=baseline, scored=len(pool))


class CEMRimPlanner(CEMPlanner):
    """`cem` with two changes, measured on the simulated cell (scripts/winners_curse.py; reports/sculpt/NOTES.md,
    "cem-rim").
    1. `rim` of the first population lie on the clay's outline (samplers.rim): the grasps that change the
       silhouette. From fused states toward X, square and triangle, the best of the 6 grasps picked from
       2500 such candidates simulated to 0.87, 0.89 and 0.69 of the present CD; picked from 2500 uniform
       ones, to 0.98, 0.94 and 0.77 (toward T: 0.64 and 0.63).
    2. The `rerank` best candidates are scored again from `views` turned views of the problem (about the
       stage axis by 360 k / (views + 1) degrees, k = 1..views; ScoreRequest.views), and the grasp chosen,
       and the stop rule applied, on those scores. The best of 1500 predictions is partly the candidate
       whose prediction erred lowest (the winner's curse); in a turned view the tokenizer's encoder and the
       predictor (not rotation-invariant) see other coordinates, so its errors are largely new ones, and the
       no-contact baseline is averaged over the same views. `candidates` counts each action once. The
       pick itself improves on half the states only; what changes is that the predicted gains become
       honest: over its evaluation (reports/sculpt, 2026-12-18; scripts/gain_calibration.py) 0.125
       predicted and 0.113 observed per grasp on average, 83 % of its grasps lowering the observed CD,
       against cem's 0.116 predicted, 0.052 observed, 66 %.
    Its stop margin is therefore one standard deviation of the observation noise (1 %, the upper end of
    the measured 0.3-1.1 %) rather than cem's two. z_weight: the weight of height in the CD it asks the
    model for (ScoreRequest.z_weight; 1, the paper's CD, by default).
    3. `outline_band` > 0: when the best re-scored candidate passes the stop margin, those whose CD lies
       within that fraction of the best and that pass the margin too count as equals, a difference the
       model cannot resolve, and among them the one whose predicted cloud's top-view silhouette overlaps the target's
       most is chosen (sculptbot/interfaces/shape_metrics.py): what a person judges the shape by decides
       where the CD does not. Off (0) by default: at 0.05 it improved nothing and did worse toward
       triangle, since the model barely ranks a shortlist's outlines (reports/sculpt/NOTES.md, "Choosing by outline").
    4. `looks` > 1: a step that would stop searches again, up to `looks` searches in all, each a fresh cem
       search of `samples` whose `rerank` best join the shortlist, and the whole shortlist is re-scored
       together (one no-contact baseline for all, so the stop rule still compares like with like). Most
       episodes stopped where no re-scored candidate was predicted below the baseline at all
       (reports/cem-rim-stop2/NOTES.md); a second draw asks whether that was the draw or the state. It was
       the state: 1 by default (reports/cem-rim-looks2/NOTES.md: no second look found a grasp). Looks need
       the re-scoring (rerank > 0), and judge by the planner's own margin (not the service's
       min_improvement, 0 unless configured).
    5. `extent` > 0: that many of the first population are squeezes to the target's width (samplers.extent),
       which the other proposals all but never draw. 0 by default: at 100 the square comes out in 2 grasps
       at 0.51 of the start CD (0.57 in 6.7 without), and no mean moves (reports/cem-rim-extent/NOTES.md).
    6. `ahead` > 0: two grasps deep. The model predicts the next cloud of the `ahead` best re-scored
       candidates; from each, a second cem-rim search of `ahead_samples` (first population only, its best
       re-scored from the same views) finds the best further gain over that predicted state's own
       no-contact baseline, and a first grasp is valued at its CD less that gain (as `horizon` values
       them). A grasp that gains little now but opens a larger gain next then counts, and so passes the
       stop rule where the greedy step stops: most cem-rim episodes end where no single grasp is predicted
       to help (reports/cem-rim-stop2/NOTES.md). 0 by default.
    7. `widths` (150; at most what the parts above leave) of the first population pinch the clay at one grasp line to the target's own width
       there (samplers.widths). With them the library ends at 0.408 of the start CD in 4.8 grasps, IoU
       0.788 (without: 0.438, 6.6, 0.758; T 0.59 -> 0.52, square 0.57 -> 0.50), the reachable targets at
       1.91x the floor (1.93x): reports/cem-rim-widths/NOTES.md."""
    name = "cem-rim"
    defaults = {**CEMPlanner.defaults, "rim": 300, "rerank": 48, "views": 3, "min_gain_rel": 0.01, "z_weight": 1.0,
                "outline_band": 0.0, "looks": 1, "extent": 0, "widths": 150, "ahead": 0, "ahead_samples": 400}

    def resolve_options(self, options):
        o = super().resolve_options(options)
        if not 1 <= o["looks"] <= 4:
            raise ValueError(f"planner 'cem-rim': looks must be in 1..4, got {o['looks']}")
        if not 0 <= o["rim"] <= int(o["initial"]):
            raise ValueError(f"planner 'cem-rim': rim must be in 0..initial ({o['initial']}), got {o['rim']}")
        if not 0 <= o["extent"] <= int(o["initial"]):   # of `initial`, at most what geometric and rim leave
            raise ValueError(f"planner 'cem-rim': extent must be in 0..initial ({o['initial']}), got {o['extent']}")
        if not 0 <= o["widths"] <= MAX_SAMPLES:   # of `initial`, at most what geometric, rim and extent leave
            raise ValueError(f"planner 'cem-rim': widths must be in 0..{MAX_SAMPLES}, got {o['widths']}")
        if not 0 <= o["rerank"] <= int(o["samples"]):
            raise ValueError(f"planner 'cem-rim': rerank must be in 0..samples ({o['samples']}), got {o['rerank']}")
        if not 0 <= o["ahead"] <= min(16, o["rerank"]) or not 1 <= o["ahead_samples"] <= MAX_SAMPLES:
            raise ValueError(f"planner 'cem-rim': ahead must be in 0..min(16, rerank) and ahead_samples in "
                             f"1..{MAX_SAMPLES}, got {o['ahead']} and {o['ahead_samples']}")
        if o["ahead"] and o["outline_band"] > 0:
            raise ValueError("planner 'cem-rim': ahead and outline_band cannot both be on (each sets the value "
                             "a grasp is chosen by)")
        if not 1 <= o["views"] <= 16:   # ScoreRequest carries at most 16 views
            raise ValueError(f"planner 'cem-rim': views must be in 1..16, got {o['views']}")
        if not 0 <= o["z_weight"] <= 1:
            raise ValueError(f"planner 'cem-rim': z_weight must be in [0, 1], got {o['z_weight']}")
        if not 0 <= o["outline_band"] <= 1:
            raise ValueError(f"planner 'cem-rim': outline_band must be in [0, 1] (a fraction of the best CD), "
                             f"got {o['outline_band']}")
        return o

    def search(self, state, target, rng, options, model) -> Searched:
        found = super().search(state, target, rng, options, model)
        if not int(options["rerank"]):
            return found
        k, n = int(options["views"]), int(options["rerank"])
        shortlist, scored = np.empty((0, 5)), found.scored
        for look in range(int(options["looks"])):
            if look:                                   # the last look would stop: draw afresh
                found = super().search(state, target, rng, options, model)
                scored += found.scored
            shortlist = np.concatenate([shortlist, found.actions[np.argsort(found.cd, kind="stable")[:n]]])
            reply = model.score(state, shortlist, noop=True, views=360.0 * np.arange(1, k + 1) / (k + 1))
            cd, baseline = np.asarray(reply.cd), model.baseline(reply)
            scored += len(shortlist)
            if cd.min() < baseline - self.min_gain(baseline, options):
                break
        actions, value = shortlist, cd.copy()
        if int(options["ahead"]):
            gains, n = self._second_gains(state, target, rng, options, model, shortlist, cd)
            value -= gains
            scored += n
        if float(options["outline_band"]) > 0:
            actions, cd, value = self._outline_pick(state, target, actions, cd, baseline, options, model)
        return Searched(actions=actions, cd=cd, value=value, baseline_cd=baseline, scored=scored)

    def _second_gains(self, state, target, rng, options, model, actions, cd) -> tuple[np.ndarray, int]:
        """(the best further gain after each action, 0 outside the `ahead` best; how many actions were
        scored): from each one's predicted next cloud, a one-population cem-rim search, re-scored as the
        first step was."""
        top = np.argsort(cd, kind="stable")[:int(options["ahead"])]
        n = int(options["ahead_samples"])
        second = {**options, "ahead": 0, "looks": 1, "outline_band": 0.0, "samples": n, "initial": n,
                  "iterations": 0, "rerank": min(int(options["rerank"]), n)}
        gains, scored = np.zeros(len(cd)), 0
        for i, nxt in zip(top, model.predict(state, actions[top])):
            found = self.search(nxt, target, rng, second, model)
            gains[i] = max(0.0, found.baseline_cd - float(np.min(found.value)))
            scored += found.scored
        return gains, scored

    def _outline_pick(self, state, target, actions, cd, baseline, options, model):
        """(actions, cd, value) with the band's candidates valued at the best CD and ordered by their predicted
        silhouette IoU, highest first (the service takes the first smallest value)."""
        best = float(cd.min())
        passing = baseline - self.min_gain(baseline, options)
        if not best < passing:        # the step stops on the best CD whatever is chosen: nothing to predict
            return actions, cd, cd.copy()
        band = np.flatnonzero(cd <= max(min(best * (1.0 + float(options["outline_band"])), passing), best))
        if len(band) < 2:
            return actions, cd, cd.copy()
        goal = silhouette(target)
        iou = np.array([silhouette_iou(silhouette(c), goal) for c in model.predict(state, actions[band])])
        # highest IoU first; equal IoUs by the re-scored CD (not the first scoring's order)
        order = np.concatenate([band[np.lexsort((cd[band], -iou))], np.setdiff1d(np.arange(len(cd)), band)])
        value = cd.copy()
        value[band] = best
        return actions[order], cd[order], value[order]


class CEMRimAheadPlanner(CEMRimPlanner):
    """cem-rim two grasps deep (its `ahead` option, 4 by default): each of the 4 best re-scored grasps is
    valued at its CD less the best second grasp found from its predicted cloud (a search of 400). About
    3.5 times a cem-rim step (9.4 s against 2.7 s, the width-128 rim model on `threads: 2`:
    scripts/step_seconds.py). Measured on both target sets with that model: library 0.427 of the start CD
    (cem-rim 0.438), reachable targets 2.09x the floor (1.93x), so not the default
    (reports/cem-rim-ahead/NOTES.md). Those runs had `widths: 0`; it inherits cem-rim's 150 since, in its
    second searches too (400: 35 Algorithm 1, 300 outline, 65 pinches, no random)."""
    name = "cem-rim-ahead"
    defaults = {**CEMRimPlanner.defaults, "ahead": 4}


class HorizonPlanner(NoiseAwareStop, Planner):
    """Plans `depth` (1 to 3, default 2) grasps ahead with the learned model, executes the first, re-plans. The first
    grasp's `samples` candidates (Algorithm 1's `geometric` and random shooting's rest) are scored; the
    model predicts the next cloud of the best `beam`; from each, `next_samples` further candidates are
    scored (and, at depth 3, from the best of those, again). A first grasp is worth its one-step CD less
    the best further gain its predicted state allows, each gain measured against the model's rendition of
    the state it starts from (a predicted cloud is blurrier than an observed one: compare like with like)."""
    name = "horizon"
    defaults = {"samples": 1200, "geometric": 35, "depth": 2, "beam": 4, "next_samples": 300,
                "clusters": 45, "ee_width": samplers.FINGER_WIDTH,
                "min_gain_rel": NOISE_GAIN_REL, "min_gain_abs": NOISE_GAIN_ABS}

    def resolve_options(self, options):
        o = super().resolve_options(options)
        if int(o["depth"]) not in (1, 2, 3):
            raise ValueError(f"planner 'horizon': depth must be 1, 2 or 3, got {o['depth']}")
        if not 1 <= int(o["beam"]) <= 16 or not 1 <= int(o["next_samples"]) <= MAX_SAMPLES:
            raise ValueError(f"planner 'horizon': beam must be in 1..16 and next_samples in 1..{MAX_SAMPLES}")
        return o

    def search(self, state, target, rng, options, model) -> Searched:
        actions = _proposals(state, target, rng, options, int(options["samples"]))
        reply = model.score(state, actions, noop=True)
        cd = np.asarray(reply.cd)
        value, scored = cd.copy(), len(actions)
        if int(options["depth"]) > 1:
            gains, n = self._gains(state, target, rng, options, model, actions, cd, int(options["depth"]) - 1)
            value[gains[0]] -= gains[1]
            scored += n
        return Searched(actions=actions, cd=cd, value=value, baseline_cd=model.baseline(reply), scored=scored)

    def _gains(self, state, target, rng, options, model, actions, cd, depth):
        """(indices of the `beam` best actions, the best further gain from each one's predicted state),
        and how many actions were scored."""
        top = np.argsort(cd, kind="stable")[:int(options["beam"])]
        nexts = model.predict(state, actions[top])
        gains, scored = np.zeros(len(top)), 0
        for i, nxt in enumerate(nexts):
            second = _proposals(nxt, target, rng, options, int(options["next_samples"]))
            r = model.score(nxt, second, noop=True)
            cd2 = np.asarray(r.cd)
            scored += len(second)
            if depth > 1:
                (idx, further), n = self._gains(nxt, target, rng, {**options, "beam": 2}, model, second, cd2, depth - 1)
                cd2 = cd2.copy()
                cd2[idx] -= further
                scored += n
            gains[i] = max(0.0, model.baseline(r) - float(cd2.min()))
        return (top, gains), scored


BUILTINS = {p.name: p for p in (GeometricPlanner, GeometricHandPlanner, GeometricRangesPlanner, GeometricCodePlanner, RandomPlanner, OraclePlanner, OracleRimPlanner, OracleExtentPlanner,
                                OracleAheadPlanner, OracleCEMPlanner,
                                CEMPlanner, CEMRimPlanner, CEMRimAheadPlanner, HorizonPlanner)}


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
