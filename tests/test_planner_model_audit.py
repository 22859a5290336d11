"""Bad requests and faults a sculpting run meets at the planner and the model (helper audit): each bad request
refused with its kind and what was wrong while the service keeps serving, no NaN grasp ever replied, a model
that is down named and then used once it is back, and `planner use` sent twice at once answered truly."""
from __future__ import annotations

import threading
import time

import msgpack
import numpy as np
import pytest
import torch

from sculptbot.interfaces import ErrorReply, PlannerChoice, PlanReply, PlanRequest, PredictReply
from sculptbot.runtime.messages import Header, encode
from sculptbot.runtime.service import Harness
from services.planner import targets
from services.planner.planners import Searched
from services.planner.service import PREDICT_BATCH, PlannerService
from tests.test_planner import FakeModel, cylinder, pinched
from tests.test_recorder import wait_live

GRASP = [0.6, 0.0, 0.22, 0.0, 0.02]


def harness(config=None, responders=None):
    model = FakeModel()
    return Harness(PlannerService(PlannerService.Config(**(config or {}))),
                   {"model/score": model, **(responders or {})}), model


def with_nan(cloud, value=np.nan):
    out = cloud.copy()
    out[3] = value
    return out


def raw_plan(**body):
    """A PlanRequest payload with fields the dataclass would not let a client build (the codec must refuse)."""
    obj = msgpack.unpackb(encode(PlanRequest(state=S, target=T)), raw=False)
    obj["body"].update(body)
    return msgpack.packb(obj, use_bin_type=True)


def nd(array):
    array = np.ascontiguousarray(array)
    return {"__nd__": str(array.dtype), "shape": list(array.shape), "data": array.tobytes()}


S, T = cylinder(), pinched(cylinder())
BAD_PLANS = {
    "NaN state": (PlanRequest(state=with_nan(S), target=T), "state contains NaN or inf"),
    "inf target": (PlanRequest(state=S, target=with_nan(T, np.inf)), "target contains NaN or inf"),
    "empty target": (PlanRequest(state=S, target=np.zeros((0, 3), np.float32)), "target has 0 points"),
    "one-point state": (PlanRequest(state=S[:1], target=T), "state has 1 points; needs at least 64"),
    "then out of range": (PlanRequest(state=S, target=T, then=np.array([[0.9, 0, 0.22, 0, 0.02]])),
                          "then must be finite (K, 5) grasps"),
    "then NaN": (PlanRequest(state=S, target=T, then=np.array([[np.nan, 0, 0.22, 0, 0.02]])), "then must be finite"),
    "then empty": (PlanRequest(state=S, target=T, then=np.zeros((0, 5))), "K >= 1"),
    # the codec's limits, before the handler
    "(N, 2) state": (raw_plan(state=nd(S[:, :2])), "expected shape (None, 3), got (2048, 2)"),
    "10^6 points": (raw_plan(state=nd(np.zeros((10**6, 3), np.float32))), "above the limit (100000, 3)"),
    "seed -1": (raw_plan(seed=-1), "seed: -1 outside the limits [0, 4294967295]"),
    "seed 2^32": (raw_plan(seed=2**32), "outside the limits"),
    "then (1, 4)": (raw_plan(then=nd(np.zeros((1, 4)))), "expected shape (None, 5), got (1, 4)"),
    "then of 9 grasps": (raw_plan(then=nd(np.tile(GRASP, (9, 1)))), "above the limit (8, 5)"),
}


@pytest.mark.parametrize("what", BAD_PLANS)
def test_a_bad_plan_request_is_refused_naming_what_and_the_planner_keeps_planning(what):
    h, model = harness()
    req, said = BAD_PLANS[what]
    reply = h.query_raw("plan", req) if isinstance(req, bytes) else h.query("plan", req)
    assert isinstance(reply, ErrorReply) and reply.kind == "bad_request" and said in reply.error, (what, reply)
    assert not model.calls   # refused before anything was scored
    good = h.query("plan", PlanRequest(state=S, target=T))
    assert isinstance(good, PlanReply) and np.isfinite(good.action).all()


def test_a_null_option_in_a_choice_is_refused_and_the_old_planner_kept():
    """{"samples": null} from a client other than the CLI (which refuses it) kept the default without a word."""
    h, _ = harness({"planner": "random", "samples": 40})
    h.send("use", PlannerChoice(planner="random", options={"samples": None}))
    details = h.service.health()[1]
    assert details["options"] == {"samples": 40} and "null is no value" in details["rejected"], details


class NaNSearch:
    """A third-party searching planner with a bug: NaN in its best action."""
    name, defaults, continues = "nan-search", {}, False

    def min_gain(self, baseline_cd, options):
        return 0.0

    def search(self, state, target, rng, options, model):
        reply = model.score(state, np.array([GRASP, GRASP]))
        return Searched(actions=np.array([[np.nan, 0, 0.22, 0, 0.02], GRASP]), cd=np.asarray(reply.cd),
                        value=np.array([-1.0, 0.0]), baseline_cd=1.0, scored=2)


def test_a_search_that_returns_nan_actions_fails_the_plan_and_never_replies_them():
    """Before: argmin picked the NaN grasp (clipping keeps NaN) and the plan replied it."""
    h, _ = harness()
    h.service.planner = NaNSearch()
    reply = h.query("plan", PlanRequest(state=S, target=T))
    assert isinstance(reply, ErrorReply) and reply.kind == "failed" and "NaN or infinite actions" in reply.error, reply


def test_a_predict_beyond_the_models_batch_goes_in_parts():
    """cem-rim's outline band holds up to `rerank` grasps: 1184 of them were asked of model/predict at once,
    and every plan failed at the model's 512 after all its scoring."""
    model, target, sizes = FakeModel(), targets.load_target("T"), []

    def predict(req):
        sizes.append(len(req.actions))
        if len(req.actions) > PREDICT_BATCH:
            return ErrorReply(error=f"{len(req.actions)} actions: at most {PREDICT_BATCH} per query", kind="bad_request")
        clouds = model.snapped(np.asarray(req.state, np.float64), target, req.actions).astype(np.float32)
        return PredictReply(clouds=clouds, centroids=np.zeros((len(clouds), 64, 3), np.float32))
    opts = {"samples": 2000, "initial": 2000, "iterations": 0, "rim": 400, "rerank": 2000, "views": 1,
            "outline_band": 1.0, "widths": 0}
    h = Harness(PlannerService(PlannerService.Config(planner="cem-rim", options=opts)),
                {"model/score": model, "model/predict": predict})
    reply = h.query("plan", PlanRequest(state=S, target=target))
    assert isinstance(reply, PlanReply), reply
    assert len(sizes) > 1 and max(sizes) <= PREDICT_BATCH, sizes


# ------------------------------------------------------------------------------------------- model weights

def test_weights_that_are_a_folder_or_carry_a_foreign_meta_are_named(tmp_path):
    from services.model.configs import DEFAULT_WEIGHTS
    from services.model.dynamics import load_model
    from services.model.service import ModelService
    (tmp_path / "w.pt").mkdir()
    with pytest.raises(ValueError, match=r"model weights '.*w\.pt': no such file \(.*w\.pt is a folder\)"):
        ModelService.check_config({"weights": str(tmp_path / "w.pt")})
    good = torch.load(DEFAULT_WEIGHTS, map_location="cpu", weights_only=False)
    torch.save({**good, "meta": "from elsewhere"}, tmp_path / "meta.pt")
    # was: "dictionary update sequence element #0 has length 1; 2 is required", naming no file
    with pytest.raises(ValueError, match=rf"model weights {tmp_path / 'meta.pt'}: .*its meta is a str"):
        load_model(tmp_path / "meta.pt")


# ------------------------------------------------------------------------------------------------ the bus

def serve(svc, cfg):
    from sculptbot.runtime.live import run_live
    stop = threading.Event()
    th = threading.Thread(target=run_live, args=(svc, cfg, stop, False), daemon=True)
    th.start()
    return stop, th


def test_a_plan_while_the_model_is_down_is_named_unavailable_and_planned_once_it_is_back(router):
    from sculptbot.runtime.bus import Bus, QueryError
    from sculptbot.interfaces.topics import PLANNER_PLAN
    from services.model.service import ModelService
    running = [serve(PlannerService(PlannerService.Config(planner="random", samples=20)), router)]
    try:
        wait_live(router, "planner", timeout=60)
        with Bus(router) as bus:
            with pytest.raises(QueryError) as down:
                bus.query(PLANNER_PLAN, PlanRequest(state=S, target=T), timeout=60)
            # the kind a sculpt run's Cell rides out (sculptbot/apps/cell.py RETRY_KINDS), and what is missing
            assert down.value.kind == "unavailable" and "model/score failed" in str(down.value), down.value
            running.append(serve(ModelService(), router))
            wait_live(router, "model", timeout=60)
            reply = bus.query(PLANNER_PLAN, PlanRequest(state=S, target=T), timeout=60)
            assert isinstance(reply, PlanReply) and np.isfinite(reply.action).all() and reply.candidates == 20
    finally:
        for stop, th in running:
            stop.set()
        for stop, th in running:
            th.join(10)


class Overtaken(PlannerService):
    """A planner that, right after the CLI's choice, handles another one before its next heartbeat (as a
    second `planner use` sent at the same moment is)."""
    follow: PlannerChoice | None = None

    def use(self, ctx, msg, restored=False):
        super().use(ctx, msg, restored)
        if not restored and msg.header.source != "other" and self.follow is not None:
            super().use(ctx, self.follow.with_header(Header("other", 1, 0)))


@pytest.mark.parametrize("follow, rc, said", [
    (PlannerChoice(planner="geometric"), 1, "took 'random', then a later choice replaced it: it now uses geometric"),
    (PlannerChoice(planner="random", options={"samples": 40}), 0, "now uses random with {'samples': 40}")])
def test_planner_use_answered_truly_when_another_choice_follows_before_the_heartbeat(router, capsys, follow, rc,
                                                                                        said):
    """Two `planner use` at once: the one handled first never saw its id in a heartbeat (beats are 1 s apart,
    only the last choice was named) and failed saying the planner was busy with a plan."""
    from sculptbot.apps.cli import main
    svc = Overtaken()
    svc.follow, svc.heartbeat_period_s = follow, 0.2
    stop, th = serve(svc, router)
    try:
        wait_live(router, "planner", timeout=60)
        t0 = time.monotonic()
        assert main(["planner", "use", "random", "--set", "samples=40", "--wait", "20", *router.to_args()]) == rc
        out = capsys.readouterr()
        assert said in (out.err if rc else out.out) and time.monotonic() - t0 < 15, out
        assert "busy" not in out.err
    finally:
        stop.set()
        th.join(10)


@pytest.mark.parametrize("args, said", [
    (["x" * 80], "cannot be sent: sculptbot.PlannerChoice.planner: 80 characters, above the limit of 64"),
    (["not-here", "--set", "k=" + "a" * 5000], "options: 5006 bytes encoded, above the limit of 4096"),
    (["not-here", "--set", f"k={10**30}"], "a number among its options is beyond 64 bits"),
    (["random", "--set", "samples=" + "9" * 5000], "--set samples: '99999999999999999999'... (5000 characters) is not")])
def test_planner_use_refuses_a_choice_no_planner_could_decode_before_sending_it(capsys, args, said):
    """Sent, the planner logged it as malformed and could not name it as refused: the command waited out
    --wait and said the planner was busy with a plan."""
    from sculptbot.apps.cli import main
    assert main(["planner", "use", *args, "--robot", "h17-nobody", "--connect", "tcp/127.0.0.1:9"]) == 2
    err = capsys.readouterr().err
    assert said in err and err.splitlines()[-1].startswith("sculptbot planner"), err
