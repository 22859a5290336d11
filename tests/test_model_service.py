"""The model service: predict and score queryables, determinism, one encoding per query, and error replies for
bad input. Runs on a small untrained model (its numbers mean nothing; the plumbing and maths are checked)."""
from __future__ import annotations

import msgpack
import numpy as np
import pytest
import torch

from sculptbot.runtime.messages import encode
from sculptbot.interfaces import ErrorReply, PredictReply, PredictRequest, ScoreReply, ScoreRequest
from sculptbot.runtime.service import Harness, load_service_class
from services.model.dvae import DiscreteVAE
from services.model.dynamics import DynamicsModel, cd_to_target, save_model, to_scaled
from services.model.service import ModelService
from services.model.dataset import random_actions as ds_random_actions
from tests.test_dynamics import cylinder, squeeze_points

A0 = [0.6, 0.0, 0.23, 0.0, 0.03]
A1 = [0.595, 0.005, 0.235, 45.0, 0.02]
A2 = [0.62, -0.03, 0.25, -90.0, 0.05]


@pytest.fixture(scope="module")
def harness(tmp_path_factory):
    torch.manual_seed(0)
    model = DynamicsModel(DiscreteVAE.from_preset("cpu").eval())
    for p in model.predictor.head[2].parameters():     # a non-identity predictor: actions matter
        torch.nn.init.normal_(p, std=0.01)
    path = tmp_path_factory.mktemp("model") / "dyn.pt"
    save_model(model, path, train_transitions=0, dataset="none")
    svc = ModelService(ModelService.Config(weights=str(path), chunk=2))
    return Harness(svc)


@pytest.fixture(scope="module")
def clouds():
    rng = np.random.default_rng(0)
    state = cylinder(rng)
    return state, squeeze_points(state, np.array(A0))


def test_registered_as_kind_model():
    assert load_service_class("model") is ModelService
    svc = ModelService()
    assert {n: e.topic for n, e in svc.queryables.items()} == {"predict": "model/predict", "score": "model/score"}


def test_predict_shapes_determinism_and_batch_independence(harness, clouds):
    state, _ = clouds
    acts = np.array([A0, A1, A2])
    r1 = harness.query("predict", PredictRequest(state=state, actions=acts))
    r2 = harness.query("predict", PredictRequest(state=state, actions=acts))
    assert isinstance(r1, PredictReply) and r1.clouds.shape == (3, 2048, 3) and r1.centroids.shape == (3, 64, 3)
    assert r1.clouds.tobytes() == r2.clouds.tobytes()
    one = harness.query("predict", PredictRequest(state=state, actions=acts[1:2]))
    np.testing.assert_allclose(one.clouds[0], r1.clouds[1], atol=1e-5)
    assert not np.allclose(r1.clouds[0], r1.clouds[1])
    # The predicted clay stays where the clay is (robot frame): within a few cm of the stage.
    assert np.abs(r1.clouds[..., :2] - [0.6, 0.0]).max() < 0.1


def test_score_matches_predict_and_encodes_once(harness, clouds, monkeypatch):
    state, target = clouds
    acts = np.array([A0, A1, A2, A1])
    calls = []
    model = harness.service.model
    real = model.encode_state
    monkeypatch.setattr(model, "encode_state", lambda c: (calls.append(1), real(c))[1])
    rep = harness.query("score", ScoreRequest(state=state, target=target, actions=acts, points=2048))
    assert calls == [1]                                       # 4 actions in chunks of 2, one encoding
    assert isinstance(rep, ScoreReply) and rep.cd.shape == (4,) and rep.points == 2048
    assert rep.best == int(np.argmin(rep.cd)) and rep.best_cd == rep.cd.min()
    assert rep.cd[1] == rep.cd[3]                             # same action, same score
    pred = harness.query("predict", PredictRequest(state=state, actions=acts)).clouds
    want = cd_to_target(to_scaled(torch.from_numpy(pred.copy())), to_scaled(torch.from_numpy(target)))
    np.testing.assert_allclose(rep.cd, want.numpy(), rtol=1e-4)
    cur = cd_to_target(to_scaled(torch.from_numpy(state)).unsqueeze(0), to_scaled(torch.from_numpy(target)))
    assert rep.current_cd == pytest.approx(float(cur[0]), rel=1e-5)
    # reconstructed_cd: the tokenizer's own reconstruction of the state (the "do nothing" prediction).
    code = real(torch.from_numpy(state))
    u = (torch.from_numpy(state) - code["c"][0]) / code["r"][0]
    rec = model.tokenizer.reconstruct(u.unsqueeze(0)) * code["r"] + code["c"]
    want_rec = cd_to_target(to_scaled(rec), to_scaled(torch.from_numpy(target)))
    assert rep.reconstructed_cd == pytest.approx(float(want_rec[0]), rel=1e-4)
    assert "scaled" in rep.frame and "pytorch3d" in rep.variant


def test_score_at_lower_resolution_is_close_and_deterministic(harness, clouds):
    state, target = clouds
    acts = np.array([A0, A1, A2])
    full = harness.query("score", ScoreRequest(state=state, target=target, actions=acts, points=2048))
    fast = harness.query("score", ScoreRequest(state=state, target=target, actions=acts, points=512))
    again = harness.query("score", ScoreRequest(state=state, target=target, actions=acts, points=512))
    assert fast.points == 512 and fast.cd.tobytes() == again.cd.tobytes()
    assert np.all(fast.cd >= full.cd * 0.5) and np.all(fast.cd <= full.cd * 4 + 1e-3)



def test_worker_threads_give_the_same_replies(harness, clouds):
    """threads: 3 scores and predicts the chunks side by side on worker threads; every reply is bytewise the
    one a single thread gives (each chunk's arithmetic is the same), in the request's order."""
    state, target = clouds
    rng = np.random.default_rng(5)
    acts = np.concatenate([[A0, A1, A2], ds_random_actions(rng, 8)])      # 11 actions, chunks of 2
    workers = Harness(ModelService(ModelService.Config(weights=harness.service.config.weights, chunk=2,
                                                       threads=3)))
    assert workers.service.pool is not None and workers.service.pool._max_workers == 3
    for points in (512, 2048):
        req = ScoreRequest(state=state, target=target, actions=acts, points=points)
        one, many = harness.query("score", req), workers.query("score", req)
        assert isinstance(many, ScoreReply) and many.cd.tobytes() == one.cd.tobytes() and many.best == one.best
    req = PredictRequest(state=state, actions=acts)
    one, many = harness.query("predict", req), workers.query("predict", req)
    assert many.clouds.tobytes() == one.clouds.tobytes() and many.centroids.tobytes() == one.centroids.tobytes()
    workers.service.stop(None)
    assert workers.service.pool is None
    for key in ("threads", "chunk"):   # refused where the config is built: `up --dry-run` sees it too
        with pytest.raises(ValueError, match=f"model: config {key} must be at least 1, got 0"):
            ModelService.from_config_dict({"weights": harness.service.config.weights, key: 0})


def test_weights_name_a_path_or_a_shipped_file(tmp_path, monkeypatch):
    """A launch file names shipped weights by file name, whatever the working directory, and a file of that
    name there does not shadow them; any other name is a path, taken as given; a name that is neither is
    refused, naming it (and, for a bare name, the shipped files)."""
    from services.model.configs import DEFAULT_WEIGHTS, WEIGHTS_DIR, resolve_weights
    monkeypatch.chdir(tmp_path)
    assert resolve_weights("") == DEFAULT_WEIGHTS
    for name in ("dynamics_rim_w96.pt", "dynamics_rim_w128.pt"):   # launch/sim.yaml names the second
        assert resolve_weights(name) == WEIGHTS_DIR / name
    (tmp_path / "dynamics_rim_w128.pt").write_bytes(b"")
    assert resolve_weights("dynamics_rim_w128.pt") == WEIGHTS_DIR / "dynamics_rim_w128.pt"
    assert resolve_weights("./dynamics_rim_w128.pt") == tmp_path.resolve() / "dynamics_rim_w128.pt"
    (tmp_path / "mine.pt").write_bytes(b"")
    assert resolve_weights("mine.pt") == tmp_path.resolve() / "mine.pt"
    with pytest.raises(FileNotFoundError, match=r"'dynamics_nope.pt'.*shipped: .*dynamics_approx.pt"):
        resolve_weights("dynamics_nope.pt")
    (tmp_path / "folder.pt").mkdir()
    with pytest.raises(FileNotFoundError, match="'folder.pt': no such file"):
        resolve_weights("folder.pt")            # a directory is not a weights file
    with pytest.raises(FileNotFoundError, match=r"'elsewhere/dynamics_rim_w96.pt': no such file$"):
        resolve_weights("elsewhere/dynamics_rim_w96.pt")   # a path is not looked up among the shipped files


def test_an_ensemble_scores_the_mean_of_its_members(harness, clouds, tmp_path):
    """weights "a.pt+b.pt": every CD of a score is the mean of the two members' own, action by action; the
    state's own figures are the tokenizer's, the same; predict gives the first member's clouds. Members on
    another tokenizer, or an empty name, are refused by name."""
    state, target = clouds
    torch.manual_seed(1)
    other = DynamicsModel(harness.service.model.tokenizer)
    for p in other.predictor.head[2].parameters():
        torch.nn.init.normal_(p, std=0.01)
    second = tmp_path / "second.pt"
    save_model(other, second, train_transitions=0, dataset="none")
    b = Harness(ModelService(ModelService.Config(weights=str(second), chunk=2)))
    both = Harness(ModelService(ModelService.Config(weights=f"{harness.service.config.weights}+{second}", chunk=2)))
    assert both.service.model_name.startswith("mean of 2: ")
    acts = np.array([A0, A1, A2, A0])
    req = ScoreRequest(state=state, target=target, actions=acts, views=np.array([0.0, 90.0]))
    ra, rb, mean = (h.query("score", req) for h in (harness, b, both))
    assert np.abs(ra.cd - rb.cd).max() > 1e-4                           # the members disagree
    np.testing.assert_allclose(mean.cd, (ra.cd + rb.cd) / 2, rtol=1e-5)
    assert mean.best == int(np.argmin(mean.cd))
    assert mean.current_cd == ra.current_cd and mean.reconstructed_cd == pytest.approx(ra.reconstructed_cd)
    pa, pm = (h.query("predict", PredictRequest(state=state, actions=acts)) for h in (harness, both))
    assert pm.clouds.tobytes() == pa.clouds.tobytes()
    foreign = DynamicsModel(DiscreteVAE.from_preset("cpu").eval())     # freshly initialised: another tokenizer
    save_model(foreign, tmp_path / "foreign.pt")
    with pytest.raises(ValueError, match="foreign.pt was trained on another tokenizer"):
        Harness(ModelService(ModelService.Config(weights=f"{second}+{tmp_path / 'foreign.pt'}")))
    with pytest.raises(ValueError, match="an empty name between"):
        Harness(ModelService(ModelService.Config(weights=f"{second}+")))


def test_views_score_the_problem_turned_about_the_stage_axis(harness, clouds):
    """views=[a]: the reply the model gives the state, target and actions turned by a, sent as they are;
    several views: the mean of each view's reply; views=[0] and None: the request as sent."""
    from sculptbot.interfaces.action import turn_actions, turn_points
    state, target = clouds
    acts = np.array([A0, A1, A2])
    plain = harness.query("score", ScoreRequest(state=state, target=target, actions=acts, noop_probes=16))
    zero = harness.query("score", ScoreRequest(state=state, target=target, actions=acts, noop_probes=16,
                                               views=np.array([0.0])))
    assert zero.cd.tobytes() == plain.cd.tobytes() and zero.noop_cd == plain.noop_cd
    each = {}
    for deg in (90.0, 180.0):      # A0, A1, A2 turned by these stay in the ranges, so can be sent turned
        turned = harness.query("score", ScoreRequest(state=state, target=target, actions=acts, noop_probes=16,
                                                     views=np.array([deg])))
        sent = harness.query("score", ScoreRequest(state=turn_points(state, deg).astype(np.float32),
                                                   target=turn_points(target, deg).astype(np.float32),
                                                   actions=turn_actions(acts, deg)))
        np.testing.assert_allclose(turned.cd, sent.cd, rtol=1e-4)
        assert turned.current_cd == pytest.approx(sent.current_cd, rel=1e-4)
        assert turned.reconstructed_cd == pytest.approx(sent.reconstructed_cd, rel=1e-4)
        assert np.isfinite(turned.noop_cd)
        assert not np.allclose(turned.cd, plain.cd, rtol=1e-6)       # another view, another error
        each[deg] = turned
    both = harness.query("score", ScoreRequest(state=state, target=target, actions=acts, noop_probes=16,
                                               views=np.array([90.0, 180.0])))
    np.testing.assert_allclose(both.cd, (each[90.0].cd + each[180.0].cd) / 2, rtol=1e-9)
    assert both.best == int(np.argmin(both.cd))
    assert np.isfinite(both.noop_cd)
    for bad in (np.array([np.nan]), np.array([], np.float64)):
        rep = harness.query("score", ScoreRequest(state=state, target=target, actions=acts, views=bad))
        assert isinstance(rep, ErrorReply) and rep.kind == "bad_request" and "views" in rep.error


def test_the_model_refuses_what_only_the_simulated_world_can_score(harness, clouds):
    """A prefix of grasps before each action, and the outcomes' clouds, are world/score's (the oracle's)."""
    state, target = clouds
    for extra in ({"prefix": np.array([A0])}, {"clouds": True}):
        rep = harness.query("score", ScoreRequest(state=state, target=target, actions=np.array([A1]), **extra))
        assert isinstance(rep, ErrorReply) and rep.kind == "bad_request" and "world/score" in rep.error
    assert isinstance(harness.query("score", ScoreRequest(state=state, target=target, actions=np.array([A1]))),
                      ScoreReply)   # and keeps serving


def test_turning_clay_and_grasps_together_keeps_what_each_grasp_touches():
    """The views rest on this: turned by any angle (here 30 and -75 degrees, where a sign error in the yaw
    would show), the same grasps touch the same centres and push them to the turned positions."""
    from sculptbot.interfaces.action import turn_actions, turn_points
    from services.model.approximator import ApproximatorConfig, push_by_fingers
    centres = torch.from_numpy(turn_points(cylinder(np.random.default_rng(1))[::32], 0.0))
    acts = ds_random_actions(np.random.default_rng(2), 300)
    pushed, held = push_by_fingers(centres, torch.from_numpy(acts), ApproximatorConfig())
    assert held.any(1).float().mean() > 0.3                      # enough grasps touch something
    for deg in (30.0, -75.0):
        p2, h2 = push_by_fingers(torch.from_numpy(turn_points(centres.numpy(), deg)),
                                 torch.from_numpy(turn_actions(acts, deg)), ApproximatorConfig())
        assert torch.equal(held, h2)
        np.testing.assert_allclose(p2.numpy(), turn_points(pushed.numpy(), deg), atol=1e-9)


def test_z_weight_scales_height_in_every_cd(harness, clouds):
    """z_weight 0: a CD of outlines (a target that is the state raised by 1 cm is at CD 0 from it); 1: the
    paper's CD; in between, the CDs lie between those of 0 and 1, the current state's is chamfer_scaled's
    with the same weight, and the reply's variant says so."""
    from sculptbot.interfaces.chamfer import chamfer_scaled
    state, target = clouds
    acts = np.array([A0, A1, A2])
    raised = state + np.float32([0, 0, 0.01])
    flat = harness.query("score", ScoreRequest(state=state, target=raised, actions=acts, points=2048, z_weight=0.0))
    full = harness.query("score", ScoreRequest(state=state, target=raised, actions=acts, points=2048))
    assert flat.current_cd < 1e-8 and full.current_cd > 1e-3          # float32 rounding: ~2e-9
    assert chamfer_scaled(state, raised, 0.0) == pytest.approx(0.0, abs=1e-12)
    half = harness.query("score", ScoreRequest(state=state, target=target, actions=acts, points=2048, z_weight=0.5))
    one = harness.query("score", ScoreRequest(state=state, target=target, actions=acts, points=2048))
    zero = harness.query("score", ScoreRequest(state=state, target=target, actions=acts, points=2048, z_weight=0.0))
    assert np.all(zero.cd <= half.cd) and np.all(half.cd <= one.cd)
    assert half.current_cd == pytest.approx(chamfer_scaled(state, target, 0.5), rel=1e-4)
    assert "height x 0.5" in half.variant and one.variant == ScoreReply.variant
    bad = harness.query_raw("score", _with_body(ScoreRequest(state=state, target=target, actions=acts), z_weight=2.0))
    assert isinstance(bad, ErrorReply) and "z_weight" in bad.error


def _with_body(req, **fields) -> bytes:
    """req encoded, then fields of its body replaced (values the message class would refuse to build)."""
    obj = msgpack.unpackb(encode(req), raw=False)
    obj["body"].update(fields)
    return msgpack.packb(obj, use_bin_type=True)


def _raw_with_empty_actions(state, target=None) -> bytes:
    """An empty (0, 5) batch packed by hand (the codec cannot pack a zero-size array view)."""
    req = (PredictRequest(state=state, actions=np.array([A0])) if target is None else
           ScoreRequest(state=state, target=target, actions=np.array([A0])))
    obj = msgpack.unpackb(encode(req), raw=False)
    obj["body"]["actions"] = {"__nd__": "float64", "shape": [0, 5], "data": b""}
    return msgpack.packb(obj, use_bin_type=True)


def test_bad_input_gets_error_replies(harness, clouds):
    state, target = clouds
    ok = np.array([A0])
    bad = {
        "NaN state": PredictRequest(state=np.where(np.arange(2048)[:, None] == 5, np.nan, state).astype(np.float32),
                                    actions=ok),
        "too few points": PredictRequest(state=state[:10], actions=ok),
        "out of range d": PredictRequest(state=state, actions=np.array([[0.6, 0, 0.23, 0, 0.07]])),
        "out of range x": PredictRequest(state=state, actions=np.array([A0, [0.7, 0, 0.23, 0, 0.02]])),
        "inf action": PredictRequest(state=state, actions=np.array([[0.6, 0, np.inf, 0, 0.02]])),
        "too many": PredictRequest(state=state, actions=np.repeat(ok, 513, 0)),
        "NaN target": ScoreRequest(state=state, target=np.full((4, 3), np.nan, np.float32), actions=ok),
        "bad resolution": ScoreRequest(state=state, target=target, actions=ok, points=300),
        "state in millimetres": ScoreRequest(state=state * 1000, target=target * 1000, actions=ok),
        "target far out": ScoreRequest(state=state, target=target + np.float32(1e30), actions=ok),
        "state of one point, repeated": PredictRequest(state=np.repeat(state[:1], 2048, 0), actions=ok),
        "views beyond a turn": ScoreRequest(state=state, target=target, actions=ok, views=np.array([1e300])),
    }
    said = {"state in millimetres": "outside the cell", "target far out": "is it in metres",
            "state of one point, repeated": "not a clay cloud", "views beyond a turn": "-360..360"}
    for what, req in bad.items():
        rep = harness.query("predict" if isinstance(req, PredictRequest) else "score", req)
        assert isinstance(rep, ErrorReply) and rep.kind == "bad_request", what
        assert said.get(what, "") in rep.error, (what, rep.error)
    for name, raw in (("predict", _raw_with_empty_actions(state)), ("score", _raw_with_empty_actions(state, target))):
        rep = harness.query_raw(name, raw)
        assert isinstance(rep, ErrorReply) and "empty" in rep.error
    # Wrong shapes and dtypes never reach the handler: the codec refuses them.
    obj = msgpack.unpackb(encode(PredictRequest(state=state, actions=ok)), raw=False)
    obj["body"]["actions"] = {"__nd__": "float64", "shape": [1, 4], "data": np.zeros(4).tobytes()}
    rep = harness.query_raw("predict", msgpack.packb(obj, use_bin_type=True))
    assert isinstance(rep, ErrorReply) and rep.kind == "bad_request"
    rep = harness.query("predict", PredictRequest(state=state.astype(np.float64), actions=ok))
    assert isinstance(rep, ErrorReply)
    # ... and the service keeps serving.
    assert isinstance(harness.query("predict", PredictRequest(state=state, actions=ok)), PredictReply)


def test_live_over_the_bus(router, harness, clouds, tmp_path):
    """The same service under run_live answers both topics and refuses bad input with an error reply."""
    import threading

    from sculptbot.runtime.bus import Bus, QueryError
    from sculptbot.runtime.live import run_live
    state, target = clouds
    svc = ModelService(harness.service.config)
    stop = threading.Event()
    th = threading.Thread(target=run_live, args=(svc, router, stop, False))
    th.start()
    bus = Bus(router)
    try:
        rep = bus.query("model/score", ScoreRequest(state=state, target=target, actions=np.array([A0, A1])),
                        ScoreReply, timeout=30)
        assert rep.cd.shape == (2,) and rep.best in (0, 1)
        pred = bus.query("model/predict", PredictRequest(state=state, actions=np.array([A1])), PredictReply)
        assert pred.clouds.shape == (1, 2048, 3)
        with pytest.raises(QueryError, match=r"outside the ranges .*first at index 0: x=0.7 outside \[0.55, 0.63\]"):
            bus.query("model/predict", PredictRequest(state=state, actions=np.array([[0.7, 0, 0.2, 0, 0.02]])),
                      PredictReply)
    finally:
        stop.set()
        th.join(10)
        bus.close()



def test_config_refuses_a_bad_device_an_empty_ensemble_name_and_a_file_that_is_no_torch_file(tmp_path):
    """Checked when the Config is built (`up --dry-run`), not at start: whether torch sees a GPU for
    `device: cuda` stays a start-time check (services/model/service.py _check_device says why)."""
    from services.model.service import ModelService
    garbage, empty, pointer = tmp_path / "garbage.pt", tmp_path / "empty.pt", tmp_path / "pointer.pt"
    garbage.write_bytes(bytes(range(256)))
    empty.write_bytes(b"")
    pointer.write_text("version https://git-lfs.github.com/spec/v1\noid sha256:00\nsize 1\n")
    from services.model.dynamics import DEFAULT_WEIGHTS
    dataset, cut = tmp_path / "data.npz", tmp_path / "cut.pt"
    np.savez(dataset, states=np.zeros((2, 3)))
    cut.write_bytes(DEFAULT_WEIGHTS.read_bytes()[:5000])
    for values, match in (({"device": "tpu"}, "device 'tpu': expected one of auto, cpu, cuda or cuda:N"),
                          ({"device": "cuda:x"}, "device 'cuda:x'"),
                          ({"weights": "dynamics_rim_w128.pt+"}, "an empty name between '[+]'"),
                          ({"weights": "+dynamics_rim_w128.pt"}, "an empty name between '[+]'"),
                          ({"weights": str(garbage)}, "not a readable weights file: its first bytes"),
                          ({"weights": str(empty)}, "not a readable weights file: empty"),
                          ({"weights": str(pointer)}, "a Git LFS pointer"),
                          # zip archives that are no dynamics model: refused here (exit 2), not at every start
                          ({"weights": "tokenizer_cpu.pth"}, "not a dynamics model's weights file: it holds a "
                                                             "tokenizer"),
                          ({"weights": str(dataset)}, r"no torch pickle in it \(a .npz dataset\?\)"),
                          ({"weights": str(cut)}, "not a dynamics model's weights file: cut short or damaged"),
                          ({"weights": str(tmp_path / "nope.pt")}, "no such file"),
                          ({"max_batch": 20000}, "max_batch must be at most 10000"),
                          ({"max_predict_batch": 5000}, "max_predict_batch must be at most 4096")):
        with pytest.raises(ValueError, match=match):
            ModelService.check_config(values)
    for device in ("auto", "cpu", "cuda", "cuda:1"):   # the form only: no torch import, no GPU asked for
        assert ModelService.check_config({"device": device}).device == device
    ModelService.check_config({"weights": "dynamics_rim_w128.pt+dynamics_squeeze_w128.pt"})
    import torch   # the keys are read, not searched for: a path in its meta naming them is no tokenizer
    named = torch.load(DEFAULT_WEIGHTS, map_location="cpu", weights_only=False)
    torch.save({**named, "meta": {"tokenizer_path": "/runs/base_model/optimizer_state/tok.pth"}}, tmp_path / "m.pt")
    ModelService.check_config({"weights": str(tmp_path / "m.pt")})
