"""The collections' dataset file (sculptbot/apps/dataset_file.py) and how services/model/dataset.py reads a
folder of them: a file keeps the settings that made it and refuses a resume with others; a rewrite in
progress is never a shard; files get the umask's mode; a folder whose shards repeat a trajectory is refused;
an unwritable --out is refused before any work."""
from __future__ import annotations

import os
import re
import shutil
import stat
import subprocess

import numpy as np
import pytest

from sculptbot.apps.dataset_file import DatasetFile, check_writable
from services.model import dataset as ds
from tests.conftest import refused

SETTINGS = {"in_process": True, "grasps": 1, "seed": 1, "sampler": "uniform", "warmup": 0, "half": False,
            "shard_trajectories": 1, "fidelity": "fast"}


def _tr(t: int, step: int = 0) -> dict:
    cloud = np.full((2048, 3), t * 1e-3, np.float32)   # metres, as datasets are (one value per trajectory)
    return {"states": cloud, "next_states": cloud, "actions": np.zeros(5), "requested": np.zeros(5),
            "trajectory": np.int32(t), "step": np.int32(step), "gt_states": cloud, "gt_next": cloud}


def test_a_resume_with_other_settings_is_refused_naming_each_with_both_values(tmp_path):
    path = str(tmp_path / "d.npz")
    DatasetFile(path, 1, settings=SETTINGS).add([_tr(0)])
    assert DatasetFile(path, 1, settings=dict(SETTINGS)).done() == {0}          # the same settings: resumed
    other = {**SETTINGS, "seed": 99, "half": True, "sampler": "rim"}
    with pytest.raises(ValueError) as err:
        DatasetFile(path, 1, settings=other)
    assert str(err.value).startswith(f"{path} was collected with other settings: --half off in the file, on now; "
                                     "--sampler uniform in the file, rim now; --seed 1 in the file, 99 now.")
    assert "fidelity" not in str(err.value)
    assert DatasetFile(path, 1).settings == SETTINGS                           # kept when no run's are given


def test_a_file_without_recorded_settings_is_not_resumed_but_still_loads(tmp_path):
    """data/ holds datasets made before collections recorded settings: training and the tests load them
    (services/model/dataset.py ignores the settings), and a collection refuses to extend them."""
    with pytest.raises(ValueError, match="data/random.npz was written before collections recorded their "
                                         r"settings.*collect into another --out.*the old file still loads"):
        DatasetFile("data/random.npz", 10, settings={**SETTINGS, "grasps": 10})
    assert DatasetFile("data/random.npz", 10).settings is None and len(ds.load("data/random.npz")) == 150
    path = str(tmp_path / "new.npz")
    DatasetFile(path, 1, settings=SETTINGS).add([_tr(0)])
    assert ds.load(path).trajectory.tolist() == [0]                            # the settings do not disturb


def test_a_damaged_file_is_refused_naming_it(tmp_path):
    """A file whose arrays fail their CRC (bit rot, a bad copy) failed the collection with numpy's "Bad
    CRC-32 for file 'next_states.npy'", naming no file."""
    import zipfile
    path = tmp_path / "d.npz"
    DatasetFile(str(path), 1, settings=SETTINGS).add([_tr(0)])
    with zipfile.ZipFile(path) as z:
        info = z.getinfo("next_states.npy")
    data = bytearray(path.read_bytes())
    start = info.header_offset + 30 + len(info.filename) + len(info.extra) + 200   # inside the array's bytes
    data[start:start + 16] = b"\xff" * 16
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=rf"{re.escape(str(path))} is damaged \((BadZipFile|error): "):
        DatasetFile(str(path), 1, settings=SETTINGS)


def test_a_rewrite_in_progress_is_never_read_as_a_shard(tmp_path, monkeypatch):
    """What a reader finds if the writer is killed mid-rewrite (before the bytes, or after them but before
    the rename): the folder's shards as they were; the temporary file is hidden and not *.npz."""
    folder = tmp_path / "shards"
    DatasetFile(str(folder / "shard-000.npz"), 1, settings=SETTINGS).add([_tr(0)])
    growing = DatasetFile(str(folder / "shard-001.npz"), 1, settings=SETTINGS)
    real, seen = np.savez_compressed, []

    def killed_here(file, **arrays):
        seen.append(sorted(os.listdir(folder)))
        assert ds.load(folder).trajectory.tolist() == [0]
        real(file, **arrays)
        assert ds.load(folder).trajectory.tolist() == [0]

    monkeypatch.setattr(np, "savez_compressed", killed_here)
    growing.add([_tr(1)])
    monkeypatch.undo()
    temps = [n for n in seen[0] if not n.startswith("shard-")]
    assert len(temps) == 1 and re.fullmatch(r"\.shard-001\.npz\.\w+\.part", temps[0]), seen
    assert ds.load(folder).trajectory.tolist() == [0, 1]
    # a SIGKILL leaves its temporary file: readers skip it, the next collection there removes it
    shutil.copy(folder / "shard-001.npz", folder / ".shard-001.npz.0123456789ab.part")
    assert ds.load(folder).trajectory.tolist() == [0, 1]
    DatasetFile(str(folder / "shard-001.npz"), 1, settings=SETTINGS).remove_leftovers()
    assert sorted(os.listdir(folder)) == ["shard-000.npz", "shard-001.npz"]


def test_files_get_the_umasks_mode(tmp_path):
    old = os.umask(0o022)
    try:
        DatasetFile(str(tmp_path / "a.npz"), 1, settings=SETTINGS).add([_tr(0)])
        os.umask(0o077)
        DatasetFile(str(tmp_path / "b.npz"), 1, settings=SETTINGS).add([_tr(0)])
    finally:
        os.umask(old)
    assert stat.S_IMODE(os.stat(tmp_path / "a.npz").st_mode) == 0o644
    assert stat.S_IMODE(os.stat(tmp_path / "b.npz").st_mode) == 0o600


def test_a_folder_whose_shards_repeat_a_trajectory_is_refused_naming_them(tmp_path):
    """As a resume with another --shard-trajectories used to make: trajectory 2 in shard-000 (of 3) and in
    shard-001 (of 2)."""
    folder = tmp_path / "mixed"
    DatasetFile(str(folder / "shard-000.npz"), 1).add([_tr(0), _tr(1), _tr(2)])
    DatasetFile(str(folder / "shard-001.npz"), 1).add([_tr(2), _tr(3)])
    with pytest.raises(ValueError, match=r"mixed: shards repeat trajectories: trajectory 2 in shard-000.npz and "
                                         r"shard-001.npz\. A trajectory was collected twice"):
        ds.load(folder)
    DatasetFile(str(tmp_path / "far.npz"), 1).add([_tr(500)])
    with pytest.raises(ValueError, match="appear in more than one dataset"):   # any two of several, too
        ds.load(f"{folder / 'shard-001.npz'},{tmp_path / 'far.npz'},{folder / 'shard-001.npz'}")


@pytest.fixture
def unwritable(tmp_path):
    """A folder this process cannot write in (for root: the immutable attribute, where chattr works)."""
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o555)
    immutable = False
    probe = folder / "probe"
    try:
        probe.touch()
        probe.unlink()
        immutable = bool(shutil.which("chattr")) and subprocess.run(
            ["chattr", "+i", str(folder)], capture_output=True).returncode == 0
        if not immutable:
            folder.chmod(0o755)
            pytest.skip("cannot make a folder unwritable here (root without chattr)")
    except PermissionError:
        pass
    yield folder
    if immutable:
        subprocess.run(["chattr", "-i", str(folder)], check=True)
    folder.chmod(0o755)


def test_an_unwritable_out_is_refused_before_any_trajectory(unwritable, capsys):
    with pytest.raises(ValueError, match=f"cannot write the dataset into {unwritable} "):
        check_writable(str(unwritable / "x.npz"))
    for argv in (["collect", "random", "--in-process", "--trajectories", "1", "--grasps", "1", "--no-progress",
                  "--out", str(unwritable / "x.npz")],
                 ["collect", "random", "--in-process", "--trajectories", "1", "--grasps", "1", "--no-progress",
                  "--shard-trajectories", "1", "--out", str(unwritable / "shards")],
                 ["collect", "demo", "--shapes", "X", "--per-shape", "1", "--max-grasps", "1", "--samples", "2",
                  "--fidelity", "fast", "--no-progress", "--out", str(unwritable / "demo.npz")]):
        refused(capsys, "cannot write the dataset into .*ro", argv)
    assert os.listdir(unwritable) == []
