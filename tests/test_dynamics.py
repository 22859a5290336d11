"""Latent dynamics model: dataset contract, augmentation and split, the predictor's exact rewrites, training
(resumable, seeded) and Table I, on a tiny geometric dataset and an untrained tokenizer (fast, no sim)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from services.model import dataset as ds
from services.model.approximator import ApproximatorConfig, approximate_next_centroids, push_by_fingers
from services.model.dvae import DiscreteVAE, save_official
from services.model.dynamics import (DynamicsModel, TokenPredictor, fast_next_centroids, load_model, save_model,
                                     to_scaled)
from services.model.geometry import farthest_point_sample, knn


def cylinder(rng, n=2048, r=0.03, h=0.025):
    """Surface samples of the start cylinder (side, top and bottom), robot frame."""
    kind = rng.random(n)
    th = rng.uniform(0, 2 * np.pi, n)
    rad = np.where(kind < 0.6, r, r * np.sqrt(rng.random(n)))
    z = np.where(kind < 0.6, rng.uniform(0, h, n), np.where(kind < 0.8, h, 0.0)) + ds.STAGE_TOP
    return np.stack([0.6 + rad * np.cos(th), rad * np.sin(th), z], 1).astype(np.float32)


def squeeze_points(points, action):
    """A stand-in for the clay: every point the fingers sweep ends on their faces."""
    pushed, _ = push_by_fingers(torch.from_numpy(points), torch.tensor(action).view(1, 5).float(),
                                ApproximatorConfig())
    return pushed[0].numpy().astype(np.float32)


def make_dataset(path, trajectories=3, steps=3, seed=0):
    rng = np.random.default_rng(seed)
    out = {k: [] for k in ("states", "next_states", "actions", "requested", "trajectory", "step",
                           "gt_states", "gt_next")}
    for t in range(trajectories):
        cloud = cylinder(rng)
        for s in range(steps):
            req = ds.random_actions(rng, 1)[0]
            req[:2] = [0.6 + rng.uniform(-0.01, 0.01), rng.uniform(-0.01, 0.01)]   # over the clay
            act = ds.executed(req)
            nxt = squeeze_points(cloud, act)
            for k, v in zip(out, (cloud, nxt, act, req, t, s, cloud, nxt)):
                out[k].append(v)
            cloud = nxt
    np.savez(path, **{k: np.asarray(v) for k, v in out.items()})
    return path


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("dyn")
    torch.manual_seed(0)
    save_official(DiscreteVAE.from_preset("cpu").eval(), d / "tok.pth")
    return {"data": make_dataset(d / "data.npz"), "tok": d / "tok.pth", "dir": d}


# ---- dataset ---------------------------------------------------------------------------------------
def test_load_checks_the_contract_and_truncates_a_growing_file(tmp_path):
    p = make_dataset(tmp_path / "d.npz", trajectories=2, steps=2)
    with np.load(p) as f:
        arrays = {k: f[k] for k in f.files}
    arrays["states"] = np.concatenate([arrays["states"], arrays["states"][:1]])   # appended further
    np.savez(tmp_path / "grown.npz", **arrays)
    data = ds.load(tmp_path / "grown.npz")
    assert len(data) == 4 and data.states.shape == (4, 2048, 3) and data.gt_next is not None
    del arrays["actions"]
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(ValueError, match="actions"):
        ds.load(tmp_path / "bad.npz")


def test_rotation_moves_cloud_and_action_together():
    rng = np.random.default_rng(1)
    pts = cylinder(rng, 256)
    a = np.array([0.61, 0.02, 0.23, 80.0, 0.02])
    for deg in (6.0, 90.0, 354.0):
        rp, ra = ds.rotate_points(pts, deg), ds.rotate_actions(a, deg)
        np.testing.assert_allclose(np.hypot(rp[:, 0] - 0.6, rp[:, 1]), np.hypot(pts[:, 0] - 0.6, pts[:, 1]), atol=1e-6)
        np.testing.assert_array_equal(rp[:, 2], pts[:, 2])
        assert -90 <= ra[3] < 90 and ra[2] == a[2] and ra[4] == a[4]
    assert ds.rotate_actions(a, 12.0)[3] == pytest.approx(-88.0)          # 92 wraps to -88
    # The squeeze commutes with the rotation: the augmentation is a symmetry of the task.
    c = torch.from_numpy(pts[:64])
    for deg in (6.0, 138.0):
        lhs = approximate_next_centroids(torch.from_numpy(ds.rotate_points(pts[:64], deg)),
                                         torch.from_numpy(ds.rotate_actions(a, deg)).view(1, 5))[0].numpy()
        rhs = ds.rotate_points(approximate_next_centroids(c, torch.from_numpy(a).view(1, 5))[0].numpy(), deg)
        np.testing.assert_allclose(lhs, rhs, atol=1e-6)
    assert [ds.rotation_deg(k) for k in (0, 1, 59, 60)] == [0.0, 6.0, 354.0, 0.0]


def test_split_keeps_whole_trajectories_apart():
    traj = np.repeat(np.arange(15), 10)
    train, test = ds.split_by_trajectory(traj, 0.2, seed=3)
    assert set(traj[train]).isdisjoint(traj[test]) and len(set(traj[test])) == 3
    assert len(train) + len(test) == 150
    again = ds.split_by_trajectory(traj, 0.2, seed=3)
    assert np.array_equal(train, again[0]) and np.array_equal(test, again[1])
    assert len(ds.split_by_trajectory(np.zeros(5, int))[1]) == 0          # one trajectory: nothing held out


def test_action_ranges_and_normalisation():
    lo, hi = ds.ACTION_LO, ds.ACTION_HI
    np.testing.assert_allclose(ds.normalize_actions(np.stack([lo, hi])), [[0] * 5, [1] * 5])
    assert ds.actions_in_range(np.stack([lo, hi, (lo + hi) / 2])).all()
    assert not ds.actions_in_range(np.array([[0.6, 0, 0.22, 0, 0.06], [0.7, 0, 0.22, 0, 0.02]])).any()
    assert ds.executed(np.array([0.6, 0, 0.19, 100.0, 0.02]))[2:4].tolist() == pytest.approx([0.2285, -80.0])


# ---- exact rewrites ----------------------------------------------------------------------------------
def test_fast_approximator_equals_the_reference():
    rng = np.random.default_rng(2)
    c = torch.from_numpy(cylinder(rng, 2048))
    c = c[farthest_point_sample(c.unsqueeze(0), 64)[0]]
    actions = torch.from_numpy(np.concatenate([ds.random_actions(rng, 40),
                                               [[0.6, 0.0, 0.26, 0.0, 0.01]]]))   # last one misses
    ref = approximate_next_centroids(c, actions)
    out = fast_next_centroids(c, actions)
    np.testing.assert_allclose(out, ref, atol=2e-6)
    assert torch.equal(out[-1], c)


def test_edge_conv_rewrite_equals_per_edge_formulation():
    torch.manual_seed(0)
    net = TokenPredictor(8)
    f, g, coor = torch.randn(2, 16, 8), torch.randn(2, 16, 17), torch.randn(2, 16, 3)
    for p in net.head[2].parameters():
        torch.nn.init.normal_(p)
    idx = knn(coor, coor, net.cfg.k)
    h = F.leaky_relu(net.inp(torch.cat([f, g], -1)), 0.2)
    feats = [h]
    for lin in net.edges:   # the textbook edge conv: W [x_j - x_i, x_i] per edge, then max over edges
        xj = torch.stack([h[b, idx[b]] for b in range(2)])                     # B N k C
        xi = h.unsqueeze(2).expand_as(xj)
        h = F.leaky_relu(lin(torch.cat([xj - xi, xi], -1)), 0.2).amax(2)
        feats.append(h)
    out = net.head(torch.cat(feats, -1))
    got_f, got_c = net(f, g, coor)
    torch.testing.assert_close(got_f, f + out[..., :8], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(got_c, coor + out[..., 8:], atol=1e-5, rtol=1e-5)


def test_untrained_predictor_is_the_identity_and_decode_subsets_match(files):
    """Zero-initialised head: at the state's own centres the prediction is the tokenizer's reconstruction."""
    tok = DiscreteVAE.from_preset("cpu")
    tok.load_state_dict(torch.load(files["tok"], weights_only=False)["base_model"])
    model = DynamicsModel(tok).eval()
    cloud = torch.from_numpy(cylinder(np.random.default_rng(4)))
    code = model.encode_state(cloud)
    pred = model.predict(code, torch.tensor([[0.6, 0.0, 0.22, 0.0, 0.02]]), next_u=code["u"])
    u = (cloud - code["c"][0]) / code["r"][0]
    rec = tok.reconstruct(u.unsqueeze(0)) * code["r"] + code["c"]
    torch.testing.assert_close(pred, rec, atol=1e-5, rtol=1e-5)
    feats = torch.randn(2, 64, tok.config.decoder_dims)
    full = model.decode(feats)[1]
    for stride in (1, 2, 4):
        torch.testing.assert_close(model.decode_fine(feats, stride), full[:, :, ::stride], atol=1e-5, rtol=1e-5)


def test_batched_cd_equals_the_reference_chamfer():
    from services.model.dynamics import cd_to_target
    from services.model.geometry import chamfer_l2
    g = torch.Generator().manual_seed(0)
    clouds, target = torch.rand(5, 300, 3, generator=g), torch.rand(200, 3, generator=g)
    want = chamfer_l2(clouds, target.expand(5, -1, -1), reduce=False)
    torch.testing.assert_close(cd_to_target(clouds, target), want, atol=1e-6, rtol=1e-5)
    assert cd_to_target(target.unsqueeze(0), target)[0] < 1e-6


def test_scaled_frame():
    np.testing.assert_allclose(to_scaled(torch.tensor([[0.6, 0.0, 0.24], [0.61, -0.02, 0.25]])),
                               [[0, 0, 0], [0.1, -0.2, 0.1]], atol=1e-6)


# ---- training, export, Table I -----------------------------------------------------------------------
def test_training_learns_resumes_exactly_and_table_one(files, tmp_path):
    from services.model.eval_dynamics import evaluate, table
    from services.model.train_dynamics import TrainConfig, export, train

    cfg = dict(data=str(files["data"]), steps=24, batch=4, rotations=2, width=16, hidden=16, lr=3e-3,
               tokenizer=str(files["tok"]), test_fraction=0.34, device="cpu")   # exact resume: the CPU
    whole = train(TrainConfig(**cfg, out=str(tmp_path / "a" / "run")), progress=False)
    split = TrainConfig(**cfg, out=str(tmp_path / "b" / "run"))
    train(split, progress=False, stop_at=10)
    with pytest.raises(SystemExit, match=r"was trained with lr 0.003 \(now 0.001\), width 16 \(now 24\); give the same"):
        train(TrainConfig(**{**cfg, "width": 24, "lr": 1e-3}, out=split.out), progress=False)   # not the same run
    resumed = train(split, progress=False)
    a, b = (torch.load(p, weights_only=False) for p in (whole, resumed))
    assert a["step"] == b["step"] == 24
    for k in a["predictor"]:
        torch.testing.assert_close(a["predictor"][k], b["predictor"][k], atol=1e-6, rtol=1e-5)
    log = (tmp_path / "a" / "run" / "train.log").read_text()
    assert "done at step 24" in log and a["loss_ema"] is not None

    model = load_model(export(whole, tmp_path / "dyn.pt"))
    meta = model.meta
    assert meta["transitions"] == 9 and set(meta["train_trajectories"]).isdisjoint(meta["test_trajectories"])
    data = ds.load(files["data"])
    res = evaluate(data, {"tiny": model})
    assert res["test_trajectories"] == meta["test_trajectories"] and res["test_transitions"] == 3
    rows = res["rows"]
    assert rows["tiny, approximator centroids"]["full"].shape == (3,)
    assert rows["no change (next = current)"]["full"].min() > 0
    text = table(res, data, {"tiny": model})
    assert "scaled frame" in text and "pytorch3d" in text and "floor" in text and "9 transitions" in text

    # Round trip of the weights file keeps predictions identical.
    save_model(model, tmp_path / "again.pt")
    again = load_model(tmp_path / "again.pt")
    st = torch.from_numpy(data.states[0])
    acts = torch.from_numpy(data.actions[:2])
    assert torch.equal(model.predict(model.encode_state(st), acts), again.predict(again.encode_state(st), acts))


def test_cli_takes_the_training_defaults_from_the_config():
    from sculptbot.apps.cli import build_parser
    from services.model.configs import TrainConfig
    args = build_parser("train").parse_args(["train", "dynamics"])  # every flag is a TrainConfig field
    assert all(getattr(args, k) == v for k, v in TrainConfig().__dict__.items())
    args = build_parser("train").parse_args(["train", "dynamics", "--centroids", "gt", "--steps", "5"])
    assert args.centroids == "gt" and args.steps == 5
    args = build_parser("eval").parse_args(["eval", "dynamics", "--model", "a=x.pt"])
    assert args.model == ["a=x.pt"] and args.data == "data/random.npz"
