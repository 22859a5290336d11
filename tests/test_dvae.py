"""Point-BERT dVAE: official module tree and key names, strict official-format loading, our fast
inference paths against a direct transcription of the official forward, deterministic tokens."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from services.model import geometry as geo
from services.model.dvae import PRESETS, DiscreteVAE, extract_state_dict, load_official, save_official

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def pointbert():
    torch.manual_seed(0)
    model = DiscreteVAE.from_preset("pointbert").eval()
    _randomise_norm_stats(model)
    return model


@pytest.fixture(scope="module")
def clouds():
    g = torch.Generator().manual_seed(1)
    x = torch.randn(2, 2048, 3, generator=g) * torch.tensor([1.0, 0.6, 0.3])
    return geo.normalize_unit_sphere(x)[0]


def _randomise_norm_stats(model):
    """Fresh BatchNorm/GroupNorm are identities; random statistics make the comparisons meaningful."""
    g = torch.Generator().manual_seed(2)
    for m in model.modules():
        if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.GroupNorm)):
            m.weight.data = torch.randn(m.weight.shape, generator=g)
            m.bias.data = torch.randn(m.bias.shape, generator=g)
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean = torch.randn(m.running_mean.shape, generator=g)
            m.running_var = torch.rand(m.running_var.shape, generator=g) + 0.5


# ---- a direct transcription of the official forward (Conv1d/Conv2d layouts, per-edge conv) ----
def ref_encoder(enc, groups):
    bs, g, n, _ = groups.shape
    f = enc.first_conv(groups.reshape(bs * g, n, 3).transpose(2, 1))
    glob = torch.max(f, dim=2, keepdim=True)[0]
    f = enc.second_conv(torch.cat([glob.expand(-1, -1, n), f], dim=1))
    return torch.max(f, dim=2)[0].reshape(bs, g, -1)


def ref_graph_feature(coor, x, k=4):
    bs, c, n = x.shape
    d = ((coor.transpose(1, 2).unsqueeze(2) - coor.transpose(1, 2).unsqueeze(1)) ** 2).sum(-1)
    idx = d.topk(k, dim=-1, largest=False).indices                      # bs n k
    feat = torch.gather(x.unsqueeze(2).expand(-1, -1, n, -1), 3, idx.unsqueeze(1).expand(-1, c, -1, -1))
    xq = x.unsqueeze(-1).expand(-1, -1, -1, k)
    return torch.cat([feat - xq, xq], dim=1)                            # bs 2c n k


def ref_dgcnn(net, f, coor):
    coor, f = coor.transpose(1, 2), net.input_trans(f.transpose(1, 2))
    feats = []
    for layer in (net.layer1, net.layer2, net.layer3, net.layer4):
        f = layer(ref_graph_feature(coor, f)).max(dim=-1)[0]
        feats.append(f)
    return net.layer5(torch.cat(feats, dim=1)).transpose(-1, -2)


def ref_decoder(dec, feat):
    bs, g, c = feat.shape
    feat = feat.reshape(bs * g, c)
    coarse = dec.mlp(feat).reshape(bs * g, dec.num_coarse, 3)
    point = coarse.unsqueeze(2).expand(-1, -1, 4, -1).reshape(bs * g, dec.num_fine, 3).transpose(2, 1)
    lin = torch.linspace(-0.05, 0.05, 2)
    seed = torch.cat([lin.view(1, 2).expand(2, 2).reshape(1, -1), lin.view(2, 1).expand(2, 2).reshape(1, -1)])
    seed = seed.view(1, 2, 4).unsqueeze(2).expand(bs * g, -1, dec.num_coarse, -1).reshape(bs * g, -1, dec.num_fine)
    x = torch.cat([feat.unsqueeze(2).expand(-1, -1, dec.num_fine), seed, point], dim=1)
    fine = dec.final_conv(x) + point
    return coarse.reshape(bs, g, -1, 3), fine.reshape(bs, g, 3, dec.num_fine).transpose(-1, -2)


# ---- structure and checkpoints ----
def test_official_key_names_and_size(pointbert):
    sd = pointbert.state_dict()
    assert sum(p.numel() for p in pointbert.parameters()) == pytest.approx(27.6e6, rel=0.002)
    expect = {"encoder.first_conv.0.weight": (128, 3, 1), "encoder.second_conv.3.weight": (256, 512, 1),
              "dgcnn_1.input_trans.weight": (128, 256, 1), "dgcnn_1.layer1.0.weight": (256, 256, 1, 1),
              "dgcnn_1.layer4.1.weight": (1024,), "dgcnn_1.layer5.0.weight": (8192, 2304, 1),
              "codebook": (8192, 256), "dgcnn_2.layer5.0.weight": (256, 2304, 1),
              "decoder.mlp.0.weight": (1024, 256), "decoder.mlp.4.weight": (24, 1024),
              "decoder.final_conv.0.weight": (512, 261, 1), "decoder.final_conv.6.weight": (3, 512, 1)}
    for key, shape in expect.items():
        assert tuple(sd[key].shape) == shape, key
    assert not any("folding_seed" in k for k in sd)          # not in the official state dict
    assert len(sd) == 75


@pytest.mark.parametrize("wrap,prefix", [("base_model", "module."), ("model", ""), ("base_model", "")])
def test_official_checkpoint_roundtrip_strict(pointbert, clouds, tmp_path, wrap, prefix):
    # Exactly the official layout: no `config` entry, so the loader must rely on the preset.
    sd = {prefix + k: v for k, v in pointbert.state_dict().items()}
    path = tmp_path / "dVAE.pth"
    torch.save({wrap: sd, "optimizer": {}, "epoch": 299, "metrics": {}, "best_metrics": {}}, path)
    loaded = load_official(path, preset="pointbert")
    for k, v in pointbert.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v), k
    tok_a, c_a = pointbert.encode(clouds)
    tok_b, c_b = loaded.encode(clouds)
    assert torch.equal(tok_a, tok_b) and torch.equal(c_a, c_b)
    assert torch.equal(pointbert.decode(tok_a, c_a), loaded.decode(tok_b, c_b))


def test_strict_load_rejects_mismatch(pointbert, tmp_path):
    sd = dict(pointbert.state_dict())
    sd.pop("decoder.mlp.0.bias")
    torch.save({"base_model": sd}, tmp_path / "bad.pth")
    with pytest.raises(RuntimeError, match="Missing key"):
        load_official(tmp_path / "bad.pth", preset="pointbert")
    with pytest.raises(RuntimeError):   # the cpu preset's shapes do not fit the official weights
        load_official(_save_bare(pointbert, tmp_path), preset="cpu")


def _save_bare(model, tmp_path):
    path = tmp_path / "bare.pth"
    torch.save({"base_model": model.state_dict()}, path)
    return path


def test_extract_state_dict_variants():
    t = torch.zeros(1)
    assert extract_state_dict({"model": {"module.a": t}}) == {"a": t}
    assert extract_state_dict({"base_model": {"a": t}, "epoch": 3}) == {"a": t}
    assert extract_state_dict({"module.b.module.c": t}) == {"b.module.c": t}   # only the leading prefix


def test_own_checkpoint_carries_config(tmp_path, clouds):
    torch.manual_seed(3)
    model = DiscreteVAE.from_preset("cpu").eval()
    save_official(model, tmp_path / "w.pth", epoch=5)
    loaded = load_official(tmp_path / "w.pth", preset="pointbert")   # the file's config wins
    assert loaded.config == PRESETS["cpu"]
    assert torch.equal(model.reconstruct(clouds), loaded.reconstruct(clouds))


# ---- fast paths == the official maths ----
def test_pointbert_forward_matches_reference(pointbert, clouds):
    with torch.no_grad():
        nb, centre = pointbert.group_divider(clouds)
        feat = pointbert.encoder(nb)
        assert torch.allclose(feat, ref_encoder(pointbert.encoder, nb), atol=1e-4, rtol=1e-4)
        logits = pointbert.dgcnn_1(feat, centre)
        assert torch.allclose(logits, ref_dgcnn(pointbert.dgcnn_1, feat, centre), atol=1e-3, rtol=1e-4)
        emb = pointbert.codebook[logits.argmax(-1)]
        d = pointbert.dgcnn_2(emb, centre)
        assert torch.allclose(d, ref_dgcnn(pointbert.dgcnn_2, emb, centre), atol=1e-3, rtol=1e-4)
        coarse, fine = pointbert.decoder(d)            # eval: BN folded, per-coarse-point folding
        rc, rf = ref_decoder(pointbert.decoder, d)
        assert torch.allclose(coarse, rc, atol=1e-4) and torch.allclose(fine, rf, atol=1e-3, rtol=1e-4)


def test_training_mode_decoder_matches_reference():
    torch.manual_seed(4)
    model = DiscreteVAE.from_preset("cpu").train()
    feat = torch.randn(3, 64, model.config.decoder_dims)
    coarse, fine = model.decoder(feat)
    rc, rf = ref_decoder(model.decoder, feat)         # same batch statistics in train mode
    assert torch.allclose(fine, rf, atol=1e-4, rtol=1e-4) and torch.allclose(coarse, rc)
    fine.sum().backward()
    assert model.decoder.final_conv[0].weight.grad.abs().sum() > 0


def test_training_mode_dgcnn_matches_reference():
    torch.manual_seed(5)
    model = DiscreteVAE.from_preset("cpu").train()
    _randomise_norm_stats(model)
    f, c = torch.randn(2, 64, model.config.tokens_dims), torch.randn(2, 64, 3)
    assert torch.allclose(model.dgcnn_2(f, c), ref_dgcnn(model.dgcnn_2, f, c), atol=1e-4, rtol=1e-4)


# ---- tokenisation ----
def test_tokens_are_deterministic_and_decode_to_2048_points(clouds):
    torch.manual_seed(6)
    model = DiscreteVAE.from_preset("cpu").eval()
    tok1, c1 = model.encode(clouds)
    torch.manual_seed(123)                 # global RNG state must not matter
    tok2, c2 = model.encode(clouds)
    assert tok1.dtype == torch.long and tok1.shape == (2, 64) and torch.equal(tok1, tok2)
    assert torch.equal(c1, c2) and c1.shape == (2, 64, 3)
    assert tok1.max() < model.num_tokens
    rec = model.decode(tok1, c1)
    assert rec.shape == (2, 2048, 3)
    assert torch.equal(rec, model.decode(tok2, c2))


def test_training_forward_samples_and_losses(clouds):
    torch.manual_seed(7)
    model = DiscreteVAE.from_preset("cpu").train()
    out = model(clouds, temperature=1.0)
    assert out["fine"].shape == (2, 64, 32, 3) and out["coarse"].shape == (2, 64, 8, 3)
    recon, kl = model.get_loss(out)
    assert recon.item() > 0 and kl.item() >= -1e-6
    (recon + 0.1 * kl).backward()
    assert model.codebook.grad is not None and model.encoder.first_conv[0].weight.grad.abs().sum() > 0
    # Gumbel sampling is random in training: two passes differ.
    with torch.no_grad():
        a = model(clouds, temperature=1.0)["whole_fine"]
        b = model(clouds, temperature=1.0)["whole_fine"]
    assert not torch.equal(a, b)


def test_kl_is_zero_for_uniform_usage():
    model = DiscreteVAE(dataclasses.replace(PRESETS["cpu"], num_tokens=64))
    logits = torch.eye(64).unsqueeze(0) * 20   # 64 groups each confidently on a different token
    out = {"coarse": torch.zeros(1, 64, 8, 3), "fine": torch.zeros(1, 64, 32, 3),
           "neighbourhood": torch.zeros(1, 64, 32, 3), "logits": logits}
    _, kl = model.get_loss(out)
    assert abs(kl.item()) < 1e-3
    out["logits"] = torch.zeros(1, 64, 64)
    out["logits"][..., 0] = 20                 # all groups on one token: far from uniform
    assert model.get_loss(out)[1].item() > 1.0


# ---- geometry ----
def test_fps_matches_bruteforce_and_starts_at_zero():
    g = torch.Generator().manual_seed(8)
    x = torch.rand(2, 300, 3, generator=g)
    idx = geo.farthest_point_sample(x, 10)
    for b in range(2):
        chosen = [0]
        d = ((x[b] - x[b, 0]) ** 2).sum(-1)
        for _ in range(9):
            nxt = int(d.argmax())
            chosen.append(nxt)
            d = torch.minimum(d, ((x[b] - x[b, nxt]) ** 2).sum(-1))
        assert idx[b].tolist() == chosen


def test_group_neighbourhoods_are_nearest_points_relative_to_centre():
    g = torch.Generator().manual_seed(9)
    x = torch.rand(1, 500, 3, generator=g)
    nb, centre = geo.group(x, 8, 16)
    assert nb.shape == (1, 8, 16, 3)
    d = ((x[0].unsqueeze(0) - centre[0].unsqueeze(1)) ** 2).sum(-1)        # 8 x 500
    kth = d.sort(dim=1).values[:, 15]
    assert torch.all((nb[0] ** 2).sum(-1) <= kth.unsqueeze(1) + 1e-6)
    assert torch.allclose((nb[0] ** 2).sum(-1).min(1).values, torch.zeros(8))   # the centre itself


def test_chamfer_variants_on_known_sets():
    a = torch.tensor([[[0.0, 0, 0], [1, 0, 0]]])
    b = torch.tensor([[[0.0, 0, 0], [1, 0.5, 0], [5, 0, 0]]])
    # a->b: 0, 0.5 ; b->a: 0, 0.5, 4
    assert geo.chamfer_l1(a, b).item() == pytest.approx((0.25 + 4.5 / 3) / 2, abs=1e-5)
    assert geo.chamfer_l2(a, b).item() == pytest.approx(0.125 + 16.25 / 3, abs=1e-5)
    assert geo.chamfer_l2(a, a).item() == 0.0


def test_normalize_unit_sphere_roundtrip():
    x = torch.randn(3, 100, 3) * 0.02 + torch.tensor([0.6, 0.0, 0.24])
    n, c, r = geo.normalize_unit_sphere(x)
    assert torch.allclose(n.norm(dim=-1).amax(1), torch.ones(3)) and n.mean(1).abs().max() < 1e-5
    assert torch.allclose(n * r + c, x, atol=1e-6)
    assert np.isfinite(n.numpy()).all()


# ---- training: schedule and resume ----
def test_schedules_follow_pointbert_fractions():
    from services.model.train_tokenizer import TrainConfig, kl_weight, learning_rate, temperature
    cfg = TrainConfig(steps=1966)                      # 1/100 of Point-BERT's 196.6k iterations
    assert temperature(cfg, 0) == pytest.approx(1.0)
    assert temperature(cfg, 1000) == pytest.approx(0.0625) and temperature(cfg, 1966) == pytest.approx(0.0625)
    assert 0.0625 < temperature(cfg, 500) < 1.0
    assert kl_weight(cfg, 99) == 0.0 and kl_weight(cfg, 1100) == pytest.approx(0.1)
    assert 0.0 < kl_weight(cfg, 600) < 0.1
    assert learning_rate(cfg, 0) == pytest.approx(cfg.min_lr)
    warm = round(1966 / 30)
    assert learning_rate(cfg, warm) == pytest.approx(cfg.lr, rel=0.01)
    assert learning_rate(cfg, 1966) == pytest.approx(cfg.min_lr)


def test_training_resumes_exactly(tmp_path):
    from services.model.train_tokenizer import TrainConfig, train
    tiny = {"num_tokens": 32, "encoder_dims": 16, "tokens_dims": 8, "decoder_dims": 16,
            "enc_hidden": [8, 16, 16], "dgcnn_width": 8, "mlp_hidden": 16, "fold_hidden": 8}

    def cfg(out):
        return TrainConfig(steps=4, batch=2, corpus_size=16, heldout_size=8, val_every=2, ckpt_every_s=1e9,
                           out=str(out), overrides=tiny, device="cpu")   # bit-equal resume: the CPU

    straight = torch.load(train(cfg(tmp_path / "a"), progress=False), weights_only=False)
    train(cfg(tmp_path / "b"), progress=False, stop_at=2)
    assert torch.load(tmp_path / "b" / "ckpt-last.pth", weights_only=False)["step"] == 2
    resumed = torch.load(train(cfg(tmp_path / "b"), progress=False), weights_only=False)
    assert resumed["step"] == straight["step"] == 4
    for k, v in straight["base_model"].items():
        assert torch.equal(v, resumed["base_model"][k]), k
    assert resumed["recon_ema"] == straight["recon_ema"] is not None   # checkpointed, not restarted


def test_a_stop_signal_mid_training_saves_the_step_it_ends_and_the_run_resumes_exactly(tmp_path, monkeypatch):
    """Ctrl-C or SIGTERM kept only the last timed checkpoint (every 180 s): a young run lost everything. The
    signal is held to the end of its step, that step is saved, then the signal acts as it would have."""
    import os
    import signal

    from services.model import train_tokenizer
    from services.model.train_tokenizer import TrainConfig, train
    tiny = {"num_tokens": 32, "encoder_dims": 16, "tokens_dims": 8, "decoder_dims": 16,
            "enc_hidden": [8, 16, 16], "dgcnn_width": 8, "mlp_hidden": 16, "fold_hidden": 8}

    def cfg(out):
        return TrainConfig(steps=4, batch=2, corpus_size=16, heldout_size=8, val_every=2, ckpt_every_s=1e9,
                           out=str(out), overrides=tiny, device="cpu")

    straight = torch.load(train(cfg(tmp_path / "a"), progress=False), weights_only=False)
    batch_at = train_tokenizer.batch_at

    def interrupted_in_step_one(data, c, step):
        if step == 1:
            os.kill(os.getpid(), signal.SIGINT)   # arrives in the middle of step 1
        return batch_at(data, c, step)
    monkeypatch.setattr(train_tokenizer, "batch_at", interrupted_in_step_one)
    # Python's own Ctrl-C handler, whatever an earlier test in this process left installed.
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            train(cfg(tmp_path / "b"), progress=False)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler   # the handlers are back
    finally:
        signal.signal(signal.SIGINT, before)
    assert torch.load(tmp_path / "b" / "ckpt-last.pth", weights_only=False)["step"] == 2   # step 1 finished
    monkeypatch.setattr(train_tokenizer, "batch_at", batch_at)
    resumed = torch.load(train(cfg(tmp_path / "b"), progress=False), weights_only=False)
    for k, v in straight["base_model"].items():
        assert torch.equal(v, resumed["base_model"][k]), k


def test_training_resume_refuses_other_settings_and_unreadable_checkpoints(tmp_path, capsys):
    from sculptbot.runtime.output_lock import OutputBusy, OutputLock
    from services.model.checkpoints import CheckpointError
    from services.model.train_tokenizer import TrainConfig, train
    tiny = {"num_tokens": 32, "encoder_dims": 16, "tokens_dims": 8, "decoder_dims": 16,
            "enc_hidden": [8, 16, 16], "dgcnn_width": 8, "mlp_hidden": 16, "fold_hidden": 8}
    out = tmp_path / "tok"

    def cfg(**kw):
        return TrainConfig(**{**dict(steps=4, batch=2, corpus_size=16, heldout_size=8, val_every=2, out=str(out),
                                     overrides=tiny, device="cpu"), **kw})

    train(cfg(), progress=False, stop_at=2)
    with pytest.raises(SystemExit, match=r"ckpt-last.pth was trained with batch 2 \(now 4\), lr 0.001 \(now 0.05\), "
                                         r"weight_decay 0.0005 \(now 0.0\), kl_target 0.1 \(now 0.2\), seed 0 "
                                         r"\(now 9\), heldout_size 8 \(now 16\); give the same flags"):
        train(cfg(batch=4, lr=0.05, seed=9, weight_decay=0.0, kl_target=0.2, heldout_size=16), progress=False)
    with pytest.raises(SystemExit, match=r"holds a different model config: num_tokens 32 \(now 64\) "):
        train(cfg(overrides={**tiny, "num_tokens": 64}), progress=False)
    assert not list(out.glob("corpus_heldout_16_*"))             # refused before making anything
    with OutputLock(str(out), "train tokenizer"):
        with pytest.raises(OutputBusy, match=r"tok is being written by train tokenizer"):
            train(cfg(), progress=False)

    capsys.readouterr()
    assert torch.load(train(cfg(steps=5), progress=False), weights_only=False)["step"] == 5   # --steps may grow
    assert "warning: resuming a 4-step run at step 2 as 5 steps" in capsys.readouterr().err   # and says so
    (out / "ckpt-last.pth").write_bytes((out / "ckpt-last.pth").read_bytes()[:2000])
    with pytest.raises(CheckpointError, match=r"tok/ckpt-last.pth: not a readable train tokenizer checkpoint "
                                              r"\(.+\).*move it away to start over"):
        train(cfg(steps=5), progress=False)


def test_shipped_weights_reconstruct_clay():
    """The committed tokenizer loads strictly and reconstructs simulated clay it never saw."""
    from sculptbot.apps.tokenizer_eval import CLAY_CACHE, WEIGHTS, load_tokenizer, reconstruction_errors
    model = load_tokenizer()
    assert model.config == PRESETS["cpu"] and WEIGHTS.stat().st_size < 20e6
    data = np.load(CLAY_CACHE)
    clouds = torch.from_numpy(np.stack([data["start"][0], data["two_grasps"][0]]))
    err = reconstruction_errors(model, clouds)
    assert np.all(err["mm"] < 2.5), err["mm"]              # model card: 1.92 mm mean over 12 clouds
    assert np.array_equal(err["mm"], reconstruction_errors(model, clouds)["mm"])
