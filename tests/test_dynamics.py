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


def tiny_files(d) -> dict:
    """In folder `d`: an untrained tokenizer and a small dataset, for training and loading checks."""
    torch.manual_seed(0)
    save_official(DiscreteVAE.from_preset("cpu").eval(), d / "tok.pth")
    return {"data": make_dataset(d / "data.npz"), "tok": d / "tok.pth", "dir": d}


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    return tiny_files(tmp_path_factory.mktemp("dyn"))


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
    assert b["loss_ema"] == pytest.approx(a["loss_ema"], rel=1e-5)   # checkpointed: the export's final_loss_ema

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

    # An export killed mid-write (here: torch fails after writing part of it) leaves the previous file whole.
    before = (tmp_path / "again.pt").read_bytes()

    def torn(obj, f):
        open(f, "wb").write(before[:100])
        raise OSError("killed")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(torch, "save", torn)
        with pytest.raises(OSError, match="again.pt: could not be written"):
            save_model(model, tmp_path / "again.pt")
    assert (tmp_path / "again.pt").read_bytes() == before and not list(tmp_path.glob(".again.pt.*"))


# ---- resume safety: data fingerprint, settings, one job per output, atomic files ------------------------
def _tiny(files, data, out, **kw):
    from services.model.train_dynamics import TrainConfig
    return TrainConfig(**{**dict(data=str(data), steps=4, batch=2, rotations=2, width=16, hidden=16, layers=1,
                                 tokenizer=str(files["tok"]), test_fraction=0.34, device="cpu", out=str(out)), **kw})


def _shard(path, first_trajectory, trajectories=1, seed=5):
    """A shard of make_dataset's data whose trajectory ids start at first_trajectory."""
    make_dataset(path, trajectories=trajectories, steps=2, seed=seed)
    arrays = dict(np.load(path))
    arrays["trajectory"] = arrays["trajectory"] + first_trajectory
    np.savez(path, **arrays)
    return path


def test_resume_refuses_changed_data_and_split_naming_what_changed(files, tmp_path, capsys):
    from services.model.train_dynamics import train
    data = tmp_path / "data1"
    data.mkdir()
    _shard(data / "a.npz", 0, trajectories=3)
    out, split = tmp_path / "runs" / "e", {"test_fraction": 0.4}    # 1 of 3 trajectories held out, 2 of 4
    train(_tiny(files, data, out, **split), progress=False, stop_at=2)

    _shard(data / "b.npz", 3)                                    # a shard more: trajectory 3, and another split
    with pytest.raises(SystemExit, match=r"ckpt-last.pth was trained on other data than .*data1 holds now: "
                                         r"trajectories \[3\] added; held-out test trajectories \[\d, \d\] "
                                         r"\(were \[\d\]\).*give the data it was trained on"):
        train(_tiny(files, data, out, **split), progress=False)
    (data / "b.npz").unlink()
    arrays = dict(np.load(data / "a.npz"))
    saved = arrays["next_states"].copy()
    arrays["next_states"][arrays["trajectory"] == 1] += 0.02        # same ids, other content
    np.savez(data / "a.npz", **arrays)
    with pytest.raises(SystemExit, match=r"holds now: trajectories \[1\] changed\. Resuming"):
        train(_tiny(files, data, out, **split), progress=False)
    arrays["next_states"] = saved
    np.savez(data / "a.npz", **arrays)

    capsys.readouterr()   # the same data under another spelling resumes; a longer --steps says so on stderr
    ck = torch.load(train(_tiny(files, f"{data}/", out, steps=6, **split), progress=False), weights_only=False)
    err = capsys.readouterr().err
    assert ck["step"] == 6 and "resuming a 4-step run at step 2 as 6 steps (extending it)" in err
    assert set(ck["data_fingerprint"]["trajectories"]) == {0, 1, 2}


def test_one_training_per_output_and_checkpoints_written_atomically(files, tmp_path, capsys, monkeypatch):
    import os

    from sculptbot.apps import cli
    from sculptbot.runtime.output_lock import OutputBusy, OutputLock
    from services.model.train_dynamics import train
    out = tmp_path / "run"
    with OutputLock(str(out), "train dynamics"):                 # another job is writing it
        with pytest.raises(OutputBusy, match=r"run is being written by train dynamics \(pid"):
            train(_tiny(files, files["data"], out), progress=False)
        capsys.readouterr()
        assert cli.main(["train", "dynamics", "--data", str(files["data"]), "--tokenizer", str(files["tok"]),
                         "--device", "cpu", "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("sculptbot train dynamics: ") and "is being written by" in err[0]

    out.mkdir()   # a second writer's temp file under the old fixed name stays its own; ours is fsynced, renamed
    (out / "ckpt-last.tmp").write_text("another writer's")
    events, fsync, replace = [], os.fsync, os.replace
    monkeypatch.setattr(os, "fsync", lambda fd: (events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}"))),
                                                 fsync(fd)))
    monkeypatch.setattr(os, "replace", lambda a, b: (events.append(("replace", str(a), str(b))), replace(a, b)))
    ckpt = train(_tiny(files, files["data"], out, steps=2), progress=False)
    assert (out / "ckpt-last.tmp").read_text() == "another writer's"
    moved = [e for e in events if e[0] == "replace" and e[2] == str(ckpt)]
    assert moved and ("fsync", moved[0][1]) in events[:events.index(moved[0])]
    assert sorted(p.name for p in out.iterdir()) == ["ckpt-last.pth", "ckpt-last.tmp", "train.log"]


@pytest.mark.parametrize("content", [b"garbage\n", "cut"])
def test_an_unreadable_checkpoint_is_named_with_what_to_do(files, tmp_path, content):
    from services.model.checkpoints import CheckpointError
    from services.model.train_dynamics import export, train
    out = tmp_path / "run"
    if content == "cut":
        whole = train(_tiny(files, files["data"], out, steps=1), progress=False).read_bytes()
        content = whole[:len(whole) // 2]
    out.mkdir(exist_ok=True)
    (out / "ckpt-last.pth").write_bytes(content)
    for job in (lambda: train(_tiny(files, files["data"], out), progress=False),
                lambda: export(out / "ckpt-last.pth", tmp_path / "x.pt")):
        with pytest.raises(CheckpointError, match=r"run/ckpt-last.pth: not a readable train dynamics checkpoint "
                                                  r"\(.+\).*move it away to start over"):
            job()


def test_a_weights_file_that_is_not_a_model_is_named_with_why(tmp_path):
    """What the model service says at start for each wrong --config weights file, instead of torch's words."""
    from services.model.dynamics import DEFAULT_WEIGHTS
    good = torch.load(DEFAULT_WEIGHTS, map_location="cpu", weights_only=False)
    (tmp_path / "cut.pt").write_bytes(DEFAULT_WEIGHTS.read_bytes()[:5000])
    (tmp_path / "notes.pt").write_text("hello")
    torch.save({"base_model": {}, "epoch": 3}, tmp_path / "tokenizer.pt")
    torch.save({**good, "config": {**good["config"], "width_typo": 1}}, tmp_path / "other_config.pt")
    first = next(iter(good["predictor"]))
    torch.save({**good, "predictor": {**good["predictor"], first: torch.zeros(3)}}, tmp_path / "other_shape.pt")
    flipped = bytearray(DEFAULT_WEIGHTS.read_bytes())
    flipped[len(flipped) // 2] ^= 0x10   # inside a tensor's bytes: torch.load alone reads it without a word
    (tmp_path / "flipped.pt").write_bytes(bytes(flipped))
    expected = {"flipped.pt": r"damaged \(its record .+ fails its CRC32 check","cut.pt": r"not a readable weights file \(.+\): cut short",
                "notes.pt": r"not a readable weights file",
                "tokenizer.pt": r"not a dynamics model, it has no predictor, .*it is a tokenizer checkpoint",
                "other_config.pt": r"its parts do not make the model .*width_typo",
                "other_shape.pt": r"its parts do not make the model .*size mismatch"}
    for name, match in expected.items():
        with pytest.raises(ValueError, match=rf"model weights {tmp_path / name}: {match}.*sculptbot train dynamics"):
            load_model(tmp_path / name)


def test_code_cache_covers_all_it_encodes_and_a_bad_cache_is_rebuilt(files, tmp_path):
    from services.model.dvae import load_official
    from services.model.dynamics import DynamicsConfig
    from services.model.train_dynamics import TrainConfig, cached_precompute
    model = DynamicsModel(load_official(files["tok"]), DynamicsConfig(16, 1, 16), "approximator")
    cfg = TrainConfig(rotations=2, out=str(tmp_path / "run"))
    data = ds.load(files["data"]).subset(np.arange(2))
    moved = data.subset(np.arange(2))
    moved.next_states = moved.next_states + np.float32(0.02)     # only the next states differ
    said = []
    a = cached_precompute(model, data, cfg, "tok", False, said.append)
    b = cached_precompute(model, moved, cfg, "tok", False, said.append)
    caches = sorted(tmp_path.glob("cache-*.pt"))
    assert len(caches) == 2 and not torch.equal(a["gt_u"], b["gt_u"])
    assert torch.equal(a["tokens"], b["tokens"])

    path = next(p for p in caches if torch.equal(torch.load(p, weights_only=True)["gt_u"], a["gt_u"]))
    path.write_bytes(path.read_bytes()[:3000])                   # cut short
    said.clear()
    again = cached_precompute(model, data, cfg, "tok", False, said.append)
    assert any(f"cache {path} does not read" in m and "rebuilding" in m for m in said), said
    assert torch.equal(again["gt_u"], a["gt_u"]) and torch.equal(torch.load(path, weights_only=True)["u"], a["u"])
    assert sorted(tmp_path.glob("cache-*.pt")) == caches and not list(tmp_path.glob(".*tmp"))


def test_cli_takes_the_training_defaults_from_the_config():
    from sculptbot.apps.cli import build_parser
    from services.model.configs import TrainConfig
    args = build_parser("train").parse_args(["train", "dynamics"])  # every flag is a TrainConfig field
    assert all(getattr(args, k) == v for k, v in TrainConfig().__dict__.items())
    args = build_parser("train").parse_args(["train", "dynamics", "--centroids", "gt", "--steps", "5"])
    assert args.centroids == "gt" and args.steps == 5
    args = build_parser("eval").parse_args(["eval", "dynamics", "--model", "a=x.pt"])
    assert args.model == ["a=x.pt"] and args.data == "data/random.npz"


def test_nan_data_and_hyper_parameters_are_refused_and_a_diverged_run_is_not_exported(files, tmp_path, capsys):
    """Trained on NaN (or with --lr inf) a model is all NaN and used to be exported over good weights, exit 0."""
    from sculptbot.apps import cli
    from services.model.checkpoints import CheckpointError
    from services.model.train_dynamics import export, train
    arrays = dict(np.load(files["data"]))
    arrays["states"] = arrays["states"].copy()
    arrays["states"][1, 7, 2] = np.nan
    np.savez(tmp_path / "nan.npz", **arrays)
    with pytest.raises(ValueError, match=r"nan.npz: states holds NaN or infinite values in 1 of its \d+ transitions"):
        ds.load(tmp_path / "nan.npz")
    arrays["states"][1, 7, 2] = 600.0   # millimetres
    np.savez(tmp_path / "mm.npz", **arrays)
    with pytest.raises(ValueError, match="coordinates up to 600: clouds are in metres"):
        ds.load(tmp_path / "mm.npz")
    for flag, value in (("--lr", "inf"), ("--clip", "nan"), ("--threads", "100000"), ("--seed", "-1")):
        capsys.readouterr()
        assert cli.main(["train", "dynamics", flag, value, "--out", str(tmp_path / "r")]) == 2
        assert flag.strip("-").replace("-", "_") in capsys.readouterr().err

    ckpt = train(_tiny(files, files["data"], tmp_path / "run"), progress=False)
    good = export(ckpt, tmp_path / "good.pt").read_bytes()
    ck = torch.load(ckpt, weights_only=False)
    first = next(iter(ck["predictor"]))
    ck["predictor"][first] = torch.full_like(ck["predictor"][first], float("nan"))
    torch.save(ck, ckpt)
    with pytest.raises(CheckpointError, match="hold NaN or infinity at step 4 .* the training diverged; nothing exported"):
        export(ckpt, tmp_path / "good.pt")
    assert (tmp_path / "good.pt").read_bytes() == good
    model = load_model(tmp_path / "good.pt")
    next(iter(model.predictor.parameters())).data.fill_(float("nan"))
    save_model(model, tmp_path / "diverged.pt")
    with pytest.raises(ValueError, match="diverged.pt: 1 of its tensors hold NaN .* Train it again"):
        load_model(tmp_path / "diverged.pt")
