"""Latent dynamics model (SculptBot's DGCNN token predictor) on the frozen dVAE tokenizer.

state cloud (robot frame) --normalise--> dVAE tokens at 64 centres --frozen dgcnn_2--> per-patch decoder
features. For a batch of actions, the next-state centres come from the centroid approximator (planning) or
from FPS on the true next state (teacher forcing, as the paper's final models were trained). A small DGCNN on
the kNN graph of the next centres turns [source patch features, geometry, action] into decoder features
(residual: the identity is "each patch keeps its shape") and a small correction of each next centre (the
approximator's centres are rough); the frozen folding decoder turns the features into 64 x 32 points, one
patch around each corrected centre.

Frames. Everything inside runs in the STATE's unit-sphere frame: u = (p - c_s) / r_s with the state's own
centroid c_s and max radius r_s (what the dVAE sees for the state). The next state is predicted in that
same frame, so its cloud maps back to the robot frame exactly with (c_s, r_s): no estimate of the next
state's centroid or scale is needed, and squeezing shows up as patches moving inside the frame.

Source patch of each next centre: with approximator centres, node i is where the state's centre i went
(one-to-one); FPS centres of the true next state have no such correspondence, so each takes the nearest state
centre's features (the paper's code fed the state tokens in FPS order, unrelated to the next centres).

Edge conv (no normalisation layers, LeakyReLU): W [x_j - x_i, x_i] = W_a x_j + (W_b - W_a) x_i, and since
LeakyReLU is increasing, max_j act(W_a x_j + c_i) = act(max_j W_a x_j + c_i): per node, not per edge.
"""
from __future__ import annotations

from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from services.model.checkpoints import torch_save
from services.model.approximator import FINGER_HEIGHT, ApproximatorConfig, knn_edges, push_by_fingers
from services.model.dataset import ACTION_HI, ACTION_LO
from services.model.dvae import DiscreteVAE, DVAEConfig
from services.model.geometry import gather_points, knn, normalize_unit_sphere, square_distance
from services.model.configs import DynamicsConfig  # noqa: F401  (torch-free: the CLI reads it)
from services.model.configs import DEFAULT_WEIGHTS, WEIGHTS_DIR  # noqa: F401  (callers import them here)

TOKENIZER_WEIGHTS = WEIGHTS_DIR / "tokenizer_cpu.pth"
TOKENIZER_FALLBACK = Path("out/tokenizer/ckpt-last.pth")
SCALED_ORIGIN = torch.tensor([0.6, 0.0, 0.24])   # the planner's frame: (p - origin) * 10
GEOM_DIMS = 17
CENTROID_MODES = ("approximator", "gt")


class TokenPredictor(nn.Module):
    def __init__(self, feat_dims: int, cfg: DynamicsConfig = DynamicsConfig()):
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        self.inp = nn.Linear(feat_dims + GEOM_DIMS, w)
        self.edges = nn.ModuleList([nn.Linear(2 * w, w) for _ in range(cfg.layers)])
        self.feat_dims = feat_dims
        # Outputs: a residual on the source features and a correction of the node's centre (state frame).
        self.head = nn.Sequential(nn.Linear(w * cfg.layers + w, cfg.hidden), nn.LeakyReLU(0.2),
                                  nn.Linear(cfg.hidden, feat_dims + 3))
        nn.init.zeros_(self.head[2].weight)   # start from the identity: patches keep shape and centre
        nn.init.zeros_(self.head[2].bias)

    def forward(self, f_src: torch.Tensor, geom: torch.Tensor, coor: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """f_src (B, G, F), geom (B, G, GEOM_DIMS), coor (B, G, 3) -> decoder features (B, G, F) and
        corrected centres (B, G, 3)."""
        bsz, g, _ = coor.shape
        k = self.cfg.k
        # Neighbour rows of the flattened (B * G, C) features: one index_select per layer (a batched gather
        # with an expanded index is several times slower on CPU, and gives the same values).
        idx = (knn(coor, coor, k) + torch.arange(bsz, device=coor.device).view(bsz, 1, 1) * g).reshape(-1)
        h = F.leaky_relu(self.inp(torch.cat([f_src, geom], -1)), 0.2)
        feats = [h]
        for lin in self.edges:
            c = h.shape[-1]
            w_a, w_b = lin.weight[:, :c], lin.weight[:, c:]
            p = h @ w_a.t()
            q = torch.addmm(lin.bias, h.reshape(-1, c), (w_b - w_a).t()).view(bsz, g, -1)
            pmax = p.reshape(bsz * g, -1).index_select(0, idx).view(bsz, g, k, -1).amax(2)
            h = F.leaky_relu(pmax + q, 0.2)
            feats.append(h)
        out = self.head(torch.cat(feats, -1))
        return f_src + out[..., :self.feat_dims], coor + out[..., self.feat_dims:]


def normalized_actions(actions: torch.Tensor) -> torch.Tensor:
    """(B, 5) -> (B, 7): the paper's [0, 1] normalisation, plus sin/cos of 2 rz (rz = -90 and 90 are the
    same yaw for the symmetric gripper; the plain normalised value jumps there)."""
    lo = torch.as_tensor(ACTION_LO, dtype=actions.dtype, device=actions.device)
    hi = torch.as_tensor(ACTION_HI, dtype=actions.dtype, device=actions.device)
    th2 = torch.deg2rad(actions[:, 3:4]) * 2
    return torch.cat([(actions - lo) / (hi - lo), torch.sin(th2), torch.cos(th2)], -1)


def geometry_features(next_u: torch.Tensor, src_u: torch.Tensor, actions: torch.Tensor,
                      centre: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
    """Per node: next centre (state frame), its displacement from its source centre, its position in the
    grasp frame (along the closing axis, along the faces, above the fingertips; 3 cm units), its distance
    outside the final finger face (1 cm units), and the normalised action. -> (B, G, 17)."""
    a = actions.to(next_u.dtype)
    p = next_u * radius + centre                          # robot frame
    th = torch.deg2rad(a[:, 3])
    cos, sin = torch.cos(th)[:, None], torch.sin(th)[:, None]
    rx, ry = p[..., 0] - a[:, 0:1], p[..., 1] - a[:, 1:2]
    along = rx * cos + ry * sin
    across = -rx * sin + ry * cos
    above = p[..., 2] - a[:, 2:3]
    outside = along.abs() - a[:, 4:5] / 2
    local = torch.stack([along / 0.03, across / 0.03, above / FINGER_HEIGHT * 2, outside / 0.01], -1)
    act = normalized_actions(a).unsqueeze(1).expand(-1, next_u.shape[1], -1)
    return torch.cat([next_u, next_u - src_u, local, act], -1)


class DynamicsModel(nn.Module):
    """Frozen tokenizer + token predictor. Clouds in and out are robot frame, metres."""

    def __init__(self, tokenizer: DiscreteVAE, cfg: DynamicsConfig = DynamicsConfig(),
                 centroids: str = "approximator"):
        super().__init__()
        if centroids not in CENTROID_MODES:
            raise ValueError(f"centroids must be one of {CENTROID_MODES}")
        self.tokenizer = tokenizer.eval()
        for p in self.tokenizer.parameters():
            p.requires_grad_(False)
        self.cfg = cfg
        self.centroids = centroids           # what it was trained on (reported; prediction may use either)
        self.predictor = TokenPredictor(tokenizer.config.decoder_dims, cfg)
        self.meta: dict = {}

    def train(self, mode: bool = True):
        super().train(mode)
        self.tokenizer.eval()                # frozen: BatchNorm statistics stay the pretrained ones
        return self

    # -- state ------------------------------------------------------------------------------------------
    @torch.no_grad()
    def encode_state(self, cloud: torch.Tensor) -> dict[str, torch.Tensor]:
        """(B, N, 3) or (N, 3) robot-frame clouds -> the state code: centre c (B,1,3), radius r (B,1,1),
        patch centres u (B,G,3) in the state frame, robot-frame centroids (B,G,3), source features (B,G,F)."""
        if cloud.ndim == 2:
            cloud = cloud.unsqueeze(0)
        u, c, r = normalize_unit_sphere(cloud.float())
        tokens, centres = self.tokenizer.encode(u)
        return self.code_from_tokens(tokens, centres, c, r)

    @torch.no_grad()
    def code_from_tokens(self, tokens, centres, c, r) -> dict[str, torch.Tensor]:
        tk = self.tokenizer
        feat = tk.dgcnn_2(tk.codebook[tokens], centres)
        return {"c": c, "r": r, "u": centres, "centroids": centres * r + c, "feat": feat, "tokens": tokens}

    # -- next state -------------------------------------------------------------------------------------
    def approximator_centres(self, code: dict, actions: torch.Tensor) -> torch.Tensor:
        """Next centres (B, G, 3) in the state frame from the approximator; code holds ONE state."""
        nxt = fast_next_centroids(code["centroids"][0], actions)
        return (nxt - code["c"]) / code["r"]

    def features(self, code: dict, next_u: torch.Tensor, actions: torch.Tensor,
                 one_to_one: bool) -> tuple[torch.Tensor, torch.Tensor]:
        """Decoder features (B, G, F) and corrected centres (B, G, 3) for next centres next_u (B, G, 3).
        code may hold one state (broadcast over the batch) or B states."""
        bsz = next_u.shape[0]
        feat, src = code["feat"], code["u"]
        if feat.shape[0] != bsz:
            feat, src = feat.expand(bsz, -1, -1), src.expand(bsz, -1, -1)
        if not one_to_one:
            nearest = square_distance(next_u, src).argmin(-1)
            feat, src = gather_points(feat, nearest), gather_points(src, nearest)
        geom = geometry_features(next_u, src, actions, code["c"], code["r"])
        return self.predictor(feat, geom, next_u)

    def decode(self, feats: torch.Tensor):
        """-> coarse (B,G,8,3), fine (B,G,32,3) patch-relative, state frame."""
        return self.tokenizer.decoder(feats)

    @torch.no_grad()
    def decode_fine(self, feats: torch.Tensor, stride: int = 1) -> torch.Tensor:
        """Fine points (B, G, 32 / stride, 3), patch-relative: fine[:, :, ::stride] of decode(), computing only
        those (stride 2 or 4 drops seeds of the folding; dvae.Decoder.fine)."""
        return self.tokenizer.decoder.fine(feats, stride)

    @torch.no_grad()
    def predict(self, code: dict, actions: torch.Tensor, next_u: torch.Tensor | None = None,
                one_to_one: bool = True) -> torch.Tensor:
        """Next clouds (B, G * 32, 3), robot frame. Without next_u, the approximator gives the centres."""
        actions = actions.to(torch.float32)
        if next_u is None:
            next_u = self.approximator_centres(code, actions)
        feats, centres = self.features(code, next_u, actions, one_to_one)
        _, fine = self.decode(feats)
        return (fine + centres.unsqueeze(2)).flatten(1, 2) * code["r"] + code["c"]


def to_scaled(p: torch.Tensor) -> torch.Tensor:
    """Robot frame (m) -> the paper's scaled frame (p - [0.6, 0, 0.24]) * 10 (1 unit = 10 cm)."""
    return (p - SCALED_ORIGIN.to(p.device, p.dtype)) * 10.0


# -- files --------------------------------------------------------------------------------------------
def default_tokenizer_path() -> Path:
    """The committed tokenizer when it exists; until then the running pretraining's latest checkpoint."""
    return TOKENIZER_WEIGHTS if TOKENIZER_WEIGHTS.exists() else TOKENIZER_FALLBACK


def save_model(model: DynamicsModel, path: Path, **meta) -> None:
    """Predictor and the exact tokenizer it was trained against, in one file: the decoder it feeds is part
    of the model, so a retrained tokenizer elsewhere cannot silently break it. Written atomically
    (checkpoints.torch_save): a kill mid-export leaves the previous weights whole."""
    predictor = {k: v for k, v in model.state_dict().items() if k.startswith("predictor.")}
    torch_save({"predictor": predictor, "config": model.cfg.to_dict(), "centroids": model.centroids,
                "tokenizer": model.tokenizer.state_dict(), "tokenizer_config": model.tokenizer.config.to_dict(),
                "meta": {**model.meta, **meta}}, path)




MODEL_KEYS = ("predictor", "config", "centroids", "tokenizer", "tokenizer_config")   # what save_model writes
MAKE_ONE = "`sculptbot train dynamics` makes one (services/model/MODEL_CARD_dynamics.md)"


def load_model(path: Path = DEFAULT_WEIGHTS) -> DynamicsModel:
    """The model save_model wrote to `path`; a file that is not one is a ValueError naming it and why."""
    from services.model.checkpoints import load_error, zip_damage
    bad = zip_damage(path)
    if bad:   # torch.load would read flipped bits into the weights without a word
        raise ValueError(f"model weights {path}: damaged (its record {bad} fails its CRC32 check: the file changed "
                         f"after it was written); restore a good copy (a shipped one: git checkout); {MAKE_ONE}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:
        raise ValueError(f"model weights {path}: not a readable weights file ({load_error(exc)}): cut short, "
                         f"overwritten or not a torch file; {MAKE_ONE}") from None
    missing = [k for k in MODEL_KEYS if not isinstance(ckpt, dict) or k not in ckpt]
    if missing:
        hint = " (it is a tokenizer checkpoint: the model's encoder, not a model)" if isinstance(ckpt, dict) \
            and "base_model" in ckpt else ""
        raise ValueError(f"model weights {path}: not a dynamics model, it has no {', '.join(missing)}{hint}; "
                         f"{MAKE_ONE}")
    if not isinstance(ckpt.get("meta", {}), dict):   # the service describes a model by it
        raise ValueError(f"model weights {path}: not a dynamics model as save_model writes one: its meta is a "
                         f"{type(ckpt['meta']).__name__}, not a mapping; {MAKE_ONE}")
    from services.model.checkpoints import CheckpointError, check_finite
    tensors = {k: v for part in ("predictor", "tokenizer") if isinstance(ckpt[part], dict) for k, v in ckpt[part].items()}
    try:   # a diverged training's export would score every candidate NaN
        check_finite(tensors, f"model weights {path}", dict(ckpt.get("meta") or {}).get("steps", "?"))
    except CheckpointError as exc:
        raise ValueError(str(exc).replace("; nothing exported. Train again", ". Train it again")) from None
    try:
        tok = DiscreteVAE(DVAEConfig.from_dict(ckpt["tokenizer_config"]))
        tok.load_state_dict(ckpt["tokenizer"], strict=True)
        model = DynamicsModel(tok, DynamicsConfig(**ckpt["config"]), ckpt["centroids"])
        model.predictor.load_state_dict({k[len("predictor."):]: v for k, v in ckpt["predictor"].items()},
                                        strict=True)
    except Exception as exc:   # a config another version wrote, tensors of other shapes
        raise ValueError(f"model weights {path}: its parts do not make the model its config describes "
                         f"({load_error(exc)}); {MAKE_ONE}") from None
    model.meta = dict(ckpt.get("meta", {}))
    return model.eval()



# -- batched inference (the model service and its benchmark) ------------------------------------------
def fast_next_centroids(centroids: torch.Tensor, actions: torch.Tensor,
                        cfg: ApproximatorConfig = ApproximatorConfig()) -> torch.Tensor:
    """approximator.approximate_next_centroids, same maths, about 4x faster at 2500 actions: float32, the
    relaxation compiled per candidate (relaxation.relax_each, on the CPU whatever the tensors' device), and
    grasps that touch no centroid skipped (they change nothing). Equal to the reference within float32
    rounding (tests/test_dynamics.py)."""
    from services.model.relaxation import relax_each
    c = centroids.to(torch.float32)
    edges = knn_edges(c.double(), cfg.k)                 # same graph as the reference (float64 distances)
    i, j = edges[:, 0], edges[:, 1]
    rest = (c[j] - c[i]).norm(dim=-1)
    pushed, held = push_by_fingers(c, actions.to(torch.float32), cfg)
    touched = held.any(1)
    if not bool(touched.any()):
        return pushed
    moved = relax_each(pushed[touched].cpu().numpy(), held[touched].cpu().numpy(), i.cpu().numpy(),
                       j.cpu().numpy(), rest.cpu().numpy(), cfg.min_edge, cfg.max_edge, cfg.sweeps)
    out = pushed.clone()
    out[touched] = torch.from_numpy(moved).to(out.device)
    return out


@torch.no_grad()
def predict_batch(model: DynamicsModel, code: dict, actions: torch.Tensor, chunk: int = 250, stride: int = 1,
                  next_u: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """One encoded state, B actions -> next clouds (B, G * 32 / stride, 3) and centres (B, G, 3), robot frame.
    The approximator runs on the whole batch (it is vectorised), unless its centres come as next_u (it
    depends on the state's centres alone, so an ensemble's members share them); the predictor and decoder
    in chunks to bound memory. stride > 1 keeps every stride-th decoded point of each patch (a cheaper
    scoring cloud)."""
    actions = actions.to(torch.float32)
    if next_u is None:
        next_u = model.approximator_centres(code, actions)
    clouds, centres = [], []
    for i in range(0, len(actions), chunk):
        feats, cen = model.features(code, next_u[i:i + chunk], actions[i:i + chunk], one_to_one=True)
        fine = model.decode_fine(feats, stride)
        clouds.append((fine + cen.unsqueeze(2)).flatten(1, 2) * code["r"] + code["c"])
        centres.append(cen * code["r"] + code["c"])
    return torch.cat(clouds), torch.cat(centres)


def cd_to_target(clouds: torch.Tensor, target: torch.Tensor, rows: int = 8192, tile: int = 64) -> torch.Tensor:
    """pytorch3d CD (squared, mean each way, summed) of each cloud (B, N, 3) to one target (M, 3), same
    frame. One GEMM gives squared distances directly, [a, |a|^2, 1] . [-2t, 1, |t|^2]. The distance block is
    computed in tiles of about `rows` cloud points x `tile` target points (2 MB), each read by both min
    reductions while it is still in cache: at 2048 points a whole cloud's block is 16 MB, and reading it
    from memory twice was most of the cost (measured 4-7x slower; BENCHMARKS.md, "Model service"). At 512
    points, 8192 x 64 tiles (16 clouds per GEMM) were 15 % faster than 2048 x 128; at 2048 points the same.
    Measured alternatives that were not faster per core: scipy's cKDTree both ways, and nearest-neighbour
    search culled by groups or grids in numba (the clouds are far apart: most of the target is a candidate)."""
    ones = torch.ones(len(target), 1, dtype=target.dtype, device=target.device)
    tt = torch.cat([-2 * target, ones, (target * target).sum(-1, keepdim=True)], 1).t().contiguous()
    chunk = max(1, rows // clouds.shape[1])
    out = []
    for i in range(0, len(clouds), chunk):
        a = clouds[i:i + chunk]
        b, n, _ = a.shape
        aa = torch.cat([a, (a * a).sum(-1, keepdim=True), torch.ones(b, n, 1, dtype=a.dtype, device=a.device)], -1).reshape(-1, 5)
        to_target = torch.full((b * n,), float("inf"), dtype=a.dtype, device=a.device)
        to_cloud = []
        for j in range(0, tt.shape[1], tile):
            d = aa @ tt[:, j:j + tile]
            torch.minimum(to_target, d.amin(1), out=to_target)
            to_cloud.append(d.view(b, n, -1).amin(1))
        # clamp after the min (the same, clamping is monotone): rounding can make a tiny distance negative
        out.append(to_target.view(b, n).clamp_min(0).mean(1) + torch.cat(to_cloud, 1).clamp_min(0).mean(1))
    return torch.cat(out)
