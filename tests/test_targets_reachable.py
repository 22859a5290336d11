"""The reachable targets (services/planner/reachable.npz, `sculptbot targets reachable`): each is what its
stored grasp sequence makes of the start cylinder, it differs from the start, and its observation floor is
far below the start's CD; the greedy search keeps only grasps that bring the clay closer to the shape."""
from __future__ import annotations

import numpy as np
import pytest

from sculptbot.interfaces.chamfer import chamfer_scaled
from sculptbot.apps.commands.targets import search_sequence
from services.planner.targets import NAMES, REACHABLE, load_reachable_file, load_target, make_target, reachable_names

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def reachable():
    return load_reachable_file(REACHABLE)


def test_every_library_shape_has_a_reachable_target_of_at_most_8_grasps(reachable):
    assert list(reachable) == list(NAMES)
    assert reachable_names() == [f"reachable/{n}" for n in NAMES]
    for name, t in reachable.items():
        assert 1 <= len(t["actions"]) <= 8, name
        assert t["cloud"].shape == (2048, 3) and t["fidelity"] == "fast"
        assert t["cd_ideal"][-1] < t["cd_ideal"][0], name                  # closer to the shape than the start
        np.testing.assert_array_equal(load_target(f"reachable/{name}"), t["cloud"])


def test_a_reachable_target_is_reached_by_its_stored_sequence(reachable):
    from services.world.clay import ClaySim
    sim = ClaySim(fidelity="fast")
    for name in ("X", "line"):
        sim.reset()
        start = sim.surface_points(2048, seed=0)
        for a in reachable[name]["actions"]:
            sim.grasp(a)
        made = sim.surface_points(2048, seed=0)
        assert chamfer_scaled(made, reachable[name]["cloud"]) < 1e-9, name     # the simulator is deterministic
        # The best an observed episode can do (the floor) is far below where it starts.
        assert np.mean(reachable[name]["floor_cd"]) < 0.5 * chamfer_scaled(start, made), name


def test_search_keeps_only_grasps_that_approach_the_shape():
    from services.world.clay import ClaySim
    sim = ClaySim(fidelity="fast")
    ideal = make_target("line")
    calls = []

    def score(state, target, actions):       # a stand-in ranking: prefer grasps closing along y near the centre
        calls.append(len(actions))
        return np.abs(actions[:, 1]) + np.abs(np.abs(actions[:, 3]) - 90) / 90 + actions[:, 4]

    found = search_sequence(sim, ideal, score, np.random.default_rng(0), grasps=2, shortlist=2, explore=1,
                            log=lambda _: None)
    assert calls == [2535] * len(calls) and len(found["actions"]) == len(found["cd_ideal"]) - 1
    assert np.all(np.diff(found["cd_ideal"]) < 0)
    sim.reset()
    for a in found["actions"]:
        sim.grasp(a)
    np.testing.assert_array_equal(sim.surface_points(2048, seed=0), found["cloud"])


def test_clay_laid_out_as_a_library_solid_is_seen_as_that_solid():
    """scripts/library_floor.py: the world's clay restored as the square prism itself, observed by the four
    cameras and fusion, scores a small fraction of the start cylinder's CD to the square (measured 0.145;
    reports/sculpt/NOTES.md, "What a perfect sculpture scores") and nearly the square's outline: the
    library targets' best CD is far below what any planner reaches, so their misses are the sculpting's."""
    from scripts.library_floor import main
    found = main(("square",))["square"]
    assert found["ratio"] < 0.25 and found["iou"] > 0.93


def test_a_damaged_reachable_file_is_refused_naming_it(tmp_path):
    """Bytes damaged inside one stored array failed `targets reachable` with "Bad CRC-32 for file
    'line/cloud.npy'" (or zlib's error), naming no file."""
    import re
    import zipfile
    path = tmp_path / "r.npz"
    path.write_bytes(open(REACHABLE, "rb").read())
    with zipfile.ZipFile(path) as z:
        info = z.getinfo("line/cloud.npy")
    data = bytearray(path.read_bytes())
    start = info.header_offset + 30 + len(info.filename) + len(info.extra) + 100
    data[start:start + 16] = bytes(16) if data[start:start + 16] != bytes(16) else b"\xff" * 16
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=rf"{re.escape(str(path))} is damaged \((BadZipFile|error): "):
        load_reachable_file(str(path))
