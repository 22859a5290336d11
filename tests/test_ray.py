"""Ray for the big jobs (sculptbot/apps/ray_pool.py): the same seeds give the same data, array for array and
byte for byte, whether the trajectories ran in this process's cell pool or on Ray actors (a local Ray
instance of 2 CPUs, as a cluster of one node)."""
from __future__ import annotations

import numpy as np
import pytest

from sculptbot.apps import cli
from tests.conftest import refused

pytestmark = pytest.mark.slow
ray = pytest.importorskip("ray", reason="Ray is the optional [cluster] extra (make test installs it)")


def _arrays(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def test_collect_on_ray_gives_the_same_data_as_the_local_pool(tmp_path):
    common = ["collect", "random", "--in-process", "--trajectories", "3", "--grasps", "1", "--warmup", "1",
              "--seed", "4", "--fidelity", "fast", "--no-progress"]
    assert cli.main(common + ["--workers", "1", "--out", str(tmp_path / "pool.npz")]) == 0
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        assert cli.main(common + ["--ray", "--workers", "2", "--out", str(tmp_path / "ray.npz")]) == 0
        assert ray.is_initialized()            # a Ray the caller started is left to the caller
    finally:
        ray.shutdown()
    pool, on_ray = _arrays(tmp_path / "pool.npz"), _arrays(tmp_path / "ray.npz")
    assert sorted(pool) == sorted(on_ray) and len(pool["trajectory"]) == 3
    for k in pool:
        assert pool[k].dtype == on_ray[k].dtype and pool[k].tobytes() == on_ray[k].tobytes(), k
    # Resumable as before: a rerun on Ray finds every trajectory done and runs nothing.
    assert cli.main(common + ["--ray", "--workers", "2", "--out", str(tmp_path / "pool.npz")]) == 0


def test_ray_without_in_process_cells_is_refused(capsys):
    refused(capsys, "add --in-process", ["collect", "random", "--ray", "--trajectories", "1"])


def test_a_sweep_trains_each_combination_and_ray_gives_the_same_models(tmp_path, capsys):
    import torch
    common = ["train", "dynamics", "--data", "data/random.npz", "--trajectories", "3", "--rotations", "2",
              "--steps", "4", "--no-progress", "--device", "cpu",   # bit-equal runs: the CPU
              "--sweep", "lr=0.001,0.0003", "--sweep", "hidden=32"]
    assert cli.main(common + ["--out", str(tmp_path / "here")]) == 0
    assert cli.main(common + ["--out", str(tmp_path / "ray"), "--ray"]) == 0
    for run in ("lr=0.001,hidden=32", "lr=0.0003,hidden=32"):
        a, b = (torch.load(tmp_path / where / run / "ckpt-last.pth", weights_only=False) for where in ("here", "ray"))
        assert a["step"] == b["step"] == 4 and a["train_config"]["hidden"] == 32
        assert all(torch.equal(a["predictor"][k], b["predictor"][k]) for k in a["predictor"]), run
    assert cli.main(["train", "dynamics", "--sweep", "width_x=1,2"]) == 2          # bad input, named
    assert "'width_x' is not a training setting one can sweep" in capsys.readouterr().err
