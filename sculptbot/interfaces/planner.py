"""Messages of the planner service (one MPC step: propose candidates, score them with the model, pick one).
Robot frame, metres; actions [x, y, z, rz_deg, d] in the paper's ranges. CDs are the model service's
(ScoreReply.variant in ScoreReply.frame, repeated in the reply). Which planner to use is a PlannerChoice
(below) on "planner/use".
"""
from __future__ import annotations

import numpy as np

from sculptbot.interfaces.cloud import MAX_POINTS
from sculptbot.runtime.messages import Message, array_field, bounded, mapping, message, text

__all__ = ["PlanRequest", "PlanReply", "PlannerChoice", "MAX_STEPS", "MAX_SEED"]

MAX_STEPS = 1000        # grasps in one episode (PlanRequest.step counts them from 0)
MAX_SEED = 2**32 - 1    # planning seeds are unsigned 32-bit


@message("sculptbot.PlanRequest", 1)
class PlanRequest(Message):
    """Plan grasp number `step` (0-based) from `state` toward `target`. The candidates' randomness comes
    from (service seed, seed, step) only, so the same request gets the same reply."""
    state: np.ndarray = array_field(dtype="float32", shape=(None, 3), max_shape=(MAX_POINTS, 3))   # current cloud, >= 64 points
    target: np.ndarray = array_field(dtype="float32", shape=(None, 3), max_shape=(MAX_POINTS, 3))  # goal cloud, >= 64 points
    step: int = bounded(0, MAX_STEPS, default=0)
    seed: int = bounded(0, MAX_SEED, default=0)
    points: int = bounded(512, 2048, default=512)   # CD resolution asked of the model (512, 1024 or 2048)
    # The grasps the previous step's plan expected to follow (its PlanReply.then), passed on by the episode
    # after that grasp was made: a planner that plans ahead weighs them beside its own candidates, so the
    # second grasp it chose the first for is still there to take. None: nothing planned.
    then: np.ndarray | None = array_field(dtype="float64", shape=(None, 5), max_shape=(8, 5), default=None)


@message("sculptbot.PlanReply", 1)
class PlanReply(Message):
    """The chosen action and why to stop. When stop is set by the grasp budget no candidates were scored:
    action, predicted_cd and current_cd are NaN. When it is set because no candidate improves, action is the
    best candidate anyway (not worth executing)."""
    action: np.ndarray = array_field(dtype="float64", shape=(5,))
    predicted_cd: float = 0.0     # the model's CD of the chosen action's next state to the target
    current_cd: float = 0.0       # the current state's CD to the target
    baseline_cd: float = float("nan")  # what predicted_cd had to beat: the model's rendition of the state
    stop: bool = False
    reason: str = ""              # "" | "no_improvement" | "max_grasps"
    planner: str = ""             # the planner that proposed the candidates
    options: dict | None = None   # its options as used
    candidates: int = 0           # how many actions were proposed (the oracle simulates a shortlist of them)
    step: int = 0
    variant: str = ""             # the CD variant and frame, from the model
    frame: str = ""
    # (1, 5): the grasp this plan expects to make next, after `action` (a planner that looks two grasps ahead
    # on the simulated world); the next PlanRequest carries it. None: the planner plans one grasp at a time.
    then: np.ndarray | None = array_field(dtype="float64", shape=(None, 5), default=None)


@message("sculptbot.PlannerChoice", 1)
class PlannerChoice(Message):
    """Which planner implementation to use from the next step on (live swap)."""
    planner: str = text(64)
    options: dict | None = mapping(4096)


def choice_id_of(choice: PlannerChoice) -> str:
    """How the planner service's heartbeat names a PlannerChoice it took or refused (details "taken_id",
    "refused_id"): its header's source and seq, so a sender finds the answer to its own message."""
    return f"{choice.header.source}/{choice.header.seq}"
