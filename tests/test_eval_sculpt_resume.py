"""`sculptbot eval sculpt` resumes without mixing settings or losing a finished run: one job per report
folder (its lock), one setting per folder (weights by content, --oracle-keep too; --report-only checks it),
a cut last line of runs.jsonl dropped before the next record, and a folder that cannot be written refused
before any episode. The episodes are faked (cell_pool.run_jobs) and the report's plotting left out: fast."""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess

import numpy as np
import pytest

from sculptbot.apps.cli import main
from sculptbot.apps.commands import eval_sculpt, eval_sculpt_report
from sculptbot.runtime.output_lock import OutputLock
from tests.conftest import refused

WRITE_REPORT = eval_sculpt_report.write_report   # the real one (the fixture leaves the plotting out)


def _result(job: dict) -> dict:
    return {"grasps": 1, "initial_cd": 0.01, "final_cd": 0.002 * job["max_grasps"], "stop": "max_grasps",
            "seconds": 0.1, "steps": [{"step": 0, "note": "x" * 300}], "result": np.zeros((8, 3)),
            "initial_iou": 0.5, "initial_height_error_mm": 3.0, "iou": 0.6, "height_error_mm": 2.0}


@pytest.fixture
def episodes(monkeypatch):
    """The jobs each command ran (lists of jobs), with fake episodes and no plotting."""
    ran = []

    def run_jobs(jobs, job_fn, workers=1, cell_kwargs=None, ray=None):
        ran.append(list(jobs))
        for job in jobs:
            yield job, _result(job)

    monkeypatch.setattr("sculptbot.apps.cell_pool.run_jobs", run_jobs)
    monkeypatch.setattr(eval_sculpt, "check_weights_files", lambda paths: None)   # the weights here are fakes
    monkeypatch.setattr(eval_sculpt_report, "write_report",
                        lambda folder, runs, command: os.path.join(folder, "README.md"))
    return ran


def _argv(report, *more) -> list[str]:
    return ["eval", "sculpt", "--targets", "line", "--methods", "random/random-data", "--seeds", "0",
            "--max-grasps", "1", "--report", str(report), *more]


def _records(report) -> list[dict]:
    return [json.loads(line) for line in (report / "runs.jsonl").read_text().splitlines()]


def test_a_second_eval_on_the_same_report_is_refused_naming_the_first(tmp_path, episodes, capsys):
    report = tmp_path / "es"
    with OutputLock(str(report), "eval sculpt"):   # another `eval sculpt` on the same folder, still running
        refused(capsys, r"--report .*es is being written by eval sculpt \(pid \d+\)",
                _argv(report, "--max-grasps", "2", "--seeds", "1"))
    assert episodes == [] and not (report / "runs.jsonl").exists()
    assert main(_argv(report)) == 0 and len(_records(report)) == 1   # once it has ended


def test_report_only_refuses_runs_of_different_settings(tmp_path, episodes, capsys):
    report = tmp_path / "es"
    assert main(_argv(report)) == 0
    # What two commands at once used to leave: a run of another budget beside the first.
    with open(report / "runs.jsonl", "a") as fh:
        fh.write(json.dumps({**_records(report)[0], "seed": 1, "max_grasps": 2}) + "\n")
    for argv in (["eval", "sculpt", "--report-only", "--report", str(report)], _argv(report, "--seeds", "0", "1")):
        refused(capsys, r"holds runs of different settings: max_grasps 1 \(1 run\), 2 \(1 run\)", argv)
    with pytest.raises(ValueError, match="runs of different settings"):   # the report itself never averages them
        WRITE_REPORT(str(report), eval_sculpt.load_runs(str(report / "runs.jsonl")), "test")


def test_a_resume_with_other_weights_or_oracle_keep_is_refused(tmp_path, episodes, capsys):
    a, b = tmp_path / "a.pt", tmp_path / "b.pt"
    a.write_bytes(b"one")
    b.write_bytes(b"two")
    report = tmp_path / "es"
    assert main(_argv(report, "--weights", f"random-data={a}")) == 0
    run = _records(report)[0]
    assert run["weights"] == str(a) and run["weights_sha256"] == hashlib.sha256(b"one").hexdigest()
    refused(capsys, r"holds runs of random-data with weights .*a\.pt \(sha256 7692c3ad3540\), not .*b\.pt "
                    r"\(sha256 3fc4ccfe7458\): pass --weights random-data=FILE",
            _argv(report, "--seeds", "1", "--weights", f"random-data={b}"))
    a.write_bytes(b"changed in place")
    refused(capsys, r"with weights .*a\.pt .*\(the file changed since\)",
            _argv(report, "--seeds", "1", "--weights", f"random-data={a}"))
    a.write_bytes(b"one")
    assert main(_argv(report, "--seeds", "1", "--weights", f"random-data={a}")) == 0 and len(_records(report)) == 2
    # A folder whose runs hold two weights files for one data name is not one table either.
    with open(report / "runs.jsonl", "a") as fh:
        fh.write(json.dumps({**run, "seed": 2, "weights": str(b), "weights_sha256": "f" * 64}) + "\n")
    refused(capsys, r"different settings: weights of random-data .*a\.pt \(sha256 7692c3ad3540\) \(2 runs\), "
                    r".*b\.pt \(sha256 ffffffffffff\) \(1 run\)",
            ["eval", "sculpt", "--report-only", "--report", str(report)])
    oracle = tmp_path / "oracle"
    assert main(_argv(oracle, "--methods", "oracle", "--oracle-keep", "1")) == 0
    assert _records(oracle)[0]["oracle_keep"] == 1
    refused(capsys, r"holds oracle runs with oracle_keep \[1\], not 3: pass --oracle-keep 1",
            _argv(oracle, "--methods", "oracle", "--oracle-keep", "3", "--seeds", "1"))
    with open(oracle / "runs.jsonl", "a") as fh:
        fh.write(json.dumps({**_records(oracle)[0], "seed": 1, "oracle_keep": 3}) + "\n")
    refused(capsys, r"different settings: oracle_keep 1 \(1 run\), 3 \(1 run\)",
            ["eval", "sculpt", "--report-only", "--report", str(oracle)])


def test_runs_recorded_before_the_weights_hash_are_known_by_their_path(tmp_path, episodes, capsys):
    report = tmp_path / "es"
    assert main(_argv(report)) == 0
    # As the committed reports recorded them: no sha256; the path as given, relative to the repository here.
    old = {k: v for k, v in _records(report)[0].items() if k != "weights_sha256"}
    legacy = [old, {**old, "seed": 1, "weights": os.path.relpath(eval_sculpt.WEIGHTS["random-data"], eval_sculpt.ROOT)}]
    (report / "runs.jsonl").write_text("".join(json.dumps(r) + "\n" for r in legacy))
    assert eval_sculpt.mixed_settings(eval_sculpt.load_runs(str(report / "runs.jsonl"))) == []   # one file
    demo = eval_sculpt.WEIGHTS["demo-data"]
    refused(capsys, r"holds runs of random-data with weights .*dynamics_approx\.pt \(no sha256 recorded\), not "
                    r".*dynamics_demo\.pt", _argv(report, "--seeds", "2", "--weights", f"random-data={demo}"))
    assert main(_argv(report, "--seeds", "2")) == 0   # the same file: extended, the new run hashed
    runs = _records(report)
    assert len(runs) == 3 and runs[2]["weights_sha256"] and eval_sculpt.mixed_settings(runs) == []
    assert eval_sculpt.mixed_settings(runs + [{**old, "seed": 3, "weights": demo}]) != []


def test_a_cut_last_line_is_dropped_and_records_reach_the_disk(tmp_path, episodes, monkeypatch, capsys):
    synced = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(fd), real_fsync(fd))[1])
    report = tmp_path / "es"
    argv = _argv(report, "--seeds", "0", "1")
    assert main(argv) == 0 and len(_records(report)) == 2 and len(synced) >= 2
    os.truncate(report / "runs.jsonl", (report / "runs.jsonl").stat().st_size - 200)   # killed mid-write
    assert main(argv) == 0 and [j["seed"] for j in episodes[-1]] == [1]   # the cut run is made again ...
    assert "dropped its last line" in capsys.readouterr().err
    assert [r["seed"] for r in _records(report)] == [0, 1]                 # ... onto a line of its own
    assert main(argv) == 0 and len(episodes) == 2                          # and not a third time
    text = (report / "runs.jsonl").read_text()
    (report / "runs.jsonl").write_text(text.rstrip("\n"))   # a whole last record that lacks only its newline
    assert main(argv) == 0 and len(episodes) == 2           # is a run: kept
    assert main(_argv(report, "--seeds", "0", "1", "2")) == 0 and [j["seed"] for j in episodes[-1]] == [2]
    assert [r["seed"] for r in _records(report)] == [0, 1, 2]   # the next record on a line of its own


def _read_only(folder):
    """Make `folder` take no new files, even for root (chattr +i); returns the undo, or skips."""
    os.chmod(folder, 0o555)
    try:
        open(os.path.join(folder, ".probe"), "w").close()
    except PermissionError:
        return lambda: os.chmod(folder, 0o755)
    os.unlink(os.path.join(folder, ".probe"))
    if shutil.which("chattr") and subprocess.run(["chattr", "+i", folder], capture_output=True).returncode == 0:
        return lambda: (subprocess.run(["chattr", "-i", folder]), os.chmod(folder, 0o755))
    os.chmod(folder, 0o755)
    pytest.skip("no way to make a folder read-only here")


@pytest.mark.parametrize("which", ["report", "clouds"])
def test_a_report_folder_that_cannot_be_written_is_refused_before_any_episode(tmp_path, episodes, capsys, which):
    report = tmp_path / "es"
    (report / "clouds").mkdir(parents=True)
    undo = _read_only(str(report if which == "report" else report / "clouds"))
    try:
        refused(capsys, r"--report .*es: cannot write in .*(es|clouds) \(", _argv(report))
    finally:
        undo()
    assert episodes == []


def test_weights_that_are_no_model_are_refused_before_any_episode(tmp_path, capsys):
    fake = tmp_path / "fake.pt"
    fake.write_bytes(b"one")
    refused(capsys, r"eval sculpt: error: model weights .*fake\.pt: not a readable weights file",
            _argv(tmp_path / "es", "--weights", f"random-data={fake}"))
    assert not (tmp_path / "es" / "runs.jsonl").exists()
    (tmp_path / "es2").mkdir()
    (tmp_path / "es2" / "runs.jsonl").write_text('{"a": 1}\n')
    refused(capsys, r"--report-only: no runs in", ["eval", "sculpt", "--report-only", "--report", str(tmp_path / "es2")])
    assert eval_sculpt.load_runs(str(tmp_path / "es2" / "runs.jsonl")) == {}
    assert "runs.jsonl:1 is not a run record (it has no final_cd, grasps" in capsys.readouterr().err
    with open(tmp_path / "es2" / "runs.jsonl", "ab") as fh:   # bytes that are no UTF-8 (a damaged tail)
        fh.write(b"\x9c\xff\xfe garbage\n")
    assert eval_sculpt.load_runs(str(tmp_path / "es2" / "runs.jsonl")) == {}   # that line dropped, not a failure
    assert "runs.jsonl:2 is not a whole record; ignored" in capsys.readouterr().err


def test_a_result_cloud_is_written_whole_or_not_at_all(tmp_path, monkeypatch):
    """Written with a plain np.save, a cut write left a truncated .npy that a record could name; now a temp file
    fsynced and renamed (a helper audit of long jobs found it)."""
    save_cloud = eval_sculpt.save_cloud
    cloud = np.arange(30, dtype=np.float32).reshape(10, 3)
    path = tmp_path / "clouds" / "X-cem-0.npy"
    save_cloud(str(path), cloud)
    assert np.array_equal(np.load(path), cloud) and sorted(p.name for p in path.parent.iterdir()) == [path.name]

    def cut(f, array):   # the write dies half way
        f.write(b"\x93NUMPY")
        raise OSError("No space left on device")
    monkeypatch.setattr(np, "save", cut)
    with pytest.raises(Exception, match="No space left"):
        save_cloud(str(path.with_name("T-cem-0.npy")), cloud)
    assert sorted(p.name for p in path.parent.iterdir()) == [path.name]   # no partial file, no temp file
    monkeypatch.undo()
    killed = path.parent / f".{path.name}.0123456789ab.tmp"   # what a write a kill cut short leaves
    killed.write_bytes(b"\x93NUMPY")
    from sculptbot.runtime.files import remove_leftovers
    remove_leftovers(str(path.parent), every=True)   # as a run's start does, under the folder's lock
    assert sorted(p.name for p in path.parent.iterdir()) == [path.name]
