"""`sculptbot collect random --in-process`: random trajectories on in-process cells, sharded, resumable, and
read back as one dataset; odd trajectories start from already sculpted clay."""
from __future__ import annotations

import numpy as np
import pytest

from sculptbot.apps.cli import main
from services.model import dataset as ds

pytestmark = pytest.mark.slow


def test_in_process_collection_shards_resumes_and_loads_as_one_dataset(tmp_path):
    out = tmp_path / "random"
    args = ["collect", "random", "--in-process", "--trajectories", "2", "--grasps", "1", "--warmup", "1",
            "--shard-trajectories", "1", "--half", "--out", str(out), "--no-progress"]
    assert main(args) == 0
    assert sorted(p.name for p in out.iterdir()) == ["shard-000.npz", "shard-001.npz"]
    with np.load(out / "shard-000.npz") as z:
        assert z["states"].dtype == np.float16 and z["states"].shape == (1, 2048, 3)
    data = ds.load(out)
    assert len(data) == 2 and data.states.dtype == np.float32 and data.trajectory.tolist() == [0, 1]
    assert ds.actions_in_range(data.actions).all()
    # Trajectory 0 starts at the cylinder, trajectory 1 after one unrecorded grasp: different clay.
    from sculptbot.interfaces.chamfer import chamfer_scaled
    assert chamfer_scaled(data.gt_states[0], data.gt_states[1]) > 1e-5
    before = (out / "shard-001.npz").stat().st_mtime_ns
    assert main(args) == 0                              # resumed: nothing left, nothing rewritten
    assert (out / "shard-001.npz").stat().st_mtime_ns == before
