"""`python -m sculptbot.apps.sim_dataset`: a ClaySim-only dataset, resumed only with its own settings, its
refusals in its own flags (it has --seed and --steps, not collect's --grasps and --out)."""
from __future__ import annotations

import subprocess
import sys

import numpy as np

from sculptbot.apps.dataset_file import FIELDS
from sculptbot.apps.sim_dataset import make_sim_dataset


def _run(*args):
    return subprocess.run([sys.executable, "-m", "sculptbot.apps.sim_dataset", *map(str, args)], capture_output=True,
                          text=True, timeout=600)


def test_a_sim_dataset_resumes_with_its_settings_and_refuses_others_naming_its_own_flags(tmp_path):
    path = tmp_path / "sim.npz"
    make_sim_dataset(path, trajectories=1, steps=1, points=256, log=lambda _: None)
    with np.load(path) as f:
        first = f["states"].copy()
        assert list(f["trajectory"]) == [0] and f["actions"].shape == (1, 5)
    make_sim_dataset(path, trajectories=2, steps=1, points=256, log=lambda _: None)   # goes on: the first kept
    with np.load(path) as f:
        assert list(f["trajectory"]) == [0, 1] and np.array_equal(f["states"][:1], first)

    other = _run(path, "--steps", 3, "--trajectories", 2)
    assert other.returncode == 2 and "give its --seed and --steps to extend it, or another path" in other.stderr
    assert "sim_dataset: error:" in other.stderr and "--grasps" not in other.stderr and "--out" not in other.stderr

    old = tmp_path / "old.npz"   # made before the tool recorded its settings
    with np.load(path) as f:
        np.savez(old, **{k: f[k] for k in FIELDS})
    refused = _run(old, "--steps", 1)
    assert refused.returncode != 0 and "no settings recorded" in refused.stderr, refused.stderr
    (tmp_path / "notes.npz").write_text("not a dataset")
    assert "is not a dataset file (not an .npz archive): give another path" in _run(tmp_path / "notes.npz").stderr
