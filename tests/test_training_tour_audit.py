"""A new user's tour of `train tokenizer`, `train dynamics` (and its --sweep) and `eval dynamics`, fed bad input:
each refusal is one line naming what was wrong (`sculptbot train dynamics: error: --batch ...`, exit 2), comes
before anything is trained or written, and leaves what was there (a dataset, other weights, a checkpoint) as it
was. Tiny models and data on the CPU: each test runs in seconds."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from services.model import dataset as ds
from tests.test_dynamics import tiny_files
from tests.test_training_checkpoints import TINY_TOKENIZER

TINY = ["--batch", "2", "--rotations", "2", "--width", "16", "--hidden", "16", "--layers", "1",
        "--test-fraction", "0.34", "--device", "cpu", "--no-progress"]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    return tiny_files(tmp_path_factory.mktemp("tour"))


def _main(capsys, *argv) -> tuple[int, list[str]]:
    """cli.main(argv): its exit code and its stderr's lines (bars and log lines go to stdout)."""
    from sculptbot.apps import cli
    capsys.readouterr()
    code = cli.main(list(argv))
    return code, capsys.readouterr().err.strip().splitlines()


def _dyn(files, out, *extra) -> list[str]:
    return ["train", "dynamics", "--data", str(files["data"]), "--tokenizer", str(files["tok"]), "--out", str(out),
            "--steps", "2", *TINY, *extra]


def _refused(capsys, argv, command: str, *needles: str) -> str:
    code, err = _main(capsys, *argv)
    assert code == 2 and len(err) == 1, err
    assert err[0].startswith(f"sculptbot {command}: error: "), err[0]
    for n in needles:
        assert n in err[0], err[0]
    return err[0]


def test_datasets_of_the_wrong_shapes_are_refused_naming_the_array(files, tmp_path):
    """Clouds of 10 points trained until the kNN failed ("selected index k out of range", exit 1); float or
    (T, 1) trajectory ids were cut or mis-split without a word; a scalar array was a TypeError."""
    arrays = dict(np.load(files["data"]))
    cases = {"float_ids": {"trajectory": arrays["trajectory"] + 0.5},
             "column_ids": {"trajectory": arrays["trajectory"].reshape(-1, 1)},
             "scalar": {"step": np.int32(0)}}
    said = {"float_ids": "trajectory must be (T,) integers",
            "column_ids": "trajectory must be (T,) integers, got int64 of shape (9, 1)",
            "scalar": "step must hold one entry per transition"}
    for name, change in cases.items():
        path = tmp_path / f"{name}.npz"
        np.savez(path, **{**arrays, **change})
        with pytest.raises(ValueError, match=rf"{name}.npz: " + said[name].replace("(", r"\(").replace(")", r"\)")):
            ds.load(path)
    assert len(ds.load(files["data"])) == 9   # the good one still loads
    # Clouds of 10 points load (evaluation takes clouds from 64 points), and the training refuses them.
    few = tmp_path / "few.npz"
    np.savez(few, **{**arrays, "states": arrays["states"][:, :10], "next_states": arrays["next_states"][:, :10]})
    from services.model.train_dynamics import TrainConfig, check_data_fits
    with pytest.raises(ValueError, match="its clouds have 10 points, fewer than the 512 the training draws"):
        check_data_fits(TrainConfig(data=str(few), batch=2), ds.load(few))


def test_out_of_range_flags_are_named_with_the_command_before_any_work(files, tmp_path, capsys):
    """They said `sculptbot train: error: ...`, not naming the command; a --batch over the data trained
    2 steps in 100 s (1000 of 80 samples); a tokenizer --batch over its corpus failed after making the
    corpus with numpy's "Cannot take a larger sample than population"."""
    out = tmp_path / "run"
    _refused(capsys, _dyn(files, out, "--steps", "0"), "train dynamics", "steps must be at least 1, got 0")
    _refused(capsys, _dyn(files, out, "--lr", "-1"), "train dynamics", "lr must be more than 0, got -1.0")
    _refused(capsys, _dyn(files, out, "--min-lr", "1"), "train dynamics", "min_lr must be at most 0.001")
    _refused(capsys, _dyn(files, out, "--batch", "50"), "train dynamics",
             "--batch 50 is more than the 12 training samples", "(6 transitions x 2 rotations)")
    _refused(capsys, _dyn(files, out, "--trajectories", "9"), "train dynamics", "--trajectories 9:", "holds 3 trajectories")
    tok = ["train", "tokenizer", "--out", str(tmp_path / "tok"), "--corpus-size", "8", "--heldout-size", "4",
           "--model-json", json.dumps(TINY_TOKENIZER), "--device", "cpu", "--no-progress"]
    _refused(capsys, tok + ["--steps", "0"], "train tokenizer", "steps must be at least 1")
    _refused(capsys, tok + ["--batch", "9"], "train tokenizer", "batch must be at most the corpus size, 8", "got 9")
    assert not out.exists() and not (tmp_path / "tok").exists()   # refused before anything was made


def test_an_output_that_cannot_be_written_is_refused_naming_it(files, tmp_path, capsys, monkeypatch):
    """An --out in a read-only place failed at the output lock: `sculptbot train: failed: [Errno 13]
    Permission denied: '/sys/.x.lock'` (exit 1), or `error: [Errno 2] ... '/proc/.x.lock'`."""
    import sculptbot.runtime.files as files_mod
    (tmp_path / "a_file").write_text("x")
    _refused(capsys, _dyn(files, tmp_path / "a_file" / "run"), "train dynamics",
             f"--out {tmp_path / 'a_file' / 'run'}: {tmp_path / 'a_file'} is a file, not a folder")
    locked = tmp_path / "read_only"
    locked.mkdir()
    real = files_mod.probe_writable

    def probe(folder):   # as a read-only mount answers (the tests run as root, whom permissions do not stop)
        if Path(folder) == locked:
            raise PermissionError(13, "Read-only file system")
        real(folder)
    monkeypatch.setattr(files_mod, "probe_writable", probe)
    _refused(capsys, _dyn(files, locked / "run"), "train dynamics", f"cannot write in {locked} (Read-only file system)")
    _refused(capsys, ["train", "tokenizer", "--out", str(locked / "tok"), "--steps", "1"], "train tokenizer",
             f"--out {locked / 'tok'}: cannot write in {locked}")
    (tmp_path / "runs").mkdir()
    _refused(capsys, _dyn(files, tmp_path / "runs" / "run", "--export", str(locked / "m.pt")), "train dynamics",
             f"--export {locked / 'm.pt'}: cannot write in {locked}")
    assert not (tmp_path / "runs" / "run").exists() and list(locked.iterdir()) == []


def test_an_export_never_replaces_what_is_not_weights_of_its_kind(files, tmp_path, capsys):
    """`--export` over the training data, a tokenizer, the other job's weights or a checkpoint replaced it
    (exit 0): the dataset and the tokenizer the run trained with were gone. A re-export over weights of its own
    kind (retraining in place) still replaces them."""
    out = tmp_path / "run"
    data = tmp_path / "data.npz"
    data.write_bytes(files["data"].read_bytes())
    tok = tmp_path / "tok.pth"
    tok.write_bytes(files["tok"].read_bytes())
    before = {p: p.read_bytes() for p in (data, tok)}
    argv = ["train", "dynamics", "--data", str(data), "--tokenizer", str(tok), "--out", str(out), "--steps", "2", *TINY]
    _refused(capsys, argv + ["--export", str(data)], "train dynamics", f"--export {data}: it does not read as torch weights")
    _refused(capsys, argv + ["--export", str(tok)], "train dynamics", f"--export {tok}: it holds tokenizer weights")
    _refused(capsys, argv + ["--export", str(out / "ckpt-last.pth")], "train dynamics", "the run's own checkpoint")
    assert not out.exists() and all(p.read_bytes() == b for p, b in before.items())

    assert _main(capsys, *argv, "--export", str(tmp_path / "m.pt"))[0] == 0
    assert _main(capsys, *argv, "--export", str(tmp_path / "m.pt"))[0] == 0   # its own kind: replaced
    _refused(capsys, argv + ["--export", str(out / "ckpt-last.pth")], "train dynamics", "the run's own checkpoint")
    ckpt = (out / "ckpt-last.pth").read_bytes()
    tok_run = ["train", "tokenizer", "--out", str(tmp_path / "tok_run"), "--steps", "1", "--batch", "2",
               "--corpus-size", "4", "--heldout-size", "2", "--model-json", json.dumps(TINY_TOKENIZER),
               "--device", "cpu", "--no-progress"]
    _refused(capsys, tok_run + ["--export", str(tmp_path / "m.pt")], "train tokenizer", "it holds dynamics weights")
    _refused(capsys, tok_run + ["--export", str(out / "ckpt-last.pth")], "train tokenizer", "a training checkpoint")
    assert (out / "ckpt-last.pth").read_bytes() == ckpt and not (tmp_path / "tok_run").exists()
    # and the run still resumes from its checkpoint
    assert _main(capsys, *argv[:-len(TINY) - 2], "--steps", "3", *TINY)[0] == 0
    assert torch.load(out / "ckpt-last.pth", weights_only=False)["step"] == 3


def test_a_tokenizer_that_is_a_dynamics_model_is_named(files, tmp_path, capsys):
    """`--tokenizer dynamics.pt` said `sculptbot train: error: enc_hidden`."""
    from services.model.configs import DEFAULT_WEIGHTS
    _refused(capsys, [*_dyn(files, tmp_path / "run")[:4], "--tokenizer", str(DEFAULT_WEIGHTS), "--out",
                      str(tmp_path / "run"), "--steps", "2", *TINY], "train dynamics",
             f"tokenizer weights {DEFAULT_WEIGHTS}: not a tokenizer", "a dynamics model's weights")


def test_a_sweep_checks_every_run_before_the_first_trains(files, tmp_path, capsys):
    """A value given twice trained the same folder twice; a --tokenizer path swept made folders in folders
    (`out/tokenizer=out/tok1.pth`), and a missing tokenizer of the second run stopped the sweep after the
    first had trained."""
    out = tmp_path / "sweep"
    _refused(capsys, _dyn(files, out, "--sweep", "lr=1e-3,0.001"), "train dynamics", "0.001 given twice")
    _refused(capsys, _dyn(files, out, "--sweep", "lr=1e-3", "--sweep", "lr=2e-3"), "train dynamics",
             "lr is swept twice")
    _refused(capsys, _dyn(files, out, "--sweep", f"tokenizer={files['tok']},{tmp_path / 'gone.pth'}"),
             "train dynamics", f"tokenizer weights {tmp_path / 'gone.pth'}: no such file")
    _refused(capsys, _dyn(files, out, "--sweep", "lr=1e-3,-1"), "train dynamics", "lr must be more than 0")
    _refused(capsys, _dyn(files, out, "--sweep", "batch=2,50"), "train dynamics",   # the second run's, up front
             "batch=50: --batch 50 is more than the 12 training samples")
    assert not any(p.is_dir() for p in out.glob("*")) if out.exists() else True
    code, _ = _main(capsys, *_dyn(files, out, "--sweep", f"tokenizer={files['tok']}"))
    assert code == 0
    runs = [p for p in out.iterdir() if p.is_dir()]
    assert [p.name for p in runs] == [f"tokenizer={str(files['tok']).replace('/', '_')}"]
    assert (runs[0] / "ckpt-last.pth").is_file()


def test_eval_refuses_a_report_over_weights_and_a_model_named_twice(files, tmp_path, capsys):
    """`--json` over a weights file (not an input of the evaluation) replaced it with the report; a second
    `--model mine=...` dropped the first without a word; a dataset all trained on said
    `sculptbot eval: error: ...`."""
    from services.model.train_dynamics import TrainConfig, export, train
    cfg = TrainConfig(data=str(files["data"]), tokenizer=str(files["tok"]), steps=2, batch=2, rotations=2, width=16,
                      hidden=16, layers=1, test_fraction=0.34, device="cpu", out=str(tmp_path / "run"))
    model = export(train(cfg, progress=False), tmp_path / "m.pt")
    other = tmp_path / "other.pt"
    other.write_bytes(model.read_bytes())
    base = ["eval", "dynamics", "--data", str(files["data"]), "--model", f"mine={model}"]
    _refused(capsys, base + ["--json", str(other)], "eval dynamics", f"--json {other} exists and is not a JSON report")
    assert other.read_bytes() == model.read_bytes()
    _refused(capsys, base + ["--model", f"mine={other}"], "eval dynamics", "--model 'mine' given twice")
    seen = tmp_path / "seen.npz"
    arrays = dict(np.load(files["data"]))
    keep = np.isin(arrays["trajectory"], torch.load(model, weights_only=False)["meta"]["train_trajectories"])
    np.savez(seen, **{k: v[keep] for k, v in arrays.items()})
    _refused(capsys, ["eval", "dynamics", "--data", str(seen), "--model", f"mine={model}"], "eval dynamics",
             f"no held-out trajectories: every trajectory of {seen} was trained on")
    report = tmp_path / "report.json"
    assert _main(capsys, *base, "--json", str(report))[0] == 0
    assert _main(capsys, *base, "--json", str(report))[0] == 0   # its own report: replaced
    assert "no change (next = current)" in json.loads(report.read_text())
