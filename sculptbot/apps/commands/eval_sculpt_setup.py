"""What `sculptbot eval sculpt` runs: the target sets, the methods and their weights, the result clouds'
file names, and what makes runs one setting (mixed_settings). Shared by the experiment (eval_sculpt.py)
and its report (eval_sculpt_report.py)."""
from __future__ import annotations

import os
from collections import Counter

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


def parse_method(method: str) -> tuple[str, str]:
    """(planner, data of the model that scores or, for an oracle, shortlists its candidates: random-data
    unless the method names one, as in oracle-extent/random2k-rim-w128)."""
    planner, _, data = method.partition("/")
    if planner in ORACLES:
        return planner, data or "random-data"
    if not data:
        raise ValueError(f"method {method!r}: expected PLANNER/DATA (e.g. geometric/random-data), or an oracle "
                         f"({', '.join(ORACLES)}, optionally /DATA)")
    return planner, data


def same_file(path: str) -> str:
    """A recorded weights path as one name per file (relative ones were given from the repository root)."""
    return "+".join(os.path.realpath(p if os.path.isabs(p) else os.path.join(ROOT, p)) for p in path.split("+"))


def run_data(run: dict) -> str | None:
    try:
        return parse_method(run["method"])[1]
    except ValueError:
        return None


def is_oracle(method: str) -> bool:
    return method.partition("/")[0] in ORACLES


def _counted(counts: Counter) -> str:
    return ", ".join(f"{v} ({n} run{'s' if n > 1 else ''})" for v, n in sorted(counts.items(), key=lambda i: str(i[0])))


def mixed_settings(runs) -> list[str]:
    """What the runs of one folder differ in, one phrase per setting ([] when they are one setting): each of
    SETTINGS; oracle_keep among the oracles' runs; per data name, the weights (by sha256; a run recorded before
    the hash by its path, which must then be the file of the hashed runs). A field a run lacks is unknown
    (the value at the time) and differs from nothing."""
    runs = list(runs.values()) if isinstance(runs, dict) else list(runs)
    out = []
    for key in SETTINGS:
        counts = Counter(r.get(key) for r in runs if key in r)
        if len(counts) > 1:
            out.append(f"{key} {_counted(counts)}")
    keeps = Counter(r["oracle_keep"] for r in runs if is_oracle(r["method"]) and r.get("oracle_keep") is not None)
    if len(keeps) > 1:
        out.append(f"oracle_keep {_counted(keeps)}")
    for data in sorted({d for d in map(run_data, runs) if d}):
        of = [r for r in runs if run_data(r) == data and r.get("weights")]
        hashed = Counter(f"{r['weights']} (sha256 {r['weights_sha256'][:12]})" for r in of if r.get("weights_sha256"))
        hashes = {r["weights_sha256"] for r in of if r.get("weights_sha256")}
        files = {same_file(r["weights"]) for r in of if r.get("weights_sha256")}
        legacy = Counter(same_file(r["weights"]) for r in of if not r.get("weights_sha256"))
        if len(hashes) > 1 or len(legacy) > 1 or (hashes and set(legacy) - files):
            out.append(f"weights of {data} {_counted(hashed + Counter({f'{p} (no sha256)': n for p, n in legacy.items()}))}")
    return out
