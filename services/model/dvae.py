"""Point-BERT discrete VAE (Yu et al. 2022) in plain PyTorch, as used by SculptBot as a frozen tokenizer.

The module tree and parameter names follow the official `models/dvae.py` exactly, so the `pointbert`
preset loads the official `dVAE.pth` strictly (`load_official`). Sizes are configurable; the `cpu` preset
(the default) is small enough to train on a 2-core CPU and to decode 2500 clouds in a planning step.

Two exact rewrites make CPU inference cheaper without changing the state dict:
- edge conv: W [x_j - x_i, x_i] = W_a x_j + (W_b - W_a) x_i, so the 1x1 conv runs per node, not per edge;
- folding: the first fine conv's weight splits into feature / seed / coarse columns; the feature part is
  computed once per patch instead of once per fine point.
"""
from __future__ import annotations

import dataclasses
import pickle
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from services.model.geometry import chamfer_l1, group, knn

DGCNN_K = 4          # official: knn_cuda KNN(k=4), the query point itself included
GN_GROUPS = 4


@dataclass(frozen=True)
class DVAEConfig:
    num_group: int = 64
    group_size: int = 32
    num_tokens: int = 8192
    encoder_dims: int = 256       # encoder output = dgcnn_1 input
    tokens_dims: int = 256        # codebook vector size = dgcnn_2 input
    decoder_dims: int = 256       # dgcnn_2 output = decoder input
    enc_hidden: tuple[int, int, int] = (128, 256, 512)   # first_conv mid, first_conv out, second_conv mid
    dgcnn_width: int = 256        # official 256: input_trans -> 128, layers 256, 512, 512, 1024 (sum 2304)
    mlp_hidden: int = 1024        # decoder coarse MLP
    fold_hidden: int = 512        # decoder final_conv width
    num_fine: int = 32            # decoded points per patch (official: group_size); 4 per coarse point

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "DVAEConfig":
        d = dict(d)
        d["enc_hidden"] = tuple(d["enc_hidden"])
        return cls(**d)


PRESETS: dict[str, DVAEConfig] = {
    # Official ShapeNet55 dvae.yaml dimensions, 27.6 M parameters.
    "pointbert": DVAEConfig(),
    # CPU tokenizer: same structure and granularity (64 groups x 32 points, 2048 decoded points),
    # narrower everywhere; sized by measurement (benchmarks/bench_tokenizer.py, MODEL_CARD_tokenizer.md).
    "cpu": DVAEConfig(num_tokens=1024, encoder_dims=128, tokens_dims=64, decoder_dims=96,
                      enc_hidden=(32, 64, 128), dgcnn_width=32, mlp_hidden=128, fold_hidden=32),
}
DEFAULT_PRESET = "cpu"


def pointwise(seq: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """Apply a Sequential of 1x1 Conv1d / BatchNorm1d / ReLU to channels-last rows x (M, C).
    Same maths as the official (C, N) layout, 5-8x faster on CPU for short point sets (GEMM not conv)."""
    for mod in seq:
        if isinstance(mod, nn.Conv1d):
            x = F.linear(x, mod.weight[:, :, 0], mod.bias)
        else:                                  # BatchNorm1d takes (M, C) with the same statistics
            x = mod(x)
    return x


class Encoder(nn.Module):
    """Mini-PointNet over one patch: per-point MLP, max, concat global to local, MLP, max."""

    def __init__(self, encoder_channel: int, hidden: tuple[int, int, int]):
        super().__init__()
        h1, h2, h3 = hidden
        self.encoder_channel = encoder_channel
        self.first_conv = nn.Sequential(nn.Conv1d(3, h1, 1), nn.BatchNorm1d(h1), nn.ReLU(inplace=True),
                                        nn.Conv1d(h1, h2, 1))
        self.second_conv = nn.Sequential(nn.Conv1d(2 * h2, h3, 1), nn.BatchNorm1d(h3), nn.ReLU(inplace=True),
                                         nn.Conv1d(h3, encoder_channel, 1))

    def forward(self, point_groups: torch.Tensor) -> torch.Tensor:   # B G M 3 -> B G C
        bsz, g, n, _ = point_groups.shape
        feature = pointwise(self.first_conv, point_groups.reshape(bsz * g * n, 3)).view(bsz * g, n, -1)
        glob = feature.amax(dim=1, keepdim=True)
        # Official concat order: [global, local].
        feature = torch.cat([glob.expand(-1, n, -1), feature], dim=2).view(bsz * g * n, -1)
        feature = pointwise(self.second_conv, feature).view(bsz * g, n, -1)
        return feature.amax(dim=1).reshape(bsz, g, self.encoder_channel)


def _edge_layer(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, kernel_size=1, bias=False), nn.GroupNorm(GN_GROUPS, cout),
                         nn.LeakyReLU(negative_slope=0.2))


class DGCNN(nn.Module):
    """Four edge-conv layers on the kNN graph of the group centres, then a 1x1 conv on their concat."""

    def __init__(self, encoder_channel: int, output_channel: int, width: int = 256):
        super().__init__()
        c = width
        self.input_trans = nn.Conv1d(encoder_channel, c // 2, 1)
        self.layer1 = _edge_layer(c, c)
        self.layer2 = _edge_layer(2 * c, 2 * c)
        self.layer3 = _edge_layer(4 * c, 2 * c)
        self.layer4 = _edge_layer(4 * c, 4 * c)
        self.layer5 = nn.Sequential(nn.Conv1d(9 * c, output_channel, kernel_size=1, bias=False),
                                    nn.GroupNorm(GN_GROUPS, output_channel), nn.LeakyReLU(negative_slope=0.2))

    @staticmethod
    def _edge_conv(layer: nn.Sequential, f: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """f (B, C, N), idx (B, N, k) -> (B, C', N). Same result as conv on [x_j - x_i, x_i] edges."""
        conv, norm, act = layer
        w = conv.weight.flatten(1)                                   # C' x 2C
        cin = f.shape[1]
        w_a, w_b = w[:, :cin], w[:, cin:]
        p = torch.matmul(w_a, f)                                     # B C' N  (neighbour term)
        q = torch.matmul(w_b - w_a, f)                               # B C' N  (centre term)
        bsz, n, k = idx.shape
        # Built directly in (B, C', N, k) layout so GroupNorm runs on a contiguous tensor.
        e = torch.gather(p, 2, idx.reshape(bsz, 1, n * k).expand(-1, p.shape[1], -1)).view(bsz, -1, n, k)
        e = norm(e + q.unsqueeze(-1))
        return act(e).amax(dim=-1)

    def forward(self, f: torch.Tensor, coor: torch.Tensor) -> torch.Tensor:   # B G C, B G 3 -> B G C'
        idx = knn(coor, coor, DGCNN_K)
        f = self.input_trans(f.transpose(1, 2))
        feats = []
        for layer in (self.layer1, self.layer2, self.layer3, self.layer4):
            f = self._edge_conv(layer, f, idx)
            feats.append(f)
        return self.layer5(torch.cat(feats, dim=1)).transpose(1, 2)


class Decoder(nn.Module):
    """Per patch: an MLP gives num_fine/4 coarse points; a folding conv turns each into 4 fine points
    (2x2 seed grid on linspace(-0.05, 0.05)) offset from it."""

    grid_size = 2

    def __init__(self, encoder_channel: int, num_fine: int, mlp_hidden: int = 1024, fold_hidden: int = 512):
        super().__init__()
        if num_fine % 4:
            raise ValueError("num_fine must be a multiple of 4 (2x2 folding grid)")
        self.num_fine = num_fine
        self.num_coarse = num_fine // 4
        self.mlp = nn.Sequential(nn.Linear(encoder_channel, mlp_hidden), nn.ReLU(inplace=True),
                                 nn.Linear(mlp_hidden, mlp_hidden), nn.ReLU(inplace=True),
                                 nn.Linear(mlp_hidden, 3 * self.num_coarse))
        self.final_conv = nn.Sequential(nn.Conv1d(encoder_channel + 3 + 2, fold_hidden, 1),
                                        nn.BatchNorm1d(fold_hidden), nn.ReLU(inplace=True),
                                        nn.Conv1d(fold_hidden, fold_hidden, 1),
                                        nn.BatchNorm1d(fold_hidden), nn.ReLU(inplace=True),
                                        nn.Conv1d(fold_hidden, 3, 1))
        lin = torch.linspace(-0.05, 0.05, self.grid_size)
        a = lin.view(1, -1).expand(self.grid_size, -1).reshape(-1)
        b = lin.view(-1, 1).expand(-1, self.grid_size).reshape(-1)
        # Not persistent: the official state dict has no folding seed.
        self.register_buffer("folding_seed", torch.stack([a, b]), persistent=False)   # 2 x 4

    def forward(self, feature: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """feature (B, G, C) -> coarse (B, G, num_coarse, 3), fine (B, G, num_fine, 3), patch-relative."""
        bsz, g, c = feature.shape
        feature = feature.reshape(bsz * g, c)
        coarse = self.mlp(feature).reshape(bsz * g, self.num_coarse, 3)
        if not self.training:
            return coarse.reshape(bsz, g, self.num_coarse, 3), self._fold_eval(feature, coarse).reshape(
                bsz, g, self.num_fine, 3)
        s = self.grid_size ** 2
        # Fine point order matches the official (coarse point m, seed s) -> index m * 4 + s.
        point = coarse.unsqueeze(2).expand(-1, -1, s, -1).reshape(bsz * g, self.num_fine, 3)
        seed = self.folding_seed.t().unsqueeze(0).expand(self.num_coarse, -1, -1).reshape(self.num_fine, 2)
        conv0 = self.final_conv[0]
        w = conv0.weight[:, :, 0]                                    # H x (C + 2 + 3)
        per_patch = feature @ w[:, :c].t() + conv0.bias              # BG x H, shared by the patch's points
        per_point = seed @ w[:, c:c + 2].t()                         # num_fine x H
        h = per_patch.unsqueeze(1) + per_point.unsqueeze(0) + point @ w[:, c + 2:].t()   # BG N H
        h = pointwise(self.final_conv[1:], h.reshape(bsz * g * self.num_fine, -1))
        fine = h.view(bsz * g, self.num_fine, 3) + point
        return coarse.reshape(bsz, g, self.num_coarse, 3), fine.reshape(bsz, g, self.num_fine, 3)


    def _fold_eval(self, feature: torch.Tensor, coarse: torch.Tensor, stride: int = 1) -> torch.Tensor:
        """Inference folding, same maths as the training path: eval BatchNorm folded into the conv before it,
        the coarse-point term computed once per coarse point (it is shared by its 4 seeds), sums in place
        (each pass over the (patches x points x width) block costs a memory round trip on these CPUs).
        stride 2 or 4 keeps every stride-th seed (fine point m * 4 + s is coarse point m folded with seed s),
        computing only those: fine[:, ::stride] of stride 1."""
        if 4 % stride:
            raise ValueError("stride must be 1, 2 or 4")
        fc = self.final_conv
        c = feature.shape[1]
        w0, b0 = _fold_bn(fc[0], fc[1])
        seeds = self.folding_seed.t()[::stride]                                      # S 2
        h = (coarse @ w0[:, c + 2:].t()).add_(torch.addmm(b0, feature, w0[:, :c].t()).unsqueeze(1))   # BG M H
        per_seed = seeds @ w0[:, c:c + 2].t()                                        # S H
        h = h.add_(per_seed) if len(seeds) == 1 else h.unsqueeze(2) + per_seed.view(1, 1, len(seeds), -1)
        h = h.relu_().view(-1, w0.shape[0])                                          # BG*M*S H
        w1, b1 = _fold_bn(fc[3], fc[4])
        h = torch.addmm(b1, h, w1.t()).relu_()
        off = torch.addmm(fc[6].bias, h, fc[6].weight[:, :, 0].t())
        return (off.view(coarse.shape[0], self.num_coarse, len(seeds), 3) + coarse.unsqueeze(2)).flatten(1, 2)

    def fine(self, feature: torch.Tensor, stride: int = 1) -> torch.Tensor:
        """Inference: feature (B, G, C) -> fine points (B, G, num_fine / stride, 3), patch-relative."""
        bsz, g, c = feature.shape
        f = feature.reshape(bsz * g, c)
        return self._fold_eval(f, self.mlp(f).reshape(bsz * g, self.num_coarse, 3), stride).reshape(bsz, g, -1, 3)


def _fold_bn(conv: nn.Conv1d, bn: nn.BatchNorm1d) -> tuple[torch.Tensor, torch.Tensor]:
    """(W, b) of conv followed by eval-mode BatchNorm, as one affine map."""
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    return conv.weight[:, :, 0] * scale[:, None], (conv.bias - bn.running_mean) * scale + bn.bias


class DiscreteVAE(nn.Module):
    def __init__(self, config: DVAEConfig | None = None):
        super().__init__()
        cfg = self.config = config or PRESETS[DEFAULT_PRESET]
        self.num_group, self.group_size, self.num_tokens = cfg.num_group, cfg.group_size, cfg.num_tokens
        self.encoder = Encoder(cfg.encoder_dims, cfg.enc_hidden)
        self.dgcnn_1 = DGCNN(cfg.encoder_dims, cfg.num_tokens, cfg.dgcnn_width)
        self.codebook = nn.Parameter(torch.randn(cfg.num_tokens, cfg.tokens_dims))
        self.dgcnn_2 = DGCNN(cfg.tokens_dims, cfg.decoder_dims, cfg.dgcnn_width)
        self.decoder = Decoder(cfg.decoder_dims, cfg.num_fine, cfg.mlp_hidden, cfg.fold_hidden)

    @classmethod
    def from_preset(cls, name: str = DEFAULT_PRESET, **overrides) -> "DiscreteVAE":
        return cls(dataclasses.replace(PRESETS[name], **overrides))

    # -- pieces -------------------------------------------------------------------------------------
    def group_divider(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return group(points, self.num_group, self.group_size)

    def logits(self, neighbourhood: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
        return self.dgcnn_1(self.encoder(neighbourhood), centre)            # B G num_tokens

    def decode_embeddings(self, emb: torch.Tensor, centre: torch.Tensor) -> dict[str, torch.Tensor]:
        """Token embeddings (B, G, tokens_dims) at centres (B, G, 3) -> patches and whole clouds."""
        coarse, fine = self.decoder(self.dgcnn_2(emb, centre))
        c = centre.unsqueeze(2)
        return {"coarse": coarse, "fine": fine,
                "whole_coarse": (coarse + c).flatten(1, 2), "whole_fine": (fine + c).flatten(1, 2)}

    # -- deterministic tokenisation (planning, replay) ------------------------------------------------
    @torch.no_grad()
    def encode(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Unit-sphere clouds (B, N, 3) -> argmax tokens (B, G) and centres (B, G, 3). No sampling:
        the same cloud always gives the same tokens (the maintainers' advice for deterministic use)."""
        neighbourhood, centre = self.group_divider(points)
        return self.logits(neighbourhood, centre).argmax(-1), centre

    @torch.no_grad()
    def decode(self, tokens: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
        """Tokens (B, G) at centres (B, G, 3) -> reconstructed cloud (B, G * num_fine, 3)."""
        return self.decode_embeddings(self.codebook[tokens], centre)["whole_fine"]

    @torch.no_grad()
    def reconstruct(self, points: torch.Tensor) -> torch.Tensor:
        return self.decode(*self.encode(points))

    # -- training -----------------------------------------------------------------------------------
    def forward(self, points: torch.Tensor, temperature: float = 1.0, hard: bool = False) -> dict:
        """Training pass (official): Gumbel-softmax over the logits, soft (hard=False) as in Point-BERT."""
        neighbourhood, centre = self.group_divider(points)
        logits = self.logits(neighbourhood, centre)
        soft_one_hot = F.gumbel_softmax(logits, tau=temperature, dim=2, hard=hard)
        out = self.decode_embeddings(soft_one_hot @ self.codebook, centre)
        out.update(neighbourhood=neighbourhood, centre=centre, logits=logits)
        return out

    def get_loss(self, out: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """(reconstruction, KL) as in Point-BERT: CD-L1 of coarse and of fine patches against the
        ground-truth patch, and F.kl_div(log mean-softmax over groups, log uniform, log_target=True)."""
        bg = out["coarse"].shape[0] * out["coarse"].shape[1]
        gt = out["neighbourhood"].reshape(bg, -1, 3)
        recon = chamfer_l1(out["coarse"].reshape(bg, -1, 3), gt) + chamfer_l1(out["fine"].reshape(bg, -1, 3), gt)
        log_qy = torch.log(F.softmax(out["logits"], dim=-1).mean(dim=1))
        log_uniform = torch.full_like(log_qy, -torch.log(torch.tensor(float(self.num_tokens))).item())
        kl = F.kl_div(log_qy, log_uniform, None, None, "batchmean", log_target=True)
        return recon, kl


# -- checkpoints ------------------------------------------------------------------------------------
def extract_state_dict(ckpt: dict) -> dict[str, torch.Tensor]:
    """Official loaders accept 'model' or 'base_model' (or a bare state dict) and strip 'module.'."""
    for key in ("model", "base_model"):
        if isinstance(ckpt.get(key), dict):
            ckpt = ckpt[key]
            break
    return {k.replace("module.", "", 1) if k.startswith("module.") else k: v for k, v in ckpt.items()}


def save_official(model: DiscreteVAE, path, epoch: int = -1, metrics: dict | None = None, **extra) -> None:
    """The official checkpoint layout; `config` is ours (the official loader ignores extra keys)."""
    torch.save({"base_model": model.state_dict(), "optimizer": None, "epoch": epoch,
                "metrics": metrics or {}, "best_metrics": {}, "config": model.config.to_dict(), **extra}, path)


def load_official(path, preset: str | DVAEConfig = "pointbert", map_location="cpu") -> DiscreteVAE:
    """Load a dVAE checkpoint strictly. Uses the file's own `config` if present, else the preset."""
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=False)
    except (pickle.UnpicklingError, RuntimeError, EOFError) as exc:   # not a torch file at all, or cut short
        raise ValueError(f"{path}: not a tokenizer weights file ({type(exc).__name__}: {exc})") from None
    cfg = ckpt.get("config") if isinstance(ckpt, dict) else None
    if cfg is not None:
        config = DVAEConfig.from_dict(cfg)
    else:
        config = PRESETS[preset] if isinstance(preset, str) else preset
    model = DiscreteVAE(config)
    model.load_state_dict(extract_state_dict(ckpt), strict=True)
    return model.eval()
