"""`sculptbot targets reachable` resumes without mixing settings: each shape records what it was made with
and a resume that differs is refused naming it; the committed file (which records only its fidelity) still
loads and resumes on that fidelity; one job per file; save_reachable_file writes atomically through a
temporary file of its own. The search, the model and the cell are faked: fast."""
from __future__ import annotations

import hashlib
import re
import os
import shutil

import numpy as np
import pytest

from sculptbot.apps.cli import main
from sculptbot.runtime.output_lock import OutputLock
from services.planner.targets import REACHABLE, load_reachable_file, save_reachable_file
from tests.conftest import refused


class _Fake:
    """Stands in for the model service, its harness, the cell and the simulator."""
    Config = lambda **kw: kw   # noqa: E731

    def __init__(self, *a, **kw):
        self.service, self.runner = self, self
        self.ctx = None

    def stop(self, ctx):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        pass


@pytest.fixture
def made(monkeypatch):
    """The shapes the command searched for, with a fake search and floor."""
    shapes = []

    def search(sim, ideal, score, rng, grasps, shortlist, explore, log=print):
        shapes.append(grasps)
        return {"actions": np.zeros((grasps, 5)), "cd_ideal": np.linspace(2, 1, grasps + 1), "cloud": ideal}

    # Imported before the patching: a module first imported while Harness is a _Fake (local_cell binds it by
    # name) would keep the fake for every later test in this process.
    import sculptbot.apps.local_cell  # noqa: F401
    monkeypatch.setattr("sculptbot.apps.commands.targets.search_sequence", search)
    monkeypatch.setattr("sculptbot.apps.commands.targets.observation_floor", lambda cell, a, t, rounds: np.ones(rounds))
    for name in ("services.model.service.ModelService", "sculptbot.runtime.service.Harness",
                 "sculptbot.apps.local_cell.LocalCell", "services.world.clay.ClaySim"):
        monkeypatch.setattr(name, _Fake)
    return shapes


def _argv(out, *more):
    return ["targets", "reachable", "--shapes", "line", "--grasps", "1", "--shortlist", "1", "--explore", "0",
            "--out", str(out), *more]


def test_a_resume_with_other_settings_is_refused_naming_them(tmp_path, made, capsys):
    out = tmp_path / "reach.npz"
    assert main(_argv(out)) == 0 and made == [1]
    settings = load_reachable_file(str(out))["line"]["settings"]
    from sculptbot.apps.commands.eval_sculpt_setup import WEIGHTS
    with open(WEIGHTS["random-data"], "rb") as fh:
        model = hashlib.sha256(fh.read()).hexdigest()
    assert settings == {"grasps": 1, "shortlist": 1, "explore": 0, "seed": 0, "fidelity": "fast", "floor_rounds": 3,
                        "model": "services/model/weights/dynamics_approx.pt", "model_sha256": model}
    refused(capsys, r"reach\.npz holds shapes made with other settings: --grasps 1 \(line\), not 2; --shortlist 1 "
                    r"\(line\), not 2; --explore 0 \(line\), not 1; --seed 0 \(line\), not 4; --fidelity fast "
                    r"\(line\), not default",
            ["targets", "reachable", "--shapes", "line", "T", "--grasps", "2", "--shortlist", "2", "--explore", "1",
             "--seed", "4", "--fidelity", "default", "--out", str(out)])
    refused(capsys, r"--floor-rounds 3 \(line\), not 5", _argv(out, "--shapes", "T", "--floor-rounds", "5"))
    assert made == [1]
    assert main(_argv(out, "--shapes", "line", "T")) == 0 and made == [1, 1]   # the same settings: extended
    assert list(load_reachable_file(str(out))) == ["T", "line"]


def test_the_committed_file_loads_and_resumes_on_its_recorded_fidelity(tmp_path, made, capsys):
    stored = load_reachable_file(REACHABLE)   # made before the settings were stored: its fidelity only
    assert all(v["settings"] == {"fidelity": "fast"} for v in stored.values())
    out = tmp_path / "reachable.npz"
    shutil.copy(REACHABLE, out)
    assert main(_argv(out)) == 0 and made == []                  # fast, as recorded: accepted, nothing to make
    refused(capsys, r"--fidelity fast \(X, T, square, line, cylinder, triangle, cone, pyramid\), not default",
            _argv(out, "--fidelity", "default"))
    save_reachable_file(str(out), {k: v for k, v in stored.items() if k != "line"})
    capsys.readouterr()
    assert main(_argv(out)) == 0 and made == [1]                 # a shape added to it records its settings
    assert "record only some settings" in capsys.readouterr().out
    again = load_reachable_file(str(out))
    assert again["line"]["settings"]["grasps"] == 1 and again["X"]["settings"] == {"fidelity": "fast"}
    np.testing.assert_array_equal(again["X"]["cloud"], stored["X"]["cloud"])


def test_a_second_build_of_the_same_file_is_refused_naming_the_first(tmp_path, made, capsys):
    out = tmp_path / "reach.npz"
    with OutputLock(str(out), "targets reachable"):
        refused(capsys, r"--out .*reach\.npz is being written by targets reachable \(pid \d+\)", _argv(out))
    assert made == [] and not out.exists()


def test_save_writes_atomically_through_a_temporary_file_of_its_own(tmp_path, monkeypatch):
    out = tmp_path / "reach.npz"
    one = {"line": {"actions": np.zeros((1, 5)), "cloud": np.zeros((64, 3)), "cd_ideal": np.ones(2),
                    "floor_cd": np.ones(3), "fidelity": "fast", "settings": {"grasps": 1}}}
    (tmp_path / "reach.npz.tmp.npz").mkdir()   # the name every writer used to share, taken
    save_reachable_file(str(out), one)
    assert load_reachable_file(str(out))["line"]["settings"] == {"grasps": 1, "fidelity": "fast"}
    before = out.read_bytes()

    def broken(*a, **kw):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez_compressed", broken)
    with pytest.raises(OSError, match="disk full"):
        save_reachable_file(str(out), {**one, "T": one["line"]})
    assert out.read_bytes() == before                                      # the file as it was
    assert sorted(os.listdir(tmp_path)) == ["reach.npz", "reach.npz.tmp.npz"]   # and no temporary left


@pytest.mark.parametrize("damage, said", [
    (lambda s: s.update(cloud=np.zeros((5, 2))), "its cloud is (5, 2) float64, not (N >= 64, 3) points"),
    (lambda s: s["cloud"].__setitem__((0, 0), np.nan), "its cloud holds NaN or infinite points"),
    (lambda s: s.update(actions=np.zeros((3, 4))), "its actions are (3, 4), not finite (K, 5) grasps"),
    (lambda s: s.update(floor_cd=np.array([np.inf])), "its observation floor (floor_cd) is not finite CDs")])
def test_a_stored_target_that_is_not_usable_is_refused_naming_the_shape(tmp_path, damage, said):
    shapes = load_reachable_file(REACHABLE)
    line = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in shapes["line"].items()}
    damage(line)
    save_reachable_file(str(tmp_path / "r.npz"), {"line": line})
    with pytest.raises(ValueError, match=rf"r.npz: shape 'line': {re.escape(said)}"):
        load_reachable_file(str(tmp_path / "r.npz"))
