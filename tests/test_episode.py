"""The episode loop's own stop rules, on a scripted cell (no bus, no simulator): the observed CD of each capture
is set by the script, so which grasp the episode stops at is known in advance."""
from __future__ import annotations

import numpy as np
import pytest

from sculptbot.apps.episode import run_episode
from sculptbot.interfaces import GraspResult, PlanReply, PointCloud
from sculptbot.interfaces.chamfer import chamfer_scaled

TARGET = np.array([[0.6, 0.0, 0.24]], np.float32)   # one point: a lifted copy's CD is exact
ACTION = np.array([0.6, 0.0, 0.23, 0.0, 0.02])


class ScriptedCell:
    """Observations whose CD to TARGET is the scripted value (the target lifted by the height that gives it);
    a planner that always wants another grasp and never stops by itself."""

    def __init__(self, cds):
        self.cds, self.observations, self.grasps = list(cds), 0, 0

    def observe(self):
        cd = self.cds[min(self.observations, len(self.cds) - 1)]
        self.observations += 1
        # Every point lifted by h: CD-L2 (both ways, scaled frame x10) of a shifted copy is 2 * (10 h)^2.
        pts = TARGET + np.array([0.0, 0.0, np.sqrt(cd / 2) / 10], np.float32)
        return PointCloud(points=pts), {}

    def plan(self, state, target, step, seed=0, then=None):
        return PlanReply(action=ACTION, predicted_cd=0.0, current_cd=1.0, planner="scripted", candidates=1,
                         step=step)

    def grasp(self, action, grasp_id=""):
        self.grasps += 1
        return GraspResult(requested=np.asarray(action), executed=np.asarray(action))


def test_scripted_observations_have_the_scripted_cd():
    cloud, _ = ScriptedCell([0.004]).observe()
    assert chamfer_scaled(cloud.points, TARGET) == pytest.approx(0.004, rel=1e-4)


def test_patience_stops_once_the_observed_cd_stops_falling():
    # 0.010 -> 0.008 -> 0.0065 (gains of 20 %), then three grasps within 2 % of 0.0065: stop before a 4th.
    cds = [0.010, 0.008, 0.0065, 0.0066, 0.0064, 0.0065, 0.001]
    cell = ScriptedCell(cds)
    ep = run_episode(cell, TARGET, max_grasps=16, log=lambda _: None, patience=3)
    assert ep["stop"] == "no_observed_progress" and ep["grasps"] == cell.grasps == 5
    assert ep["final_cd"] == pytest.approx(0.0065, rel=1e-3)
    # Small gains that add up count: 1.5 % a grasp stays under the margin each time, but not for long.
    slow = [0.010 * 0.985 ** k for k in range(20)]
    ep = run_episode(ScriptedCell(slow), TARGET, max_grasps=12, log=lambda _: None, patience=2)
    assert ep["stop"] == "max_grasps" and ep["grasps"] == 12


class DoubtingCell(ScriptedCell):
    """A planner that predicts no gain from the second grasp on (PlanReply.stop, "no_improvement")."""

    def plan(self, state, target, step, seed=0, then=None):
        reply = super().plan(state, target, step, seed, then)
        reply.stop, reply.reason = step >= 1, "no_improvement" if step >= 1 else ""
        return reply


def test_keep_going_makes_the_grasps_the_model_doubts_and_the_observation_stops():
    cds = [0.010, 0.008, 0.006, 0.0045, 0.0046, 0.0045, 0.001]
    ep = run_episode(DoubtingCell(cds), TARGET, max_grasps=16, log=lambda _: None, patience=2)
    assert ep["stop"] == "no_improvement" and ep["grasps"] == 1   # the model's stop, as before
    cell = DoubtingCell(cds)
    ep = run_episode(cell, TARGET, max_grasps=16, log=lambda _: None, patience=2, keep_going=True)
    assert ep["stop"] == "no_observed_progress" and ep["grasps"] == cell.grasps == 5
    assert ep["final_cd"] == pytest.approx(0.0045, rel=1e-3)
    assert [s["stop"] for s in ep["steps"][:5]] == [""] + ["no_improvement"] * 4   # each doubted grasp recorded


def test_keep_going_without_patience_is_refused_by_both_commands(tmp_path, monkeypatch, capsys):
    from sculptbot.apps import episode
    from sculptbot.apps.cli import build_parser, main
    for argv in (["eval", "sculpt", "--keep-going", "--report", str(tmp_path)], ["sculpt", "--target", "X", "--keep-going"]):
        args = build_parser().parse_args(argv)
        with pytest.raises(SystemExit, match="--keep-going needs --patience N"):
            episode.check_episode_args(args, argv[0])
        args = build_parser().parse_args(argv + ["--patience", "2"])
        episode.check_episode_args(args, argv[0])   # with it: accepted
    # Each command checks before it does anything (a check that raised nothing would go on to run it:
    # here the checks are replaced by one that always refuses, so nothing runs either way).
    def refuse(args, command):
        raise SystemExit(f"{command}: checked")
    monkeypatch.setattr("sculptbot.apps.commands.sculpt.check_episode_args", refuse)
    monkeypatch.setattr("sculptbot.apps.commands.eval_sculpt.check_episode_args", refuse)
    for argv, command in ((["eval", "sculpt", "--report", str(tmp_path)], "eval sculpt"), (["sculpt", "--target", "X"], "sculpt")):
        assert main(argv) == 2   # the command's refusal, as one usage line (sculptbot/apps/cli.py)
        assert capsys.readouterr().err == f"sculptbot {command}: error: checked\n"


def test_a_stop_by_the_model_hints_at_letting_the_observation_decide():
    from sculptbot.apps.episode import stop_hint
    assert "--keep-going --patience 2" in stop_hint("no_improvement", keep_going=False)
    assert stop_hint("no_improvement", keep_going=True) is None          # already going on
    assert stop_hint("max_grasps", keep_going=False) is None
    assert stop_hint("no_observed_progress", keep_going=False) is None   # the observation ended it already


def test_an_episode_refuses_a_budget_it_cannot_number_before_it_observes():
    cell = ScriptedCell([0.01])
    for budget, patience in ((0, 0), (-1, 0), (1001, 0), (4, -1)):
        with pytest.raises(ValueError, match=r"max_grasps in 1..1000 and patience >= 0"):
            run_episode(cell, TARGET, max_grasps=budget, log=lambda _: None, patience=patience)
    assert cell.observations == 0


def test_without_patience_only_the_budget_or_the_planner_stops():
    cell = ScriptedCell([0.005] * 10)
    ep = run_episode(cell, TARGET, max_grasps=6, log=lambda _: None)
    assert ep["stop"] == "max_grasps" and ep["grasps"] == cell.grasps == 6


def test_the_plans_next_grasp_goes_to_the_next_plan_and_not_past_a_failed_grasp():
    """PlanReply.then of one step is PlanRequest.then of the next, once its grasp is made; a grasp that did not
    complete leaves a clay the plan did not foresee, so the step is planned again without it."""

    class PlanningAhead(ScriptedCell):
        def __init__(self):
            super().__init__([0.005] * 10)
            self.sent, self.fail_next = [], False

        def plan(self, state, target, step, seed=0, then=None):
            self.sent.append((step, None if then is None else np.asarray(then).tolist()))
            follow = ACTION.copy()
            follow[0] += 0.001 * step
            return PlanReply(action=ACTION, predicted_cd=0.0, current_cd=1.0, planner="ahead", candidates=1,
                             step=step, then=follow[None])

        def grasp(self, action, grasp_id=""):
            if grasp_id.endswith(":1:0"):   # step 1's first try faults
                return GraspResult(requested=np.asarray(action), executed=np.asarray(action), ok=False,
                                   status="fault", error="scripted fault")
            return super().grasp(action, grasp_id)

    cell = PlanningAhead()
    ep = run_episode(cell, TARGET, max_grasps=3, log=lambda _: None)
    planned = [(ACTION + [0.001 * k, 0, 0, 0, 0]).tolist() for k in range(3)]
    assert cell.sent == [(0, None), (1, [planned[0]]), (1, None), (2, [planned[1]])]
    assert ep["grasps"] == 3 and [s["sent_then"] for s in ep["steps"][:3]] == [None, None, [planned[1]]]
    assert ep["steps"][2]["then"] == [planned[2]]


class InterruptedCell(ScriptedCell):
    """Ctrl-C arrives during the third grasp."""

    def grasp(self, action, grasp_id=""):
        if self.grasps == 2:
            raise KeyboardInterrupt
        return super().grasp(action, grasp_id)


def test_an_interrupted_episode_carries_what_it_did_and_sculpt_keeps_it(tmp_path, capsys):
    """Ctrl-C or SIGTERM mid-`sculpt` left no PNG and no log: the grasps made were known only to the
    recording, and nothing said the clay could be sculpted on from where it was."""
    with pytest.raises(KeyboardInterrupt) as interrupted:
        run_episode(InterruptedCell([0.010, 0.008, 0.006, 0.005]), TARGET, max_grasps=16, log=lambda _: None)
    so_far = interrupted.value.episode_so_far
    assert so_far["stop"] == "interrupted (KeyboardInterrupt)" and so_far["grasps"] == 2
    assert so_far["final_cd"] == pytest.approx(0.006, rel=1e-3)   # the clay as last observed
    assert [s["executed"] is not None for s in so_far["steps"]] == [True, True, False]
    assert so_far["grasp_under_way"] == ACTION.tolist()   # the third, sent and not answered

    import argparse
    import json
    from sculptbot.apps.commands.sculpt import _keep_interrupted
    args = argparse.Namespace(target="line", patience=0, keep_going=False, launch=None)
    png, log = tmp_path / "s.png", tmp_path / "s.json"
    _keep_interrupted(args, "line", TARGET, so_far, str(png), str(log), world_live=True)
    err = capsys.readouterr().err
    assert png.stat().st_size > 0 and json.loads(log.read_text())["stop"] == "interrupted (KeyboardInterrupt)"
    assert "interrupted (KeyboardInterrupt) after 2 grasps" in err and "--target line --no-reset" in err
    _keep_interrupted(argparse.Namespace(**{**vars(args), "launch": "launch/sim.yaml"}), "line", TARGET, so_far,
                      str(png), str(log), world_live=True)
    assert "--no-reset" not in capsys.readouterr().err   # a cell it launched stops with it: nothing to go on from
    _keep_interrupted(args, "line", TARGET, so_far, str(png), str(log), world_live=False)
    assert "--no-reset" not in capsys.readouterr().err   # the cell went away (killed): it took the clay with it
    assert "error" not in so_far and "error" not in json.loads(log.read_text())   # a Ctrl-C is no failure


class FailingCell(ScriptedCell):
    """Something fails between the second and third grasp (here: the run's recording cannot go on)."""

    def grasp(self, action, grasp_id=""):
        if self.grasps == 2:
            raise RuntimeError("the run cannot be recorded any more: a new recorder did not start")
        return super().grasp(action, grasp_id)


def test_a_failed_episode_says_why_in_its_log_not_only_its_kind(tmp_path, capsys):
    """"interrupted (RuntimeError)" in the log named no cause: the reason was only in the terminal's
    scrollback."""
    import argparse
    import json
    from sculptbot.apps.commands.sculpt import _keep_interrupted
    with pytest.raises(RuntimeError) as failed:
        run_episode(FailingCell([0.010, 0.008, 0.006, 0.005]), TARGET, max_grasps=16, log=lambda _: None)
    so_far = failed.value.episode_so_far
    assert so_far["stop"] == "interrupted (RuntimeError)"
    assert so_far["error"] == "the run cannot be recorded any more: a new recorder did not start"
    png, log = tmp_path / "s.png", tmp_path / "s.json"
    _keep_interrupted(argparse.Namespace(target="line", patience=0, keep_going=False, launch=None), "line", TARGET,
                      so_far, str(png), str(log), world_live=False)
    assert json.loads(log.read_text())["error"] == so_far["error"]
    assert "interrupted (RuntimeError) after 2 grasps: the run cannot be recorded" in capsys.readouterr().err


class InterruptedWhileObservingCell(ScriptedCell):
    """Ctrl-C arrives while the clay is observed after the second grasp."""

    def observe(self):
        if self.grasps == 2:
            raise KeyboardInterrupt
        return super().observe()


def test_a_grasp_made_counts_when_the_observation_after_it_is_interrupted():
    """The grasp was counted only once observed, and the kept episode's result and final CD could disagree."""
    cell = InterruptedWhileObservingCell([0.010, 0.008, 0.006])
    with pytest.raises(KeyboardInterrupt) as interrupted:
        run_episode(cell, TARGET, max_grasps=16, log=lambda _: None)
    so_far = interrupted.value.episode_so_far
    assert so_far["grasps"] == cell.grasps == 2
    assert so_far["final_cd"] == pytest.approx(chamfer_scaled(so_far["result"], TARGET))   # the clay last seen
    assert so_far["final_cd"] == pytest.approx(0.008, rel=1e-3)
    assert "grasp_under_way" not in so_far   # the grasp was answered: none is under way


class FaultyArmCell(ScriptedCell):
    """The first grasp fails with the clay touched (the fingers were closing: not made), the second fails
    after the squeeze (made: ok, with its error), the rest are clean."""

    def grasp(self, action, grasp_id=""):
        self.grasps += 1
        if self.grasps == 1:
            return GraspResult(requested=np.asarray(action), executed=np.full(5, np.nan), ok=False, status="failed",
                               error="robot error during 'close': reflex; recovered")
        if self.grasps == 2:
            return GraspResult(requested=np.asarray(action), executed=np.asarray(action), status="failed_after_squeeze",
                               error="robot error during 'lift': UDP timeout; recovered; the squeeze was made before it")
        return super().grasp(action, grasp_id)


def test_a_failed_first_grasp_keeps_the_start_cd_and_a_grasp_that_failed_after_its_squeeze_counts():
    """The start CD is the start's, not the observation after a first grasp that failed (its clay may have
    changed); a grasp whose robot error came after the fingers closed is made, and its error said."""
    lines = []
    cell = FaultyArmCell([0.010, 0.009, 0.007, 0.005])
    ep = run_episode(cell, TARGET, max_grasps=2, log=lines.append)
    assert ep["initial_cd"] == pytest.approx(0.010, rel=1e-3)   # not the re-planned step's 0.009
    assert ep["grasps"] == 2 and len(ep["failed_grasps"]) == 1 and "'close'" in ep["failed_grasps"][0]
    assert ep["steps"][0]["error"].startswith("robot error during 'lift'")
    assert any("the grasp squeezed the clay, then: robot error during 'lift'" in line for line in lines), lines


def test_a_planner_changed_mid_episode_is_said_in_the_log_and_kept_per_step():
    """`sculptbot planner use` from another terminal swaps the planner between two steps: the episode's log says
    which planner and options planned from which step on, and each step's entry keeps its options."""
    class SwappedCell(ScriptedCell):
        def plan(self, state, target, step, seed=0, then=None):
            planner, options = ("random", {"samples": 2500}) if step < 2 else ("cem-rim", {"widths": 150})
            return PlanReply(action=ACTION, predicted_cd=0.0, current_cd=1.0, planner=planner, options=options,
                             candidates=1, step=step)
    lines = []
    ep = run_episode(SwappedCell([0.010, 0.009, 0.008, 0.007, 0.006]), TARGET, max_grasps=4, log=lines.append)
    said = [line for line in lines if "planning with" in line]
    assert said == ["step 0: planning with random (samples=2500)",
                    "step 2: planning with cem-rim (widths=150), until now random"]
    assert [s.get("planner_options") for s in ep["steps"][:4]] == [{"samples": 2500}] * 2 + [{"widths": 150}] * 2
