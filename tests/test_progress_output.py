"""Progress bars only on a terminal (sculptbot/apps/progress.py): a command whose output goes to a log file or
a pipe writes plain lines, never a bar's carriage-return updates. `collect random` and `train` drew their
bars with tqdm directly, into `> log 2>&1` and `| tail` alike. Tiny sizes: each command runs in seconds."""
from __future__ import annotations

import io
import subprocess
import sys
from argparse import Namespace

import pytest

from tests.conftest import ROOT, sculptbot_cmd

BAR_SIGNS = ("\r", "\u2588", "%|", "it/s", "s/it")   # tqdm's updates, its blocks, its rate


def _run_to_file_and_pipe(tmp_path, *args: str) -> tuple[str, str]:
    """The command with stdout to a file and stderr to a pipe, as `> log` and `2>&1 | tail` give it."""
    log = tmp_path / "log"
    with open(log, "wb") as out:   # bytes: text mode would turn a bar's "\r" into "\n"
        proc = subprocess.run(sculptbot_cmd(*args), stdout=out, stderr=subprocess.PIPE, cwd=ROOT,
                              stdin=subprocess.DEVNULL, timeout=300)
    stdout, stderr = log.read_bytes().decode(), proc.stderr.decode()
    assert proc.returncode == 0, stdout + stderr
    return stdout, stderr


def _no_bar(*streams: str) -> None:
    for text in streams:
        for sign in BAR_SIGNS:
            assert sign not in text, f"{sign!r} in {text!r}"


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A dataset of 9 transitions and a tokenizer, as tests/test_training_checkpoints.py trains on."""
    import torch

    from services.model.dvae import DiscreteVAE, save_official
    from tests.test_dynamics import make_dataset
    d = tmp_path_factory.mktemp("tiny")
    torch.manual_seed(0)
    save_official(DiscreteVAE.from_preset("cpu").eval(), d / "tok.pth")
    return {"data": make_dataset(d / "data.npz"), "tok": d / "tok.pth"}


def test_collect_random_in_process_into_a_log_file_draws_no_bar(tmp_path):
    out, err = _run_to_file_and_pipe(tmp_path, "collect", "random", "--in-process", "--trajectories", "1",
                                     "--grasps", "1", "--out", str(tmp_path / "r.npz"))
    _no_bar(out, err)
    assert "trajectories:" not in out + err
    assert f"collect: 1 of 1 trajectories (1 transitions) in {tmp_path / 'r.npz'}" in out


def test_train_dynamics_into_a_pipe_draws_no_bar_and_prints_its_log_lines(tmp_path, tiny):
    out, err = _run_to_file_and_pipe(
        tmp_path, "train", "dynamics", "--data", str(tiny["data"]), "--tokenizer", str(tiny["tok"]),
        "--steps", "2", "--batch", "2", "--rotations", "2", "--width", "16", "--hidden", "16", "--layers", "1",
        "--test-fraction", "0.34", "--device", "cpu", "--out", str(tmp_path / "dyn" / "run"))
    _no_bar(out, err)
    assert "encoding" not in out + err and "dynamics[" not in out + err
    assert "precomputed codes ->" in out and "done at step 2" in out   # train.log's lines instead of the bar


def test_train_tokenizer_into_a_pipe_draws_no_bar(tmp_path):
    model = ('{"num_tokens": 32, "encoder_dims": 16, "tokens_dims": 8, "decoder_dims": 16, "enc_hidden": [8, 16, 16],'
             ' "dgcnn_width": 8, "mlp_hidden": 16, "fold_hidden": 8}')
    out, err = _run_to_file_and_pipe(
        tmp_path, "train", "tokenizer", "--steps", "2", "--batch", "2", "--corpus-size", "16", "--heldout-size", "8",
        "--val-every", "2", "--model-json", model, "--device", "cpu", "--out", str(tmp_path / "tok"))
    _no_bar(out, err)
    assert "tokenizer:" not in out + err and "done at step 2" in out


class _Stream(io.StringIO):
    def __init__(self, tty: bool):
        super().__init__()
        self.tty = tty

    def isatty(self) -> bool:
        return self.tty


@pytest.mark.parametrize("stdout_tty,stderr_tty,no_progress,bar", [
    (True, True, False, True), (True, True, True, False),      # a terminal: a bar unless --no-progress
    (False, True, False, False),                                # `> log`, `| tail`: the lines go elsewhere
    (True, False, False, False),                                # `2> err`: tqdm's stream is a file
    (False, False, False, False)])
def test_a_bar_is_wanted_only_when_both_streams_are_terminals(monkeypatch, stdout_tty, stderr_tty, no_progress,
                                                              bar):
    from sculptbot.apps.progress import wanted
    monkeypatch.setattr(sys, "stdout", _Stream(stdout_tty))
    monkeypatch.setattr(sys, "stderr", _Stream(stderr_tty))
    assert wanted(Namespace(no_progress=no_progress)) is bar
    assert wanted(Namespace()) is (stdout_tty and stderr_tty)    # a command without the flag


def test_without_a_bar_a_long_job_prints_a_count_line_now_and_then(capsys):
    from sculptbot.apps.progress import bar
    with bar(3, "grasps", False, every_s=0) as progress:   # every update is "long enough" apart
        progress.update()
        progress.write("collect: a line of the job's own")
    with bar(3, "grasps", False) as progress:              # without every_s: only the job's lines
        progress.update(3)
    out = capsys.readouterr().out
    assert out.startswith("grasps: 1/3 after 0 s\ncollect: a line of the job's own\n") and out.count("\n") == 2
