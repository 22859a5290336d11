"""The oracle (the simulated world scores the candidates), the in-process cell, the demonstration dataset
and the sculpting experiments, at the fast clay fidelity."""
from __future__ import annotations

import json
import logging

import numpy as np
import pytest

from sculptbot.apps.commands import eval_sculpt_report
from sculptbot.interfaces.chamfer import chamfer_scaled
from sculptbot.interfaces import ErrorReply, GroundTruthRequest, PlanRequest, ScoreReply, ScoreRequest, SqueezeRequest, WorldReset
from sculptbot.runtime.service import Harness
from tests.conftest import refused
from services.planner import samplers
from services.planner.planners import load_planner
from services.planner.service import PlannerService
from services.planner.targets import REACHABLE, load_reachable_file, load_target, reachable_floors
from services.world.service import WorldService


@pytest.fixture(scope="module")
def world():
    harness = Harness(WorldService.from_config_dict({"simulate_robot": False, "fidelity": "fast"}))
    yield harness
    harness.service.stop(harness.runner.ctx)


def test_oracle_proposes_both_planners_candidates_from_its_seed():
    oracle = load_planner("oracle")
    assert oracle.scorer == "world/score" and oracle.prefilter == "model/score"
    assert load_planner("geometric").scorer == "model/score"
    options = oracle.resolve_options({"samples": 4, "geometric": 3})
    state, target = load_target("cylinder"), load_target("X")
    a = oracle.propose(state, target, np.random.default_rng(3), options)
    np.testing.assert_array_equal(a, oracle.propose(state, target, np.random.default_rng(3), options))
    assert a.shape == (7, 5) and (a >= samplers.ACTION_LOW).all() and (a <= samplers.ACTION_HIGH).all()
    rng = np.random.default_rng(3)
    np.testing.assert_array_equal(a[:3], samplers.geometric(state, target, rng, 3))  # Algorithm 1's first,
    np.testing.assert_array_equal(a[3:], samplers.random_shooting(rng, 4))            # then random shooting's


def test_oracle_rim_adds_outline_grasps_to_the_pool():
    oracle = load_planner("oracle-rim")
    assert oracle.scorer == "world/score" and oracle.prefilter == "model/score"
    assert oracle.resolve_options(None)["rim"] == 1000
    options = oracle.resolve_options({"samples": 4, "geometric": 3, "rim": 6})
    state, target = load_target("cylinder"), load_target("X")
    a = oracle.propose(state, target, np.random.default_rng(3), options)
    rng = np.random.default_rng(3)
    np.testing.assert_array_equal(a[:3], samplers.geometric(state, target, rng, 3))
    np.testing.assert_array_equal(a[3:9], samplers.rim(state, rng, 6))
    np.testing.assert_array_equal(a[9:], samplers.random_shooting(rng, 4))
    with pytest.raises(ValueError, match="at most 10000"):
        oracle.resolve_options({"rim": 9000})


def test_oracle_extent_adds_squeezes_to_the_target_width_to_the_pool():
    oracle = load_planner("oracle-extent")
    assert oracle.scorer == "world/score" and oracle.prefilter == "model/score"
    assert oracle.resolve_options(None)["extent"] == 300 and oracle.resolve_options(None)["rim"] == 1000
    options = oracle.resolve_options({"samples": 4, "geometric": 3, "rim": 2, "extent": 5})
    state, target = load_target("cylinder"), load_target("square")
    a = oracle.propose(state, target, np.random.default_rng(3), options)
    rng = np.random.default_rng(3)
    np.testing.assert_array_equal(a[:3], samplers.geometric(state, target, rng, 3))
    np.testing.assert_array_equal(a[3:5], samplers.rim(state, rng, 2))
    np.testing.assert_array_equal(a[5:10], samplers.extent(state, target, rng, 5))
    np.testing.assert_array_equal(a[10:], samplers.random_shooting(rng, 4))
    with pytest.raises(ValueError, match="at most 10000"):
        oracle.resolve_options({"extent": 7000})
    options = oracle.resolve_options({"samples": 4, "geometric": 0, "rim": 0, "extent": 2, "widths": 5})
    a = oracle.propose(state, target, np.random.default_rng(3), options)
    rng = np.random.default_rng(3)
    np.testing.assert_array_equal(a[:2], samplers.extent(state, target, rng, 2))
    np.testing.assert_array_equal(a[2:7], samplers.widths(state, target, rng, 5))
    np.testing.assert_array_equal(a[7:], samplers.random_shooting(rng, 4))
    assert load_planner("oracle-ahead").resolve_options(None)["widths"] == 300   # oracle-extent's stays 0
    assert oracle.resolve_options(None)["widths"] == 0


def test_world_score_is_what_executing_the_action_gives_and_leaves_the_clay_alone(world):
    assert world.query("reset", WorldReset()).ok
    target = load_target("line")
    actions = np.array([[0.6, 0.0, 0.2, 0.0, 0.03], [0.59, 0.01, 0.235, 40.0, 0.02]])
    before = world.query("ground_truth", GroundTruthRequest(surface_points=2048)).surface
    reply = world.query("score", ScoreRequest(state=before, target=target, actions=actions))
    assert isinstance(reply, ScoreReply), reply
    np.testing.assert_array_equal(world.query("ground_truth", GroundTruthRequest(surface_points=2048)).surface,
                                  before)  # scoring simulated copies only
    assert reply.current_cd == pytest.approx(chamfer_scaled(before, target))
    assert world.query("squeeze", SqueezeRequest(action=actions[1])).ok
    after = world.query("ground_truth", GroundTruthRequest(surface_points=2048)).surface
    assert reply.cd[1] == chamfer_scaled(after, target)  # bitwise: the lookahead is the world's own physics
    assert reply.cd[0] != reply.cd[1] and reply.best == int(np.argmin(reply.cd))


@pytest.mark.parametrize("actions, match", [
    (np.zeros((0, 5)), "1 <= B"),
    (np.full((65, 5), 0.6), "1 <= B"),
    (np.array([[0.6, 0.0, 0.2, 0.0, 0.3]]), "]]: 1, first at index 0: d=0.3 outside [0.005, 0.05]"),
    (np.array([[0.6, 0.0, np.nan, 0.0, 0.03]]), "finite"),
])
def test_world_score_refuses_bad_batches(world, actions, match):
    reply = world.query("score", ScoreRequest(state=load_target("X"), target=load_target("X"), actions=actions))
    assert isinstance(reply, ErrorReply) and match in reply.error


def test_planner_shortlists_with_the_model_and_lets_the_world_choose(world):
    assert world.query("reset", WorldReset()).ok
    asked = {"model/score": [], "world/score": []}

    def model_score(req):  # a stand-in model that likes grasps near +x
        asked["model/score"].append(req)
        cd = -np.asarray(req.actions)[:, 0]
        return ScoreReply(cd=cd, best=int(np.argmin(cd)), best_cd=float(cd.min()), current_cd=0.0)

    def world_score(req):
        asked["world/score"].append(req)
        return world.query("score", req)

    planner = Harness(PlannerService(PlannerService.Config(planner="oracle", samples=30,
                                                           options={"geometric": 5, "keep": 3})),
                      {"model/score": model_score, "world/score": world_score})
    state = world.query("ground_truth", GroundTruthRequest(surface_points=2048)).surface
    reply = planner.query("plan", PlanRequest(state=state, target=load_target("cylinder"), step=0, seed=1))
    assert reply.planner == "oracle" and reply.candidates == 35, reply
    ranked, simulated = asked["model/score"][0].actions, asked["world/score"][0].actions
    assert len(ranked) == 35 and len(simulated) == 3
    np.testing.assert_array_equal(simulated, ranked[np.argsort(-ranked[:, 0], kind="stable")[:3]])
    assert reply.predicted_cd == pytest.approx(min(world.query("score", asked["world/score"][0]).cd))
    assert reply.baseline_cd == pytest.approx(reply.current_cd)  # the world gives no reconstruction error
    assert any(np.array_equal(reply.action, a) for a in simulated)


def test_world_score_after_a_prefix_is_executing_both_and_can_return_the_clouds(world):
    assert world.query("reset", WorldReset()).ok
    target = load_target("T")
    first, second = np.array([[0.6, 0.0, 0.2, 0.0, 0.03]]), np.array([[0.59, 0.01, 0.21, 60.0, 0.025]])
    before = world.query("ground_truth", GroundTruthRequest(surface_points=2048)).surface
    reply = world.query("score", ScoreRequest(state=before, target=target, actions=second, prefix=first, clouds=True))
    assert isinstance(reply, ScoreReply) and reply.clouds.shape == (1, 2048, 3), reply
    np.testing.assert_array_equal(world.query("ground_truth", GroundTruthRequest(surface_points=2048)).surface,
                                  before)  # the prefix too was simulated on a copy
    assert reply.current_cd == pytest.approx(chamfer_scaled(before, target))   # of the clay now, not after it
    plain = world.query("score", ScoreRequest(state=before, target=target, actions=second))
    assert plain.clouds is None and plain.cd[0] != reply.cd[0]
    for action in (first, second):
        assert world.query("squeeze", SqueezeRequest(action=action[0])).ok
    after = world.query("ground_truth", GroundTruthRequest(surface_points=2048)).surface
    np.testing.assert_array_equal(reply.clouds[0], after)   # bitwise: the world's own physics, grasp by grasp
    assert reply.cd[0] == chamfer_scaled(after, target)
    bad = world.query("score", ScoreRequest(state=before, target=target, actions=second,
                                            prefix=np.array([[0.6, 0.0, 0.2, 0.0, 0.3]])))
    assert isinstance(bad, ErrorReply) and "prefix outside the ranges" in bad.error
    empty = world.query("score", ScoreRequest(state=before, target=target, actions=second, prefix=np.empty((0, 5))))
    assert isinstance(empty, ErrorReply) and "K >= 1" in empty.error


def test_oracle_ahead_values_a_first_grasp_by_the_best_second_grasp_the_world_simulates_after_it(world):
    """The model shortlists, the world simulates the shortlist with its clouds, and from the best outcome the
    model shortlists second grasps that the world simulates after that first grasp (ScoreRequest.prefix)."""
    assert world.query("reset", WorldReset()).ok
    asked = []

    way = load_reachable_file(REACHABLE)["line"]["actions"]   # the stored grasps that make reachable/line
    ranked = []
    span = samplers.ACTION_HIGH - samplers.ACTION_LOW

    def model_score(req):  # a stand-in model that knows the way: it likes grasps near the stored ones
        ranked.append(req)
        near = np.abs((np.asarray(req.actions)[:, None] - way[None]) / span).max(axis=2).min(axis=1)
        return ScoreReply(cd=near, best=int(np.argmin(near)), best_cd=float(near.min()), current_cd=1.0)

    def world_score(req):
        asked.append(req)
        return world.query("score", req)

    options = {"samples": 200, "geometric": 2, "rim": 3, "extent": 2, "widths": 0, "keep": 3, "beam": 1, "next_samples": 200,
               "next_keep": 2}
    planner = Harness(PlannerService(PlannerService.Config(planner="oracle-ahead", options=options)),
                      {"model/score": model_score, "world/score": world_score})
    state = world.query("ground_truth", GroundTruthRequest(surface_points=2048)).surface
    target = load_target("reachable/line")
    reply = planner.query("plan", PlanRequest(state=state, target=target, step=0, seed=1))
    assert reply.planner == "oracle-ahead" and reply.candidates == 207 + 200, reply
    first, second = asked
    assert first.clouds and first.prefix is None and len(first.actions) == 3
    assert second.prefix is not None and len(second.actions) == 2 and not second.clouds
    firsts = world.query("score", first)
    best = int(np.argmin(firsts.cd))
    np.testing.assert_array_equal(second.prefix, first.actions[best:best + 1])   # after the best outcome,
    np.testing.assert_array_equal(ranked[1].state, firsts.clouds[best])           # shortlisted from its cloud
    seconds = world.query("score", second)
    assert reply.current_cd == pytest.approx(firsts.current_cd) == pytest.approx(reply.baseline_cd)
    values = firsts.cd.copy()
    values[best] = min(firsts.cd[best], seconds.cd.min())
    chosen = int(np.argmin(values))
    np.testing.assert_array_equal(reply.action, first.actions[chosen])
    assert reply.predicted_cd == pytest.approx(firsts.cd[chosen])   # its own outcome; its value decides the stop
    assert reply.stop == (not values[chosen] < firsts.current_cd)
    # On the way to the line a second grasp lowers the CD further: the reply's `then` is the best one.
    assert chosen == best and seconds.cd.min() < firsts.cd[best]
    np.testing.assert_array_equal(reply.then, second.actions[int(np.argmin(seconds.cd))][None])
    # The next step simulates the last plan's `then` beside its own shortlist.
    asked.clear()
    follow = np.array([[0.6, 0.01, 0.22, 30.0, 0.02]])
    again = planner.query("plan", PlanRequest(state=state, target=target, step=1, seed=1, then=follow))
    assert again.planner == "oracle-ahead" and len(asked[0].actions) == 4
    np.testing.assert_array_equal(asked[0].actions[3], follow[0])
    # On the budget's last grasp (max_grasps 16) nothing follows: the grasp's own simulated CD decides.
    asked.clear()
    last = planner.query("plan", PlanRequest(state=state, target=target, step=15, seed=1))
    own = world.query("score", asked[0]).cd
    np.testing.assert_array_equal(last.action, asked[0].actions[int(np.argmin(own))])
    assert last.then is None and last.stop == (not own.min() < last.current_cd)
    for bad in (np.array([[0.6, 0.0, 0.2, 0.0, 0.3]]), np.array([[0.6, 0.0, np.nan, 0.0, 0.02]]), np.empty((0, 5))):
        refused = planner.query("plan", PlanRequest(state=state, target=target, step=1, seed=1, then=bad))
        assert isinstance(refused, ErrorReply) and "then must be finite (K, 5) grasps, K >= 1" in refused.error
    with pytest.raises(ValueError, match="beam in 0..keep"):
        load_planner("oracle-ahead").resolve_options({"keep": 2, "beam": 3})


def test_oracle_ahead_retries_fresh_pools_where_nothing_simulated_lowers_the_cd():
    """Stuck, oracle-ahead draws up to `retries` fresh pools before it gives up, and stops drawing at the first
    pool with a grasp that lowers the CD. A stand-in world: every grasp leaves the clay worse until the
    simulation numbered `helps` (1-based)."""
    target = load_target("reachable/line")
    state = load_target("cylinder")

    def run(retries, helps=None):
        asked = []

        def world_score(req):
            asked.append(req)
            cd = np.full(len(req.actions), 2.0)
            if helps is not None and len(asked) == helps:
                cd[0] = 0.5
            clouds = np.repeat(state[None], len(req.actions), axis=0) if req.clouds else None
            return ScoreReply(cd=cd, best=int(np.argmin(cd)), best_cd=float(cd.min()), current_cd=1.0, clouds=clouds)

        def model_score(req):   # it likes the pool's last grasps: random ones, different in every draw
            cd = -np.arange(len(req.actions), dtype=np.float64)
            return ScoreReply(cd=cd, best=int(np.argmin(cd)), best_cd=float(cd.min()), current_cd=1.0)

        options = {"samples": 100, "geometric": 2, "rim": 3, "extent": 2, "widths": 0, "keep": 2, "beam": 1,
                   "next_samples": 50, "next_keep": 2, "retries": retries}
        planner = Harness(PlannerService(PlannerService.Config(planner="oracle-ahead", options=options)),
                          {"model/score": model_score, "world/score": world_score})
        return planner.query("plan", PlanRequest(state=state, target=target, step=0, seed=3)), asked

    reply, asked = run(retries=0)
    assert reply.stop and len(asked) == 2 and reply.candidates == 107 + 50   # one pool: firsts, then seconds
    reply, asked = run(retries=2)
    assert reply.stop and len(asked) == 6 and reply.candidates == 3 * (107 + 50), reply   # three pools, all worse
    firsts = [a.actions for a in asked if a.clouds]
    assert len(firsts) == 3 and not np.array_equal(firsts[0], firsts[1])   # each pool drawn afresh
    reply, asked = run(retries=2, helps=3)   # the second pool's first simulation finds a better grasp
    assert not reply.stop and len(asked) == 4, reply
    np.testing.assert_array_equal(reply.action, asked[2].actions[0])
    assert reply.predicted_cd == 0.5
    reply, asked = run(retries=2, helps=4)   # a second grasp after the second pool's best first one helps
    assert not reply.stop and len(asked) == 4 and asked[3].prefix is not None, reply
    np.testing.assert_array_equal(reply.action, asked[2].actions[0])   # valued by its second grasp,
    np.testing.assert_array_equal(reply.then, asked[3].actions[:1])     # which is the plan's next grasp
    assert reply.predicted_cd == 2.0                                    # its own outcome
    with pytest.raises(ValueError, match="retries must be in 0..8"):
        load_planner("oracle-ahead").resolve_options({"retries": -1})


def test_oracle_cem_refines_the_shortlist_in_the_world_around_its_best_outcomes(world):
    assert world.query("reset", WorldReset()).ok
    asked = []

    def model_score(req):  # a stand-in model that likes narrow grasps
        cd = np.asarray(req.actions)[:, 4].copy()
        return ScoreReply(cd=cd, best=int(np.argmin(cd)), best_cd=float(cd.min()), current_cd=1.0)

    def world_score(req):
        asked.append(req)
        return world.query("score", req)

    options = {"samples": 20, "geometric": 2, "rim": 3, "extent": 2, "keep": 3, "rounds": 2, "per_round": 2,
               "elites": 1, "sigma": 0.02}
    planner = Harness(PlannerService(PlannerService.Config(planner="oracle-cem", options=options)),
                      {"model/score": model_score, "world/score": world_score})
    state = world.query("ground_truth", GroundTruthRequest(surface_points=2048)).surface
    reply = planner.query("plan", PlanRequest(state=state, target=load_target("line"), step=0, seed=1))
    assert reply.planner == "oracle-cem" and reply.candidates == 27 + 4, reply
    assert [len(r.actions) for r in asked] == [3, 2, 2] and all(r.prefix is None for r in asked)
    simulated = np.concatenate([r.actions for r in asked])
    cds = np.concatenate([world.query("score", r).cd for r in asked])
    span = samplers.ACTION_HIGH - samplers.ACTION_LOW
    best_first = simulated[int(np.argmin(cds[:3]))]
    assert (np.abs(asked[1].actions - best_first) < 5 * 0.02 * span).all()   # drawn around the best so far
    np.testing.assert_array_equal(reply.action, simulated[int(np.argmin(cds))])
    assert reply.predicted_cd == pytest.approx(cds.min()) and reply.current_cd == pytest.approx(reply.baseline_cd)
    assert reply.stop == (not cds.min() < reply.current_cd)
    with pytest.raises(ValueError, match="elites must be in 1..keep"):
        load_planner("oracle-cem").resolve_options({"keep": 2, "elites": 3})


def test_local_cell_sculpts_and_eval_and_demo_commands_resume(tmp_path, capsys, caplog):
    """One cell in this process: an episode, then the two commands on tiny settings, each run twice."""
    from sculptbot.apps.cli import main
    from sculptbot.apps.commands import collect_demo, eval_sculpt
    from sculptbot.apps.episode import run_episode
    from sculptbot.apps.local_cell import LocalCell
    caplog.set_level(logging.INFO)
    with LocalCell(fidelity="fast") as cell:
        # no custodian in-process, by design: not said as a state perhaps lost (it was, once per cell)
        assert "no custodian answered" not in caplog.text, caplog.text
        cell.reset()
        first, _ = cell.observe()
        cell.observe()
        cell.reset()
        again, _ = cell.observe()  # the same camera noise after a reset, whatever ran before
        np.testing.assert_array_equal(first.points, again.points)
        with pytest.raises(ValueError, match="unknown options"):
            cell.use_planner("geometric", {"bogus": 1})
        cell.reset()
        cell.use_planner("geometric", {"samples": 4})
        episode = run_episode(cell, load_target("T"), max_grasps=1, seed=0, log=lambda _: None)
        assert episode["steps"][0]["candidates"] == 4 and episode["grasps"] in (0, 1)
        assert episode["initial_cd"] == pytest.approx(chamfer_scaled(episode["start"], load_target("T")))
        if episode["grasps"]:
            assert episode["steps"][0]["executed"] is not None and episode["stop"] == "max_grasps"
        # The jobs the two commands run, on this cell.
        demo = collect_demo.demo_job(cell, {"trajectory": 4, "target": "cone", "seed": 4, "max_grasps": 1,
                                            "samples": 2})
        assert demo["grasps"] == len(demo["transitions"]) <= 1
        for tr in demo["transitions"]:
            assert tr["states"].shape == tr["next_states"].shape == tr["gt_next"].shape == (2048, 3)
            assert tr["target"] == "cone" and tr["trajectory"] == 4
        # The sequence demonstrator replays a reachable target's stored grasps: it reaches that target.
        seq = collect_demo.demo_job(cell, {"trajectory": 7, "target": "reachable/T", "seed": 0, "planner": "sequence",
                                           "jitter": 0.0})
        floor = reachable_floors()["reachable/T"]
        assert seq["grasps"] == len(seq["transitions"]) == 3 and seq["stop"] == "sequence_done"
        assert seq["final_cd"] < 1.5 * floor < 0.3 * seq["initial_cd"]
        assert [tr["step"] for tr in seq["transitions"]] == [0, 1, 2]
        short = collect_demo.demo_job(cell, {"trajectory": 8, "target": "reachable/T", "seed": 0, "planner": "sequence",
                                             "jitter": 0.0, "max_grasps": 2})   # --max-grasps 2: its first two
        assert short["grasps"] == 2 and [tr["step"] for tr in short["transitions"]] == [0, 1]
        run = eval_sculpt.eval_job(cell, {"target": "X", "method": "geometric/default", "seed": 0, "max_grasps": 1,
                                          "oracle_keep": 2})
        assert run["steps"][0]["planner"] == "geometric" and run["result"].shape == (2048, 3)
        run = eval_sculpt.eval_job(cell, {"target": "X", "method": "geometric/default", "seed": 0, "max_grasps": 1,
                                          "oracle_keep": 2, "planner_options": "samples=3"})   # --planner-option
        assert run["steps"][0]["candidates"] == 3
        # The cell asks the model for the CD resolution it was given (eval sculpt --points).
        asked, model = [], cell.models[cell.model_key]
        real = model.query
        model.query = lambda name, req: (asked.append(req.points), real(name, req))[1]
        for points in (2048, 512):
            cell.points = points
            cell.plan(np.asarray(first.points, np.float32), load_target("T"), step=0)
        model.query = real
        assert asked == [2048, 512]
    # The commands: a resumed command runs nothing twice.
    out = tmp_path / "demo.npz"
    args = ["collect", "demo", "--shapes", "cone", "line", "--per-shape", "1", "--max-grasps", "1", "--samples", "2",
            "--fidelity", "fast", "--workers", "2", "--out", str(out)]  # two worker processes, a world each
    assert main(args) == 0
    with np.load(out) as z:
        done = dict(zip(z["finished_trajectory"].tolist(), z["finished_target"].tolist()))
        assert done == {0: "cone", 1: "line"} and set(z["target"]) <= {"cone", "line"}
    assert main(args) == 0
    with np.load(out) as z:
        assert sorted(z["finished_trajectory"].tolist()) == [0, 1]
    report = tmp_path / "report"
    args = ["eval", "sculpt", "--targets", "line", "--methods", "geometric/random-data", "--seeds", "5",
            "--max-grasps", "1", "--fidelity", "fast", "--report", str(report)]
    assert main(args) == 0
    assert main(args) == 0  # resumed: nothing left to run
    runs = [json.loads(line) for line in (report / "runs.jsonl").read_text().splitlines()]
    assert len(runs) == 1 and runs[0]["target"] == "line" and runs[0]["seed"] == 5
    text = (report / "README.md").read_text()
    assert "| line |" in text and "(n=1)" in text and (report / "final_cd_library.png").exists()
    assert 0 <= runs[0]["iou"] <= 1 and runs[0]["height_error_mm"] >= 0 and "Silhouette IoU" in text
    # a user's file as the target: its own rows, under a title that says so
    mine, theirs = tmp_path / "mine.npy", tmp_path / "theirs"
    np.save(mine, load_target("line"))
    theirs.mkdir()
    (theirs / "runs.jsonl").write_text(json.dumps({**runs[0], "target": str(mine)}) + "\n")
    assert main(["eval", "sculpt", "--report-only", "--report", str(theirs)]) == 0
    text = (theirs / "README.md").read_text()
    assert "## Library targets and users' files" in text and f"| {mine} |" in text
    assert eval_sculpt_report._label(str(mine)) == "mine" and eval_sculpt_report._label("reachable/X") == "reachable/X"
    refused(capsys, "holds runs with fidelity",
            ["eval", "sculpt", "--fidelity", "default", "--report", str(report)])  # no mixing in one table
    refused(capsys, "holds runs with max_grasps", ["eval", "sculpt", "--report", str(report)])
    refused(capsys, "holds runs with points",
            ["eval", "sculpt", "--fidelity", "fast", "--max-grasps", "1", "--points", "2048", "--report", str(report)])
    refused(capsys, "holds runs with patience",
            ["eval", "sculpt", "--fidelity", "fast", "--max-grasps", "1", "--patience", "3", "--report", str(report)])
    patient = tmp_path / "patient"   # a folder of runs made with --patience 3 but without --keep-going
    (patient / "clouds").mkdir(parents=True)
    (patient / "runs.jsonl").write_text(json.dumps({**runs[0], "patience": 3}) + "\n")
    refused(capsys, r"holds runs with keep_going \[False\], not True: leave out --keep-going",
            ["eval", "sculpt", "--fidelity", "fast", "--max-grasps", "1", "--patience", "3", "--keep-going",
              "--report", str(patient)])
    refused(capsys, "holds runs with planner_options",
            ["eval", "sculpt", "--methods", "geometric/random-data", "--fidelity", "fast", "--max-grasps", "1",
              "--planner-option", "samples=3", "--report", str(report)])
    refused(capsys, "--planner-option expects KEY=VALUE",
            ["eval", "sculpt", "--planner-option", "samples", "--report", str(report)])
    refused(capsys, r"for geometric/random-data: planner 'geometric': unknown options \['widths'\]",
            ["eval", "sculpt", "--methods", "geometric/random-data", "--planner-option", "widths=3",
              "--report", str(tmp_path / "other")])
    assert runs[0]["points"] == 512 and runs[0]["patience"] == 0 and runs[0]["planner_options"] == ""
    assert runs[0]["keep_going"] is False
    # A run as recorded before --points and --patience existed.
    older = {k: v for k, v in runs[0].items() if k not in ("points", "patience", "planner_options")} | {"seed": 6}
    (report / "runs.jsonl").write_text((report / "runs.jsonl").read_text() + json.dumps(older) + "\n")
    assert {k: eval_sculpt.load_runs(str(report / "runs.jsonl"))["line|geometric/random-data|6"][k]
            for k in ("points", "patience", "planner_options")} == {"points": 512, "patience": 0, "planner_options": ""}
    (report / "runs.jsonl").write_text((report / "runs.jsonl").read_text() + '{"target": "li')  # killed mid-line
    assert eval_sculpt.load_runs(str(report / "runs.jsonl")).keys() == {"line|geometric/random-data|5",
                                                                        "line|geometric/random-data|6"}
    refused(capsys, "found at clay fidelity",
            ["collect", "demo", "--planner", "sequence", "--shapes", "T", "--fidelity", "default",
              "--out", str(tmp_path / "seq.npz")])
    refused(capsys, "none for",
            ["collect", "demo", "--planner", "sequence", "--shapes", "nonesuch", "--fidelity", "fast",
              "--out", str(tmp_path / "seq.npz")])
    refused(capsys, "no weights for nothing",
            ["eval", "sculpt", "--methods", "geometric/nothing", "--max-grasps", "1", "--report", str(report)])
    refused(capsys, r"no weights for half \(.*dynamics_approx.pt\+nope.pt\)",
            ["eval", "sculpt", "--methods", "geometric/half", "--weights",
              f"half={eval_sculpt.WEIGHTS['random-data']}+nope.pt", "--max-grasps", "1", "--report", str(report)])   # an ensemble: every member


def test_an_oracle_method_names_the_model_that_shortlists_for_it():
    from sculptbot.apps.commands.eval_sculpt import parse_method
    assert parse_method("oracle") == ("oracle", "random-data")
    assert parse_method("oracle-extent/random2k-rim-w128") == ("oracle-extent", "random2k-rim-w128")
    assert parse_method("cem-rim/random2k-rim-w128") == ("cem-rim", "random2k-rim-w128")
    with pytest.raises(ValueError, match="expected PLANNER/DATA"):
        parse_method("cem")


def test_sequence_demonstrations_jitter_within_the_action_ranges():
    from sculptbot.apps.commands.collect_demo import JITTER_SD, jittered
    from services.model.dataset import ACTION_HI, ACTION_LO
    stored = load_reachable_file(REACHABLE)["line"]["actions"]
    a = jittered(stored, 1.0, np.random.default_rng([0, 9]))
    np.testing.assert_array_equal(a, jittered(stored, 1.0, np.random.default_rng([0, 9])))   # seeded
    assert a.shape == stored.shape and np.all(a >= ACTION_LO) and np.all(a <= ACTION_HI)
    inside = (stored > ACTION_LO + 4 * JITTER_SD) & (stored < ACTION_HI - 4 * JITTER_SD)
    assert np.all(np.abs(a - stored)[inside] < (4 * JITTER_SD * np.ones_like(stored))[inside])   # small noise
    assert not np.array_equal(a, stored)
    wild = jittered(stored, 100.0, np.random.default_rng(1))                           # clipped, not refused
    assert np.all(wild >= ACTION_LO) and np.all(wild <= ACTION_HI)


def test_which_demonstrations_replay_their_sequence_exactly_follows_the_targets_not_their_spelling():
    """A resume with --shapes "T line T line" --per-shape 1 of a file begun with "T line" --per-shape 2 is the
    same collection; the second pass used to replay the sequences unjittered (duplicates)."""
    from types import SimpleNamespace
    from sculptbot.apps.commands.collect_demo import demo_jobs
    common = dict(first_trajectory=0, seed=0, max_grasps=8, samples=0, stop=None, planner="sequence", jitter=1.0)
    once = demo_jobs(SimpleNamespace(shapes=["T", "line"], **common), None, 4, set())
    twice = demo_jobs(SimpleNamespace(shapes=["T", "line", "T", "line"], **common), None, 4, {0, 1})
    assert [j["jitter"] for j in once] == [0.0, 0.0, 1.0, 1.0]
    assert twice == once[2:]
