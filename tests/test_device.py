"""`--device auto|cpu|cuda` (services/model/device.py): what each name picks, the errors a user sees, and that
the model's tensors follow the device they are given. There is no GPU here, so the last is checked on
torch's "meta" device: any tensor the code creates on the CPU instead of its input's device makes an op
mixing the two fail, exactly as it would on CUDA."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from services.model.approximator import ApproximatorConfig, knn_edges, push_by_fingers
from services.model.device import device_or_exit, pick_device
from services.model.dvae import DiscreteVAE
from services.model.dynamics import DynamicsModel, cd_to_target, normalized_actions, to_scaled
from tests.conftest import refused
from tests.test_dynamics import cylinder

META = torch.device("meta")


def test_auto_takes_cuda_only_when_torch_sees_a_gpu(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert pick_device("auto") == torch.device("cpu") and pick_device("cpu") == torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    assert pick_device("auto") == torch.device("cuda") and pick_device("cuda:0") == torch.device("cuda:0")
    with pytest.raises(ValueError, match="1 CUDA device"):
        pick_device("cuda:1")


def test_unavailable_or_unknown_devices_are_refused_with_the_reason(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError, match=r"--device cuda: torch sees no CUDA GPU here"):
        pick_device("cuda")
    with pytest.raises(ValueError, match=r"expected one of auto, cpu, cuda"):
        pick_device("gpu")
    with pytest.raises(SystemExit, match=r"^sculptbot train dynamics: --device cuda: torch sees no CUDA GPU"):
        device_or_exit("cuda", "sculptbot train dynamics")


def test_the_commands_take_the_flag_and_refuse_cuda_without_a_gpu(monkeypatch, capsys):
    from sculptbot.apps.cli import build_parser
    assert build_parser("train").parse_args(["train", "dynamics"]).device == "auto"
    assert build_parser("train").parse_args(["train", "tokenizer"]).device == "auto"
    assert build_parser("eval").parse_args(["eval", "dynamics"]).device == "cpu"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for argv in (["train", "dynamics", "--device", "cuda"], ["train", "tokenizer", "--device", "cuda"],
                 ["eval", "dynamics", "--device", "cuda"]):
        refused(capsys, f"^sculptbot {argv[0]} {argv[1]}: error: --device cuda: .*no CUDA GPU", argv)


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    m = DynamicsModel(DiscreteVAE.from_preset("cpu").eval())
    for p in m.predictor.head[2].parameters():
        torch.nn.init.normal_(p, std=0.01)
    return m


def test_the_model_forward_path_keeps_to_its_inputs_device():
    """Encoding, the predictor, the decoder, the scaled frame and the CD on meta tensors, as the service and
    training run them (the approximator's relaxation branches on values, which meta tensors do not have:
    its graph and finger push are checked alone)."""
    m = DynamicsModel(DiscreteVAE.from_preset("cpu").eval()).to(META)
    state = torch.empty(2048, 3, device=META)
    actions = torch.empty(6, 5, device=META)
    code = m.encode_state(state)
    assert all(v.device == META for v in code.values())
    feats, centres = m.features(code, torch.empty(6, m.tokenizer.num_group, 3, device=META), actions, True)
    for stride in (1, 4):
        fine = m.decode_fine(feats, stride)
        cd = cd_to_target(to_scaled(fine.flatten(1, 2)), to_scaled(torch.empty(512, 3, device=META)))
        assert fine.device == cd.device == META and cd.shape == (6,)
    assert normalized_actions(actions.double()).device == META
    edges = knn_edges(torch.empty(64, 3, device=META), 4)
    pushed, held = push_by_fingers(torch.empty(64, 3, device=META), actions, ApproximatorConfig())
    assert edges.device == pushed.device == held.device == META


def test_the_service_on_auto_without_a_gpu_is_the_cpu_service(model, tmp_path, monkeypatch):
    from sculptbot.interfaces import PredictReply, PredictRequest, ScoreReply, ScoreRequest
    from sculptbot.runtime.service import Harness
    from services.model.dynamics import save_model
    from services.model.service import ModelService
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    path = tmp_path / "dyn.pt"
    save_model(model, path, train_transitions=0, dataset="none")
    rng = np.random.default_rng(0)
    state = cylinder(rng)
    actions = np.array([[0.6, 0.0, 0.23, 0.0, 0.03], [0.595, 0.005, 0.235, 45.0, 0.02]])
    replies = {}
    for device in ("cpu", "auto"):
        svc = ModelService(ModelService.Config(weights=str(path), chunk=2, device=device))
        h = Harness(svc)
        assert svc.health()[1]["device"] == "cpu"
        pred = h.query("predict", PredictRequest(state=state, actions=actions))
        score = h.query("score", ScoreRequest(state=state, target=state, actions=actions, points=512))
        assert isinstance(pred, PredictReply) and isinstance(score, ScoreReply)
        replies[device] = (pred.clouds, score.cd)
    assert np.array_equal(replies["cpu"][0], replies["auto"][0]) and np.array_equal(replies["cpu"][1], replies["auto"][1])


def test_a_service_asked_for_cuda_without_one_fails_to_start_saying_why(model, tmp_path, monkeypatch):
    from sculptbot.runtime.service import Harness
    from services.model.dynamics import save_model
    from services.model.service import ModelService
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    save_model(model, tmp_path / "dyn.pt", train_transitions=0, dataset="none")
    with pytest.raises(ValueError, match="model service config device: cuda: torch sees no CUDA GPU"):
        Harness(ModelService(ModelService.Config(weights=str(tmp_path / "dyn.pt"), device="cuda")))


def test_a_training_step_of_either_model_keeps_to_its_device(tmp_path):
    """The tokenizer's loss (Gumbel-softmax forward, reconstruction and KL) and the predictor's loss terms on
    meta tensors: the training loops move the model and these inputs, and nothing else may stay behind."""
    from services.model import dataset as ds
    from services.model.train_dynamics import loss_terms
    from tests.test_dynamics import make_dataset
    tok = DiscreteVAE.from_preset("cpu").to(META).train()
    recon, kl = tok.get_loss(tok(torch.empty(2, 2048, 3, device=META), temperature=0.5, hard=False))
    assert recon.device == kl.device == META

    data = ds.load(make_dataset(tmp_path / "data.npz", trajectories=1, steps=2))
    m = DynamicsModel(DiscreteVAE.from_preset("cpu").eval()).to(META).train()
    g, t, r = m.tokenizer.num_group, len(data), 2
    cache = {"tokens": torch.zeros(t, r, g, dtype=torch.long, device=META),
             "c": torch.empty(t, r, 1, 3, device=META), "r": torch.empty(t, r, 1, 1, device=META),
             **{k: torch.empty(t, r, g, 3, device=META) for k in ("u", "approx_u", "gt_u")}}
    terms = loss_terms(m, data, cache, np.array([0, 1]), np.array([1, 0]), "approximator", [0, 0, 1])
    assert set(terms) == {"coarse", "fine", "whole", "centres"} and all(v.device == META for v in terms.values())
