"""Messages of the model service (the latent dynamics model). Robot frame, metres; actions are executed-style
[x, y, z, rz_deg, d] in the paper's ranges (x 0.55..0.63, y -0.035..0.035, z 0.19..0.25, rz -90..90, d
0.005..0.05). CDs are pytorch3d Chamfer (squared NN distances, mean each way, summed) in the paper's scaled
frame (p - [0.6, 0, 0.24]) * 10.
"""
from __future__ import annotations

import numpy as np

from sculptbot.interfaces.cloud import MAX_POINTS
from sculptbot.runtime.messages import Message, array_field, bounded, message

__all__ = ["PredictRequest", "PredictReply", "ScoreRequest", "ScoreReply"]

SCORE_RESOLUTIONS = (512, 1024, 2048)   # the CD resolutions (points) the model scores at: ScoreRequest.points


@message("sculptbot.PredictRequest", 1)
class PredictRequest(Message):
    """Predict the next clouds of one state under a batch of actions (the state is encoded once)."""
    state: np.ndarray = array_field(dtype="float32", shape=(None, 3), max_shape=(MAX_POINTS, 3))      # current cloud, >= 64 points
    actions: np.ndarray = array_field(dtype="float64", shape=(None, 5), max_shape=(4096, 5))  # B >= 1


@message("sculptbot.PredictReply", 1)
class PredictReply(Message):
    clouds: np.ndarray = array_field(dtype="float32", shape=(None, None, 3))     # (B, 2048, 3) robot frame
    centroids: np.ndarray = array_field(dtype="float32", shape=(None, None, 3))  # (B, 64, 3) predicted centres
    model: str = ""  # weights file and its training summary


@message("sculptbot.ScoreRequest", 1)
class ScoreRequest(Message):
    """Score a batch of actions: CD from each predicted next state to the target. points: the resolution the
    CD is computed at, 512 (fast: the planner's default), 1024 or 2048 (every decoded point); the target
    is reduced to as many points by farthest point sampling from index 0 (deterministic)."""
    state: np.ndarray = array_field(dtype="float32", shape=(None, 3), max_shape=(MAX_POINTS, 3))
    target: np.ndarray = array_field(dtype="float32", shape=(None, 3), max_shape=(MAX_POINTS, 3))
    actions: np.ndarray = array_field(dtype="float64", shape=(None, 5), max_shape=(10_000, 5))
    points: int = bounded(512, 2048, default=512)
    # > 0: also score up to this many fixed probe grasps that move none of the state's centres (the
    # approximator's view: a grasp that touches nothing) and reply their best CD as noop_cd.
    noop_probes: int = bounded(0, 512, default=0)
    # Yaw angles (deg) of the views to score from: the whole problem (state, target, actions) turned about the
    # stage centre's vertical axis, which changes no outcome (sculptbot/interfaces/action.py) but changes the
    # model's error: the patches turn with the clay, but the tokenizer's encoder and the predictor are not
    # rotation-invariant, so the tokens and features differ. Every CD of the reply is the mean over the
    # views; None: one view, as sent.
    views: np.ndarray | None = array_field(dtype="float64", shape=(None,), max_shape=(16,), default=None)
    # Weight of height in the CD (its z coordinate, scaled frame, times this): 1 is the paper's CD; lower
    # values make the outline seen from above count for more than the height (a pinched clay grows taller
    # while its outline nears the target's: reports/sculpt/NOTES.md, "Height against outline").
    z_weight: float = bounded(0.0, 1.0, default=1.0)
    # The simulated world's scorer only ("world/score"; the model refuses both): grasps it makes on its
    # copy of the clay before each action (the same ones for every action: a two-grasp lookahead scores
    # second grasps after one first grasp), and whether the reply carries each outcome's cloud.
    prefix: np.ndarray | None = array_field(dtype="float64", shape=(None, 5), max_shape=(8, 5), default=None)
    clouds: bool = False


@message("sculptbot.ScoreReply", 1)
class ScoreReply(Message):
    cd: np.ndarray = array_field(dtype="float64", shape=(None,))   # (B,) per action
    best: int = 0            # index of the smallest CD (first one on ties)
    best_cd: float = 0.0
    current_cd: float = 0.0  # the current state itself vs the target, same variant and resolution
    # The model's own rendition of the current state (encoded and decoded, no action) vs the target: the
    # fair baseline for best_cd, since every prediction carries the decoder's reconstruction error.
    reconstructed_cd: float = float("nan")
    # The best CD among grasps that touch nothing (ScoreRequest.noop_probes; NaN if none was asked or found):
    # what picking the best of many predictions of an unchanged state already "gains", i.e. the model's
    # own noise. A candidate must beat this, not the reconstruction, to be a real improvement.
    noop_cd: float = float("nan")
    points: int = 512
    # ScoreRequest.clouds: (B, points, 3) robot frame, what each action leaves (NaN where the simulation
    # could not compute it); None otherwise.
    clouds: np.ndarray | None = array_field(dtype="float32", shape=(None, None, 3), default=None)
    variant: str = "chamfer_l2 (pytorch3d: squared, mean each way, summed)"
    frame: str = "scaled: (p - [0.6, 0, 0.24]) * 10"
