"""Resuming `train dynamics` / `train tokenizer`: the tokenizer however it is named, a --steps below the step
reached, leftovers of killed writes of the shared code cache and of exports, checkpoints and caches whose bits
changed on disk (torch.load does not check the zip's CRC32), and a log line a kill cut short. Tiny models on
the CPU: each test runs in seconds."""
from __future__ import annotations

import fcntl
import os
import shutil
import struct
import threading
import zipfile
from pathlib import Path

import pytest
import torch

from tests.test_dynamics import make_dataset

REPO = Path(__file__).resolve().parents[1]
TINY_TOKENIZER = {"num_tokens": 32, "encoder_dims": 16, "tokens_dims": 8, "decoder_dims": 16,
                  "enc_hidden": [8, 16, 16], "dgcnn_width": 8, "mlp_hidden": 16, "fold_hidden": 8}


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    from services.model.dvae import DiscreteVAE, save_official
    d = tmp_path_factory.mktemp("ckpts")
    torch.manual_seed(0)
    save_official(DiscreteVAE.from_preset("cpu").eval(), d / "other_tok.pth")   # not the default tokenizer
    return {"data": make_dataset(d / "data.npz"), "other_tok": d / "other_tok.pth"}


def _dyn(files, out, **kw):
    from services.model.train_dynamics import TrainConfig
    return TrainConfig(**{**dict(data=str(files["data"]), steps=4, batch=2, rotations=2, width=16, hidden=16,
                                 layers=1, tokenizer=str(files["other_tok"]), test_fraction=0.34, device="cpu",
                                 out=str(out)), **kw})


def _tok(out, **kw):
    from services.model.train_tokenizer import TrainConfig
    return TrainConfig(**{**dict(steps=4, batch=2, corpus_size=16, heldout_size=8, val_every=2, out=str(out),
                                 overrides=TINY_TOKENIZER, device="cpu"), **kw})


def _flip_in_largest_record(path: Path) -> str:
    """Flip one byte in the middle of the largest tensor record of torch's zip file; the record's name."""
    with zipfile.ZipFile(path) as z:
        rec = max((r for r in z.infolist() if "/data/" in r.filename), key=lambda r: r.file_size)
    raw = bytearray(path.read_bytes())
    name_len, extra_len = struct.unpack("<HH", raw[rec.header_offset + 26:rec.header_offset + 30])
    raw[rec.header_offset + 30 + name_len + extra_len + rec.file_size // 2] ^= 0x40
    path.write_bytes(bytes(raw))
    return rec.filename


def test_a_resume_takes_the_default_tokenizer_however_named_and_refuses_another_naming_both(files, tmp_path,
                                                                                           monkeypatch, capsys):
    """Naming the default tokenizer on a resume of a run that began without --tokenizer was refused as
    "another tokenizer"; so was the same file under another path."""
    from services.model.dynamics import default_tokenizer_path
    from services.model.train_dynamics import train
    monkeypatch.chdir(REPO)
    default = default_tokenizer_path()
    out = tmp_path / "run"
    train(_dyn(files, out, tokenizer=""), progress=False, stop_at=1)
    train(_dyn(files, out, tokenizer=os.path.relpath(default)), progress=False, stop_at=2)   # as the issue named it
    shutil.copy(default, tmp_path / "copy.pth")
    train(_dyn(files, out, tokenizer=str(tmp_path / "copy.pth")), progress=False, stop_at=3)   # same content
    ck = torch.load(train(_dyn(files, out, tokenizer=str(default)), progress=False), weights_only=False)
    assert ck["step"] == 4 and ck["meta"]["tokenizer_path"] == os.path.relpath(default)

    for other, what in ((files["other_tok"], r"sha256 [0-9a-f]{16}"), (tmp_path / "gone.pth", "no such file")):
        with pytest.raises(SystemExit, match=rf"ckpt-last.pth was trained with the tokenizer {os.path.relpath(default)} "
                                             rf"\(sha256 [0-9a-f]{{16}}\), not {other} \({what}\): give the run's"):
            train(_dyn(files, out, tokenizer=str(other), steps=5), progress=False)

    from sculptbot.apps import cli   # on the command line: one line, named as the command's
    capsys.readouterr()
    assert cli.main(["train", "dynamics", "--data", str(files["data"]), "--out", str(out), "--device", "cpu",
                     "--tokenizer", str(files["other_tok"]), "--batch", "2", "--rotations", "2", "--width", "16",
                     "--hidden", "16", "--layers", "1", "--test-fraction", "0.34", "--steps", "5"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("sculptbot train dynamics: error: ") and "other_tok.pth" in err[0]


def test_a_resume_past_its_steps_is_refused_and_at_its_steps_trains_nothing(files, tmp_path, capsys):
    """`--steps 2` on a checkpoint at step 4 exported the step-4 model and said "done"."""
    from sculptbot.apps import cli
    from services.model.train_tokenizer import train
    out = tmp_path / "run"
    flags = ["train", "dynamics", "--data", str(files["data"]), "--out", str(out), "--device", "cpu", "--tokenizer",
             str(files["other_tok"]), "--batch", "2", "--rotations", "2", "--width", "16", "--hidden", "16",
             "--layers", "1", "--test-fraction", "0.34", "--no-progress"]
    assert cli.main(flags + ["--steps", "4"]) == 0
    capsys.readouterr()
    assert cli.main(flags + ["--steps", "2", "--export", str(tmp_path / "m.pt")]) == 2
    err = capsys.readouterr().err
    assert ("sculptbot train dynamics: error: " in err and "ckpt-last.pth is at step 4, past --steps 2: nothing "
            "would be trained. Give --steps 4 to keep (or export) it as it is" in err)
    assert not (tmp_path / "m.pt").exists()
    assert cli.main(flags + ["--steps", "4", "--export", str(tmp_path / "m.pt")]) == 0   # the run as it is
    assert "nothing to train: the checkpoint is at step 4 already (--steps 4)" in capsys.readouterr().out
    assert torch.load(tmp_path / "m.pt", weights_only=False)["meta"]["steps"] == 4

    train(_tok(tmp_path / "tok"), progress=False)   # the tokenizer's training alike
    with pytest.raises(SystemExit, match=r"tok/ckpt-last.pth is at step 4, past --steps 3: nothing would be trained"):
        train(_tok(tmp_path / "tok", steps=3), progress=False)


def test_leftovers_of_killed_cache_and_export_writes_are_removed_and_runs_share_the_cache_in_turn(files, tmp_path):
    """A kill in the middle of writing the shared cache-*.pt or an --export left its hidden temp file for
    good (only the run's own checkpoint's were removed)."""
    from services.model.checkpoints import torch_save
    from services.model.train_dynamics import export, train
    from services.model.train_tokenizer import export_weights, train as train_tok
    out = tmp_path / "runs" / "a"
    ckpt = train(_dyn(files, out, steps=1), progress=False)
    cache = next((tmp_path / "runs").glob("cache-*.pt"))
    dead = {cache.parent / f".{cache.name}.0123456789ab.tmp", tmp_path / ".m.pt.0123456789ab.tmp",
            tmp_path / ".t.pth.0123456789ab.tmp"}
    for p in dead:
        p.write_bytes(b"half a file")
    kept = tmp_path / "runs" / ".cache-0123.pt.tmp"   # not a temp name of ours
    kept.write_bytes(b"someone's")
    train(_dyn(files, out, steps=2), progress=False)
    export(ckpt, tmp_path / "m.pt")
    export_weights(train_tok(_tok(tmp_path / "tok", steps=1), progress=False), tmp_path / "t.pth")
    assert not [p for p in dead if p.exists()] and kept.exists()

    # A second run needing the cache while another writes it waits for it (and leaves the writer's temp be).
    live = cache.parent / f".{cache.name}.fedcba987654.tmp"
    from sculptbot.runtime.output_lock import lock_path
    fd = os.open(lock_path(str(cache)), os.O_RDWR)
    fcntl.flock(fd, fcntl.LOCK_EX)
    live.write_bytes(b"being written")
    done = threading.Event()
    worker = threading.Thread(target=lambda: (train(_dyn(files, tmp_path / "runs" / "b", steps=1), progress=False),
                                              done.set()))
    try:
        worker.start()
        for _ in range(600):   # until it says it waits (60 s at most)
            log = tmp_path / "runs" / "b" / "train.log"
            if log.exists() and f"to finish writing {cache}" in log.read_text():
                break
            done.wait(0.1)
        assert "waiting for another process to finish writing" in log.read_text() and live.exists() and not done.is_set()
        torch_save(torch.load(cache, weights_only=True), cache)   # the writer finishes
        live.unlink()
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)
        worker.join(120)
    assert done.is_set() and f"precomputed codes from {cache}" in log.read_text()


@pytest.mark.parametrize("job", ["dynamics", "tokenizer"])
def test_a_checkpoint_whose_bits_changed_is_refused_naming_it_and_one_without_crcs_loads(files, tmp_path, job):
    """torch.load does not check the CRC32 torch.save writes for each record: a flipped bit in a tensor resumed
    (and exported) silently."""
    from services.model.checkpoints import CheckpointError, load_checkpoint
    from services.model import train_dynamics, train_tokenizer
    mod, cfg = (train_dynamics, _dyn(files, tmp_path / "run", steps=1)) if job == "dynamics" else \
        (train_tokenizer, _tok(tmp_path / "run", steps=1))
    ckpt = mod.train(cfg, progress=False)
    whole = torch.load(ckpt, weights_only=False)
    record = _flip_in_largest_record(ckpt)
    match = rf"run/ckpt-last.pth: damaged train {job} checkpoint \(its record {record} fails its CRC32 check.*" \
            r"restore a good copy, or move it away to start over"
    with pytest.raises(CheckpointError, match=match):
        mod.train(cfg, progress=False)
    with pytest.raises(CheckpointError, match=match):
        (mod.export if job == "dynamics" else mod.export_weights)(ckpt, tmp_path / "w.pt")
    assert not (tmp_path / "w.pt").exists()

    torch.serialization.set_crc32_options(False)   # a checkpoint written without CRCs still loads
    try:
        torch.save(whole, ckpt)
    finally:
        torch.serialization.set_crc32_options(True)
    assert load_checkpoint(ckpt, f"train {job}", mod.CKPT_KEYS)["step"] == 1


def test_a_damaged_code_cache_is_rebuilt_not_a_crash(files, tmp_path, capsys):
    """A cache whose token bits changed loaded, and training died of an index out of bounds."""
    from services.model.train_dynamics import train
    train(_dyn(files, tmp_path / "runs" / "a", steps=1), progress=False)
    cache = next((tmp_path / "runs").glob("cache-*.pt"))
    good = torch.load(cache, weights_only=True)
    record = _flip_in_largest_record(cache)
    capsys.readouterr()
    train(_dyn(files, tmp_path / "runs" / "b", steps=1), progress=False)
    assert (f"warning: cache {cache} is damaged (its record {record} fails its CRC32 check): rebuilding it"
            in capsys.readouterr().err)
    again = torch.load(cache, weights_only=True)
    assert all(torch.equal(good[k], again[k]) for k in good)


def test_a_log_line_a_kill_cut_short_stays_apart(tmp_path):
    from services.model.runlog import open_run_log
    (tmp_path / "train.log").write_text("2026-01-01 00:00:00 step 50 loss 0.1")   # killed mid-line
    log = open_run_log(tmp_path, progress=True)
    log("resumed")
    log.close()
    lines = (tmp_path / "train.log").read_text().splitlines()
    assert len(lines) == 2 and lines[0].endswith("loss 0.1") and lines[1].endswith(" resumed")
    log = open_run_log(tmp_path, progress=True)   # a whole last line gets no blank one after it
    log("again")
    log.close()
    assert len((tmp_path / "train.log").read_text().splitlines()) == 3


def test_a_sweep_whose_out_is_a_file_is_refused_naming_it(tmp_path, capsys):
    """--sweep skipped the --out check and failed with "[Errno 17] File exists" under `sculptbot train`."""
    from sculptbot.apps import cli
    (tmp_path / "afile").write_text("")
    out = str(tmp_path / "afile")
    assert cli.main(["train", "dynamics", "--device", "cpu", "--sweep", "lr=1e-3", "--out", out]) == 2
    assert (f"sculptbot train dynamics: error: --out {tmp_path / 'afile'} exists and is not a folder"
            in capsys.readouterr().err)
