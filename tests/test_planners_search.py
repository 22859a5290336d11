"""The planners of our own (cem, horizon) on the shipped model: cem beats random shooting at an equal number
of scored candidates on fixed states, the horizon planner looks ahead through model/predict, and the
noise-aware stop rule stops where the paper's rule goes on."""
from __future__ import annotations

import numpy as np
import pytest

from sculptbot.interfaces import ErrorReply, PlannerChoice, PlanRequest
from sculptbot.runtime.service import Harness
from services.planner import samplers
from services.planner.planners import NOISE_GAIN_ABS, NOISE_GAIN_REL, _proposals, load_planner
from services.planner.service import PlannerService
from services.planner.targets import load_target

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def model():
    from services.model.service import ModelService
    h = Harness(ModelService(ModelService.Config()))
    calls = {"score": 0, "predict": 0}

    def answer(kind):
        def fn(req):
            calls[kind] += 1
            return h.query(kind, req)
        return fn
    yield {"model/score": answer("score"), "model/predict": answer("predict")}, calls
    h.service.stop(h.runner.ctx)


@pytest.fixture(scope="module")
def states():
    with np.load("data/random.npz") as z:   # a fused cylinder and a sculpted state of the random data
        return [z["states"][0].astype(np.float32), z["states"][25].astype(np.float32)]


def plan(responders, planner, state, target, seed=0, options=None):
    h = Harness(PlannerService(PlannerService.Config(planner=planner, options=options, seed=seed)), responders)
    reply = h.query("plan", PlanRequest(state=state, target=target, step=0, seed=0))
    assert not isinstance(reply, ErrorReply), reply
    return reply


def test_cem_beats_random_shooting_at_equal_candidates(model, states):
    responders, _ = model
    wins = []
    for state in states:
        for target in ("T", "line"):
            for seed in (0, 1):
                cem = plan(responders, "cem", state, load_target(target), seed)
                rnd = plan(responders, "random", state, load_target(target), seed, {"samples": cem.candidates})
                assert cem.candidates == rnd.candidates == 1500
                wins.append(cem.predicted_cd < rnd.predicted_cd)
    assert sum(wins) >= 7, wins      # measured: 8 of 8 (and 11 of 12 against 2500 random candidates)


def test_horizon_looks_ahead_through_predicted_states(model, states):
    responders, calls = model
    before = dict(calls)
    reply = plan(responders, "horizon", states[0], load_target("X"), options={"samples": 300, "next_samples": 100,
                                                                             "beam": 3})
    assert calls["predict"] - before["predict"] == 1              # one batch: the beam's next clouds
    assert calls["score"] - before["score"] == 1 + 3              # the first grasps, then one per beam state
    assert reply.candidates == 300 + 3 * 100 and reply.planner == "horizon"
    assert np.isfinite(reply.predicted_cd) and not reply.stop


def test_noise_aware_stop_rule_stops_where_the_papers_rule_goes_on(model, states):
    """At the target itself (the state is its own target) no grasp can be worth it. The paper's rule still
    grasps whenever some prediction dips below the model's rendition by any amount; ours asks for more than
    the observation noise."""
    responders, _ = model
    state = states[1]
    ours = plan(responders, "cem", state, state, options={"samples": 300, "initial": 300, "iterations": 0})
    assert ours.stop and ours.reason == "no_improvement"
    margin = max(NOISE_GAIN_REL * ours.baseline_cd, NOISE_GAIN_ABS)
    assert ours.predicted_cd > ours.baseline_cd - margin
    far = plan(responders, "cem", state, load_target("line"), options={"samples": 300, "initial": 300,
                                                                      "iterations": 0})
    assert not far.stop                                            # a real gain is still taken


def test_cem_rim_scores_its_shortlist_again_from_turned_views(model, states):
    """cem-rim: cem's search, then its `rerank` best scored once more from `views` turned views; the grasp
    it replies is the best of those scores, and the stop rule compares like with like (the no-contact probes
    averaged over the same views), so at the target itself it stops."""
    from sculptbot.interfaces import ScoreRequest
    responders, calls = model
    opts = {"samples": 300, "initial": 300, "iterations": 0, "rerank": 8, "views": 3}
    before = dict(calls)
    reply = plan(responders, "cem-rim", states[0], load_target("T"), options=opts)
    assert calls["score"] - before["score"] == 2 and reply.candidates == 300 + 8
    again = responders["model/score"](ScoreRequest(state=states[0], target=load_target("T"),
                                                   actions=reply.action[None], views=np.array([90.0, 180.0, 270.0])))
    assert reply.predicted_cd == pytest.approx(float(again.cd[0]), rel=1e-6)
    assert not reply.stop                                   # a real gain toward T
    home = plan(responders, "cem-rim", states[1], states[1], options=opts)
    assert home.stop and home.reason == "no_improvement"
    with pytest.raises(ValueError, match="rerank must be in"):
        load_planner("cem-rim").resolve_options({"rerank": -1})
    with pytest.raises(ValueError, match="widths must be in"):
        load_planner("cem-rim").resolve_options({"widths": 10001})


def test_the_candidate_pool_holds_pinches_to_the_targets_widths_as_far_as_it_has_room():
    """_proposals, cem-rim's first population and the oracles' pools: widths = 50, after Algorithm 1's
    and the outline grasps, are samplers.widths' pinches (the same draws from the same generator), then
    random shooting's; where the parts before leave less room, the pinches fill what is left and no
    random grasp is drawn (oracle-ahead's second-grasp pools)."""
    planner = load_planner("cem-rim")
    options = planner.resolve_options({"initial": 120, "geometric": 0, "rim": 30, "widths": 50})
    state, target = load_target("cylinder"), load_target("line")
    a = _proposals(state, target, np.random.default_rng(2), options, 120)
    rng = np.random.default_rng(2)
    np.testing.assert_array_equal(a[:30], samplers.rim(state, rng, 30))
    np.testing.assert_array_equal(a[30:80], samplers.widths(state, target, rng, 50))
    np.testing.assert_array_equal(a[80:], samplers.random_shooting(rng, 40))
    small = _proposals(state, target, np.random.default_rng(2), {**options, "widths": 500}, 40)
    rng = np.random.default_rng(2)
    np.testing.assert_array_equal(small[:30], samplers.rim(state, rng, 30))
    np.testing.assert_array_equal(small[30:], samplers.widths(state, target, rng, 10))


def test_cem_rim_looks_again_only_where_it_would_stop(model, states):
    """looks = 2: a step that would stop draws a second search, and the two shortlists are re-scored together
    (one baseline); a step that already grasps does not."""
    responders, calls = model
    opts = {"samples": 300, "initial": 300, "iterations": 0, "rerank": 8, "views": 3, "looks": 2}
    before = dict(calls)
    home = plan(responders, "cem-rim", states[1], states[1], options=opts)
    assert home.stop and home.reason == "no_improvement"
    assert calls["score"] - before["score"] == 4                   # search, re-score, search, re-score
    assert home.candidates == 300 + 8 + 300 + 16                   # the second re-scoring holds both shortlists
    before = dict(calls)
    far = plan(responders, "cem-rim", states[0], load_target("T"), options=opts)
    assert not far.stop and calls["score"] - before["score"] == 2 and far.candidates == 300 + 8
    for bad in (0, 5):
        with pytest.raises(ValueError, match="looks must be in 1..4"):
            load_planner("cem-rim").resolve_options({"looks": bad})


def test_cem_rim_ahead_values_a_grasp_by_the_best_second_grasp_after_it(model, states):
    """ahead = 2: the model predicts the next clouds of the 2 best re-scored candidates (one predict), and
    from each a one-population search of ahead_samples is re-scored (two scores each), every candidate
    counted. At the target itself the look ahead finds nothing worth two grasps, and it still stops."""
    from services.planner.planners import CEMRimPlanner
    responders, calls = model
    opts = {"samples": 300, "initial": 300, "iterations": 0, "rerank": 8, "views": 3, "ahead": 2,
            "ahead_samples": 120}
    before = dict(calls)
    reply = plan(responders, "cem-rim", states[0], load_target("T"), options=opts)
    assert calls["predict"] - before["predict"] == 1 and calls["score"] - before["score"] == 2 + 2 * 2
    assert reply.candidates == 300 + 8 + 2 * (120 + 8) and not reply.stop
    home = plan(responders, "cem-rim", states[1], states[1], options=opts)
    assert home.stop and home.reason == "no_improvement"
    assert load_planner("cem-rim-ahead").resolve_options(None)["ahead"] == 4      # the planner of that name
    for bad in ({"ahead": 17, "rerank": 48}, {"ahead": 9, "rerank": 8}, {"ahead_samples": 0},
                {"ahead": 2, "outline_band": 0.05}):
        with pytest.raises(ValueError, match="ahead"):
            CEMRimPlanner().resolve_options(bad)


def test_options_are_bounded_and_a_bad_swap_keeps_the_old_planner():
    for name, bad in (("cem", {"samples": 10**9}), ("cem", {"initial": 5000}), ("cem", {"sigma": 3}),
                      ("horizon", {"depth": 7}), ("horizon", {"beam": 100}), ("random", {"samples": 10**9})):
        with pytest.raises(ValueError):
            load_planner(name).resolve_options(bad)
    h = Harness(PlannerService(PlannerService.Config(planner="cem")), {})
    h.send("use", PlannerChoice(planner="random", options={"samples": 1000000000}))
    assert h.service.planner.name == "cem" and "samples must be in" in h.service.rejected


def test_model_replies_a_deterministic_no_contact_baseline(states):
    from sculptbot.interfaces import ScoreRequest
    from services.model.service import MAX_NOOP_PROBES, ModelService
    h = Harness(ModelService(ModelService.Config()))
    acts = np.array([[0.6, 0.0, 0.23, 0.0, 0.02]])
    req = ScoreRequest(state=states[0], target=load_target("X"), actions=acts, noop_probes=32)
    a, b = h.query("score", req), h.query("score", req)
    assert np.isfinite(a.noop_cd) and a.noop_cd == b.noop_cd
    # A CD of the same kind as the reconstruction's (measured: 10-20 % below it on these states).
    assert 0.3 * a.reconstructed_cd < a.noop_cd < 1.5 * a.reconstructed_cd
    assert np.isnan(h.query("score", ScoreRequest(state=states[0], target=load_target("X"), actions=acts)).noop_cd)
    bad = h.query("score", ScoreRequest(state=states[0], target=load_target("X"), actions=acts,
                                        noop_probes=MAX_NOOP_PROBES + 1))
    assert isinstance(bad, ErrorReply) and "noop_probes" in bad.error
    h.service.stop(h.runner.ctx)
