"""What `sculptbot eval sculpt` runs: the target sets, the methods and their weights, and the result
clouds' file names. Shared by the experiment (eval_sculpt.py) and its report (eval_sculpt_report.py)."""
from __future__ import annotations

import os

from sculptbot.apps import REPO_ROOT as ROOT

LIBRARY = ("X", "T", "square", "line", "cylinder", "triangle")
# Both target sets: the library's ideal solids, and the reachable targets (services/planner/targets.py:
# the clay a stored sequence of at most 8 grasps leaves, so their best CD is the observation floor).
TARGETS = LIBRARY + tuple(f"reachable/{t}" for t in LIBRARY)
METHODS = ("geometric/random-data", "geometric-hand/random-data", "geometric-ranges/random-data", "random/random-data",
           "cem/random-data", "cem-rim/random-data", "cem-rim/random2k-w96", "cem-rim/random2k-rim-w96",
           "cem-rim/random2k-rim-w128", "cem-rim/random2k-rim-squeeze-w128",
           "cem-rim/random2k-rim-squeeze300-w128", "cem-rim/random2k-rim-dagger2-w128", "horizon/random-data", "oracle",
           "oracle-rim", "oracle-extent/random2k-rim-w128", "oracle-extent/random2k-rim-squeeze-w128",
           "oracle-ahead/random2k-rim-w128", "oracle-cem/random2k-rim-w128", "geometric/demo-data",
           "random/demo-data")
# Planners whose candidates the simulated world scores; the model of ORACLE/DATA (random-data when the method
# is the bare name) only shortlists them.
ORACLES = ("oracle", "oracle-rim", "oracle-extent", "oracle-ahead", "oracle-cem")
DEFAULT_METHODS = ("geometric/random-data", "random/random-data", "cem/random-data", "cem-rim/random-data",
                   "horizon/random-data", "oracle")
WEIGHTS = {"random-data": os.path.join(ROOT, "services/model/weights/dynamics_approx.pt"),
           "demo-data": os.path.join(ROOT, "services/model/weights/dynamics_demo.pt"),
           # the 2000 random transitions of data/random_2k, a predictor twice as wide (model card, "Width")
           "random2k-w96": os.path.join(ROOT, "services/model/weights/dynamics_random2k_w96.pt"),
           # the same predictor trained on those and the 400 outline grasps of data/rim_400
           "random2k-rim-w96": os.path.join(ROOT, "services/model/weights/dynamics_rim_w96.pt"),
           # the same data, the predictor 2.7 times as wide as the default's (model card, "... `_w128.pt`: with grasps
           # on the clay's outline")
           "random2k-rim-w128": os.path.join(ROOT, "services/model/weights/dynamics_rim_w128.pt"),
           # and the 600 full-height squeezes of data/squeeze_600 (model card, "... `dynamics_squeeze_w128.pt`")
           "random2k-rim-squeeze-w128": os.path.join(ROOT, "services/model/weights/dynamics_squeeze_w128.pt"),
           # the same with half of them (squeeze_600's first three shards, 300 squeezes)
           "random2k-rim-squeeze300-w128": os.path.join(ROOT, "services/model/weights/dynamics_squeeze300_w128.pt"),
           # the rim model's data and 280 transitions of the shipped planner itself, past its own stop
           # (data/onpolicy_r2.npz; model card, "DAgger round 2")
           "random2k-rim-dagger2-w128": os.path.join(ROOT, "services/model/weights/dynamics_dagger2_w128.pt"),
           # both width-128 models, every score the mean of their CDs (services/model/service.py, ensembles)
           "ensemble-rim-squeeze-w128": "+".join(os.path.join(ROOT, f"services/model/weights/dynamics_{n}_w128.pt")
                                        for n in ("rim", "squeeze"))}
SETTINGS = ("fidelity", "max_grasps", "points", "patience", "keep_going", "planner_options")  # one table, one setting of each
SETTING_DEFAULTS = {"points": 512, "patience": 0, "keep_going": False, "planner_options": ""}  # what runs recorded before a setting existed ran with


def cloud_name(target: str, method: str, seed: int) -> str:
    """The result cloud's file name in clouds/ (reachable/X -> reachable_X)."""
    return f"{target.replace('/', '_')}-{method.replace('/', '_')}-{seed}.npy"
