"""The model service (kind "model"): the latent dynamics model behind two queryables.

- "model/predict": PredictRequest (state cloud, B actions) -> PredictReply (B next clouds of 2048 points and
  their 64 predicted centres, robot frame). B <= max_predict_batch (a reply is 24 KB per action).
- "model/score": ScoreRequest (state, target, B actions, points) -> ScoreReply (CD per action to the target,
  best index and CD, the current state's own CD to the target, and reconstructed_cd: that of the model's
  own rendition of the state, the like-for-like "do nothing" score for the MPC's stopping test). With
  `views`, every figure is the mean over those views of the problem turned about the stage axis; with
  `z_weight`, height counts that much in the CD.

The state is encoded once per query and view; the centroid approximator gives the next centres (as in planning).
`weights` may name several files joined by "+" (an ensemble, e.g. "dynamics_rim_w128.pt+dynamics_squeeze_w128.pt"):
every score is then the mean of the members' CDs, action by action (a PETS-style mean over models whose
errors differ); predict returns the first member's clouds. The members must share the tokenizer: the state is
encoded once, and reconstructed_cd (the state's own rendition) is the tokenizer's; the no-contact probes
are scored like any action, so noop_cd is the members' mean too.

Deterministic: argmax tokens, FPS from index 0, no sampling anywhere, so a replayed query gets the same
reply. Bad input (wrong shapes or dtypes, NaN/inf, an empty batch, too many actions, actions outside the
paper's ranges, a state under 64 points, an unknown resolution) is refused with an error reply.
"""
from __future__ import annotations

import functools
import pickle
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from sculptbot.interfaces import PredictReply, PredictRequest, ScoreReply, ScoreRequest
from sculptbot.runtime import config_types
from sculptbot.runtime.service import Queryable, Refused, Service
from sculptbot.interfaces.topics import MODEL_PREDICT, MODEL_SCORE
from sculptbot.interfaces.action import out_of_range, turn_actions, turn_points
from services.model.checkpoints import WEIGHTS_KEYS   # each kind's top-level keys, as --export checks them
from sculptbot.interfaces.cloud import checked_cloud
from sculptbot.interfaces.model import SCORE_RESOLUTIONS

SCORE_POINTS = {512: 4, 1024: 2, 2048: 1}   # CD resolution -> stride over each patch's 32 decoded points
assert tuple(sorted(SCORE_POINTS)) == SCORE_RESOLUTIONS   # what clients are told (sculptbot/interfaces/model.py)
NOOP_POOL, NOOP_POOL_SEED, MAX_NOOP_PROBES = 2000, 20261217, 512   # the no-contact probes of ScoreRequest

# How long one action may take to score (or predict) at each CD resolution, generously: 2500 actions take
# about 1 s at 512 points and 5 s at 2048 on this project's 2-core host (BENCHMARKS.md, "Model service"),
# 0.4 and 2 ms an action; these are ten times that. A query tells `up`'s watchdog it will be busy that long.
BUSY_S_PER_ACTION = {512: 0.004, 1024: 0.01, 2048: 0.02}


class ModelService(Service):
    kind = "model"

    @dataclass
    class Config:
        weights: str = ""              # a path or a file in services/model/weights/; "" = dynamics_approx.pt;
                                       # "a.pt+b.pt": an ensemble, scores averaged over the members
        max_batch: int = 10000         # actions per score query
        max_predict_batch: int = 512   # actions per predict query
        chunk: int = 125               # actions per forward pass; 250 was 10-25 % slower on 2 workers
        threads: int = 1               # CPU workers; docs/NOTES.md §4: processes sharing 2 cores use one each
        device: str = "cpu"            # auto | cpu | cuda[:N]; cpu keeps replies replayable (device.py)

        def __post_init__(self):
            from services.model.configs import MAX_THREADS
            config_types.at_least(self, 1, "threads", "chunk", "max_batch", "max_predict_batch")
            config_types.at_most(self, MAX_THREADS, "threads")
            # More than a request may hold (sculptbot/interfaces/model.py) would never be asked for.
            config_types.at_most(self, 10_000, "max_batch")
            config_types.at_most(self, 4096, "max_predict_batch")
            # Here, not at start: `up` checks it before starting anything, and does not restart on it.
            _check_device(self.device)   # its form; whether this machine has it: check_here
            if isinstance(self.weights, str) and self.weights:
                names = self.weights.split("+")
                if "" in names:
                    raise ValueError(f"weights {self.weights!r}: an empty name between '+' (an ensemble is "
                                     f"\"a.pt+b.pt\")")
                for name in names:
                    _check_weights_file(name)

        def check_here(self) -> None:
            """config_types.NotHere naming the device when it is CUDA that this machine lacks, and what it has
            (asked of torch in a child process where this one has not imported it: device.unavailable_here;
            where torch is not importable, the start says what is missing). Asked by `sculptbot run`
            (Service.from_config_dict) and by `up` for the services it starts on this host
            (sculptbot/runtime/launch.py; a preview of another machine's only warns of it); a Config built
            alone (a test's) is not asked."""
            from services.model.device import is_cuda, unavailable_here
            if not is_cuda(self.device):
                return
            problem = unavailable_here(self.device)   # None where torch cannot tell: the start says why
            if problem:
                raise config_types.NotHere(f"device {self.device}: {problem}")

    def __init__(self, config=None, name=None):
        super().__init__(config, name)
        self.queryables = {"predict": Queryable(MODEL_PREDICT, self.predict),
                           "score": Queryable(MODEL_SCORE, self.score)}
        self.model = None              # the first member: encodes states, predicts
        self.members: list = []        # every model whose CDs a score averages (one unless an ensemble)
        self.model_name = ""
        self.device = None
        self.pool: ThreadPoolExecutor | None = None

    def start(self, ctx) -> None:
        import torch

        from services.model.device import pick_device
        from services.model.configs import resolve_weights
        from services.model.dynamics import load_model
        self.device = pick_device(self.config.device, "model service config device:")
        # threads > 1 on the CPU: that many workers score whole chunks side by side, each on one torch thread.
        # The chunks are independent and made of small ops, which torch's own intra-op threads split badly
        # (docs/NOTES.md §4; BENCHMARKS.md, "Model service", measures both). Each chunk's arithmetic is the
        # same either way, so replies do not change (tests/test_model_service.py).
        workers = self.config.threads if self.device.type == "cpu" else 1
        torch.set_num_threads(1 if workers > 1 else self.config.threads)
        self.pool = ThreadPoolExecutor(workers, thread_name_prefix="model-chunk") if workers > 1 else None
        names = self.config.weights.split("+") if self.config.weights else [""]
        if "" in names and len(names) > 1:
            raise ValueError(f"model service config weights {self.config.weights!r}: an empty name between '+'")
        paths = [resolve_weights(n) for n in names]
        self.members = [load_model(p).to(self.device) for p in paths]
        _check_shared_tokenizer(self.members, paths)
        self.model = self.members[0]
        described = [f"{p} (trained on {m.centroids} centroids, {m.meta.get('train_transitions', '?')} transitions "
                     f"of {m.meta.get('dataset', '?')})" for p, m in zip(paths, self.members)]
        self.model_name = described[0] if len(paths) == 1 else f"mean of {len(paths)}: " + "; ".join(described)

    def file_digests(self) -> dict:
        """The weights' sha256 ("+"-joined for an ensemble), as `eval sculpt` records them: the same file name
        can hold other weights on the machine that replays."""
        from sculptbot.runtime.files import file_sha256
        from services.model.configs import resolve_weights
        names = self.config.weights.split("+") if self.config.weights else [""]
        return {"weights": "+".join(file_sha256(resolve_weights(n)) for n in names)}

    def stop(self, ctx) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True)
            self.pool = None

    def health(self):
        return "running", {"model": self.model_name, "device": str(self.device)}

    def _chunks(self, fn, n: int) -> list:
        """fn(start, stop) over the chunks of n actions, in order; on the worker pool when there is one."""
        spans = [(i, min(i + self.config.chunk, n)) for i in range(0, n, self.config.chunk)]
        if self.pool is None or len(spans) == 1:
            return [fn(*s) for s in spans]
        return list(self.pool.map(lambda s: fn(*s), spans))

    # -------------------------------------------------------------------------------------- handlers
    def predict(self, ctx, req: PredictRequest) -> PredictReply:
        from services.model.dynamics import predict_batch
        state = _cloud(req.state, "state", 64).to(self.device)
        actions = self._actions(req.actions, self.config.max_predict_batch)
        ctx.busy(BUSY_S_PER_ACTION[2048] * len(actions))   # a long batch is work, not a hang (up's watchdog)
        code = self.model.encode_state(state)
        parts = self._chunks(lambda i, j: predict_batch(self.model, code, actions[i:j], self.config.chunk), len(actions))
        clouds = np.concatenate([c.cpu().numpy() for c, _ in parts]).astype(np.float32)
        centres = np.concatenate([c.cpu().numpy() for _, c in parts]).astype(np.float32)
        return PredictReply(clouds=clouds, centroids=centres, model=self.model_name)

    def score(self, ctx, req: ScoreRequest) -> ScoreReply:
        import torch
        if req.points not in SCORE_POINTS:
            raise Refused(f"points must be one of {sorted(SCORE_POINTS)}, got {req.points}")
        if not 0 <= req.noop_probes <= MAX_NOOP_PROBES:
            raise Refused(f"noop_probes must be in 0..{MAX_NOOP_PROBES}, got {req.noop_probes}")
        if req.prefix is not None or req.clouds:
            raise Refused("prefix and clouds are the simulated world's (world/score): the model scores from "
                          "`state`; predict a prefix's outcome with model/predict and score from that")
        state = _cloud(req.state, "state", 64)
        target = _cloud(req.target, "target", 1)
        actions = self._actions(req.actions, self.config.max_batch)
        views = _views(req.views)
        n = len(actions)
        ctx.busy(BUSY_S_PER_ACTION[req.points] * (n + req.noop_probes) * max(1, len(views)) * len(self.members))
        # View by view: the problem turned as a whole, the no-contact probes (chosen in the first view, then
        # turned with the rest) scored as extra actions, so that every figure is averaged the same way and
        # noop_cd is the best of the probes' averaged CDs, as best_cd is of the actions'.
        turned = [self._view(state, target, deg, req.points, req.z_weight) for deg in views]
        free = torch.from_numpy(turn_actions(self._free_probes(turned[0]["code"], req.noop_probes), -views[0]))
        every = torch.cat([actions.cpu(), free])
        each = [self._score_view(view, every) for view in turned]
        cds = np.mean([e[0] for e in each], axis=0)
        current, reconstructed = (float(np.mean([e[k] for e in each])) for k in (1, 2))
        cd = cds[:n]
        noop = float(cds[n:].min()) if len(cds) > n else float("nan")
        best = int(np.argmin(cd))
        extra = {} if req.z_weight == 1.0 else {"variant": f"{ScoreReply.variant} with height x {req.z_weight:g}"}
        return ScoreReply(cd=cd, best=best, best_cd=float(cd[best]), current_cd=current,
                          reconstructed_cd=reconstructed, noop_cd=noop, points=req.points, **extra)

    def _view(self, state, target, deg: float, points: int, z_weight: float = 1.0) -> dict:
        """The state and target turned by deg about the stage axis: the state's code, the reduced target in
        the CD's frame, and `frame`, which puts a cloud in that frame (scaled, z times z_weight)."""
        import torch

        from services.model.dynamics import to_scaled
        from services.model.geometry import farthest_point_sample
        if deg:
            state, target = (torch.from_numpy(turn_points(p.numpy(), deg).astype(np.float32)) for p in (state, target))
        state, target = state.to(self.device), target.to(self.device)
        zw = torch.tensor([1.0, 1.0, z_weight], dtype=torch.float32, device=self.device)

        def frame(p):   # at weight 1 no multiply: one more pass over every 2048-point cloud (BENCHMARKS.md)
            return to_scaled(p) * zw if z_weight != 1.0 else to_scaled(p)
        return {"deg": deg, "points": points, "state": state, "code": self.model.encode_state(state),
                "frame": frame, "tgt": frame(_reduce(target, points, farthest_point_sample))}

    def _score_view(self, view: dict, actions) -> tuple[np.ndarray, float, float]:
        """(CD per action, current, reconstructed) in one view (_view); actions as sent, turned here."""
        import torch

        from services.model.dynamics import cd_to_target, predict_batch
        from services.model.geometry import farthest_point_sample
        code, tgt, frame, points = view["code"], view["tgt"], view["frame"], view["points"]
        stride = SCORE_POINTS[points]
        if view["deg"]:
            actions = torch.from_numpy(turn_actions(actions.cpu().numpy(), view["deg"]))
        actions = actions.to(self.device)

        def chunk_cd(i, j):
            # The approximator's centres are the state's and the actions' alone: once for every member.
            next_u = self.model.approximator_centres(code, actions[i:j].to(torch.float32))
            cds = [cd_to_target(frame(predict_batch(m, code, actions[i:j], self.config.chunk, stride, next_u)[0]), tgt)
                   for m in self.members]
            return cds[0] if len(cds) == 1 else torch.stack(cds).mean(0)
        cd = torch.cat(self._chunks(chunk_cd, len(actions))).double().cpu().numpy()
        current = float(cd_to_target(frame(_reduce(view["state"], points, farthest_point_sample)).unsqueeze(0), tgt)[0])
        # The state as the model itself renders it (its own tokens decoded at its own centres, no action):
        # predictions carry the decoder's blur, so this, not the raw state, is what they must beat.
        own = self.model.decode_fine(code["feat"], stride) + code["u"].unsqueeze(2)
        reconstructed = float(cd_to_target(frame(own.flatten(1, 2) * code["r"] + code["c"]), tgt)[0])
        return cd, current, reconstructed

    def _free_probes(self, code, probes: int) -> np.ndarray:
        """Up to `probes` grasps (k, 5) that move none of the state's centres, drawn from a fixed pool (the
        same every query: replies stay deterministic). About 1 in 10 grasps of the paper's ranges touches no
        centre of the start cylinder; (0, 5) when none of the pool does, or none was asked for."""
        from services.model.approximator import ApproximatorConfig, push_by_fingers
        if not probes:
            return np.zeros((0, 5))
        pool = _noop_pool().to(self.device)
        _, held = push_by_fingers(code["centroids"][0], pool, ApproximatorConfig())
        return pool[~held.any(1)][:probes].double().cpu().numpy()

    def _actions(self, actions: np.ndarray, limit: int):
        import torch

        from services.model.dataset import ACTION_HI, ACTION_LO, actions_in_range
        a = np.asarray(actions, np.float64)
        if a.ndim != 2 or a.shape[1] != 5:
            raise Refused(f"actions must be (B, 5), got {a.shape}")
        if len(a) == 0:
            raise Refused("empty batch of actions")
        if len(a) > limit:
            raise Refused(f"{len(a)} actions: at most {limit} per query")
        if not np.isfinite(a).all():
            raise Refused("actions contain NaN or inf")
        bad = np.flatnonzero(~actions_in_range(a))
        if len(bad):
            first = int(bad[0])
            raise Refused(f"{len(bad)} action(s) outside the ranges [{ACTION_LO.tolist()}, {ACTION_HI.tolist()}], "
                          f"first at index {first}: {'; '.join(out_of_range(a[first])) or a[first].tolist()}")
        return torch.from_numpy(a.copy()).to(self.device)


# A torch.save file is a zip archive (torch >= 1.6) or, from older torch, a pickle (protocol 2 and up start
# with 0x80). Anything else fails torch.load at start: text, an HTML error page, a Git LFS pointer.
WEIGHTS_MAGIC = (b"PK\x03\x04", b"\x80")
LFS_POINTER = b"version https://git-lfs"


def _check_device(device) -> None:
    """The form services/model/device.py pick_device takes: auto, cpu, cuda or cuda:N. Whether torch sees
    that GPU is known only by importing torch on the machine that runs the model (seconds): Config.check_here
    asks, and only for a CUDA name, where the service is to run (`sculptbot run`, `up` on its machine)."""
    from services.model.device import CHOICES, is_cuda
    if not isinstance(device, str) or not (device in CHOICES or is_cuda(device)):
        raise ValueError(f"device {device!r}: expected one of {', '.join(CHOICES)} or cuda:N")


def _check_weights_file(name: str) -> None:
    """ValueError naming the weights file when it is not there, not a file, or not a torch file by its first
    bytes; load_model (services/model/dynamics.py) checks its content at start."""
    from services.model.configs import resolve_weights
    try:
        path = resolve_weights(name)
        with open(path, "rb") as f:
            head = f.read(len(LFS_POINTER))
    except FileNotFoundError as exc:   # not here: another machine (an `up --machine` preview's) may have it
        raise config_types.NotHere(str(exc)) from None
    except OSError as exc:   # a folder, no permission
        raise config_types.NotHere(f"model weights {name!r}: cannot be read here: {exc.strerror or exc}") from None
    if not head.startswith(WEIGHTS_MAGIC):
        why = ("a Git LFS pointer, not the file (`git lfs pull` fetches it)" if head.startswith(LFS_POINTER)
               else "empty" if not head else "its first bytes are not a torch file's (a zip archive)")
        raise ValueError(f"model weights {path}: not a readable weights file: {why}")
    if head.startswith(WEIGHTS_MAGIC[0]):
        why = _zip_weights_problem(path)
        if why:   # refused here, exit 2: at start it failed every restart, `up` restarting it for ever
            raise ValueError(f"model weights {path}: not a dynamics model's weights file: {why}")


class _Shell(dict):
    """Stands for every class a pickle names, so that its top level's keys are read and nothing is built (no
    tensor, no code of the file's run)."""

    def __init__(self, *args, **kwargs):
        pass

    def __setstate__(self, state):
        pass

    def append(self, item):
        pass

    def extend(self, items):
        pass


class _KeysOnly(pickle.Unpickler):
    def find_class(self, module, name):
        return _Shell

    def persistent_load(self, pid):   # a tensor's storage, in the archive beside the pickle: not read
        return None


def _zip_weights_problem(path: str) -> str | None:
    """Why the torch zip archive at `path` is not a dynamics model's weights, from its index and the keys of
    its pickle's top level alone (no tensor is loaded: `up` checks every config before it starts anything),
    or None."""
    import io
    import zipfile
    try:
        with zipfile.ZipFile(path) as archive:
            pickles = [n for n in archive.namelist() if n.endswith("data.pkl")]
            if not pickles:
                return "a zip archive with no torch pickle in it (a .npz dataset?)"
            top = _KeysOnly(io.BytesIO(archive.read(pickles[0]))).load()
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        return f"cut short or damaged ({exc})"
    except Exception as exc:   # a pickle that does not read: as good as damaged
        return f"its pickle does not read ({type(exc).__name__}: {exc})"
    keys = set(top) if isinstance(top, dict) else set()
    if keys.issuperset(WEIGHTS_KEYS["tokenizer"]):
        return "it holds a tokenizer (the dVAE weights `train dynamics --tokenizer` takes), not a dynamics model"
    if "optimizer_state" in keys or "optimizer" in keys:
        return "it is a training checkpoint: `sculptbot train dynamics --export FILE` makes the weights of one"
    missing = [k for k in WEIGHTS_KEYS["dynamics"] if k not in keys]
    return f"it holds no {', '.join(missing)}" if missing else None


def _check_shared_tokenizer(members: list, paths: list) -> None:
    """An ensemble's members must carry the same tokenizer: the state is encoded once, by the first."""
    import torch
    first = members[0].tokenizer.state_dict()
    for model, path in zip(members[1:], paths[1:]):
        other = model.tokenizer.state_dict()
        if other.keys() != first.keys() or any(not torch.equal(first[k], other[k]) for k in first):
            raise ValueError(f"model service config weights: {path} was trained on another tokenizer than "
                             f"{paths[0]}; an ensemble's members must share one")


@functools.cache
def _noop_pool():
    """The fixed pool the no-contact probes are drawn from (the same every query: replies stay deterministic)."""
    import torch

    from services.model.dataset import ACTION_HI, ACTION_LO
    rng = np.random.default_rng(NOOP_POOL_SEED)
    return torch.from_numpy(ACTION_LO + rng.random((NOOP_POOL, 5)) * (ACTION_HI - ACTION_LO)).float()


def _views(views) -> list[float]:
    """ScoreRequest.views -> yaw angles (deg); [0.0] for None."""
    if views is None:
        return [0.0]
    v = np.asarray(views, np.float64).reshape(-1)
    if len(v) == 0 or not np.isfinite(v).all() or np.abs(v).max() > 360:
        raise Refused(f"views must be 1-16 yaw angles in -360..360 degrees, got {v.tolist()}")
    return [float(x) for x in v]


def _cloud(points: np.ndarray, what: str, min_points: int):
    import torch
    return torch.from_numpy(checked_cloud(points, what, min_points))


def _reduce(cloud, n: int, fps):
    """cloud (N, 3) -> (min(N, n), 3) by farthest point sampling from index 0."""
    if len(cloud) <= n:
        return cloud
    return cloud[fps(cloud.unsqueeze(0), n)[0]]
