"""Long jobs killed at any moment (the audit of "long jobs survive a crash"): a tokenizer training killed
with SIGKILL twice resumes from its checkpoints and exports what a straight run exports; a dataset file whose
small arrays fail their CRC is refused naming it (it failed with numpy's "Bad CRC-32 for file
'trajectory.npy'", naming no file); sim_dataset holds its file's lock, removes the temporary files of killed
rewrites and names a damaged file; `collect demo` knows its --weights by content; `targets reachable` refuses
a damaged --out in one line; a refused training resume names the flags to give."""
from __future__ import annotations

import json
import os
import re
import signal
import struct
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from sculptbot.apps.dataset_file import FIELDS, SETTINGS_KEY, DatasetFile, check_existing
from sculptbot.runtime.output_lock import OutputBusy, OutputLock
from tests.conftest import refused

REPO = Path(__file__).resolve().parents[1]
TINY_TOKENIZER = {"num_tokens": 32, "encoder_dims": 16, "tokens_dims": 8, "decoder_dims": 16,
                  "enc_hidden": [8, 16, 16], "dgcnn_width": 8, "mlp_hidden": 16, "fold_hidden": 8}


def _flip_in(path: Path, member: str) -> None:
    """Flip one byte in the middle of `member`'s stored bytes in the zip at `path` (its CRC then fails)."""
    with zipfile.ZipFile(path) as z:
        rec = z.getinfo(member)
    raw = bytearray(path.read_bytes())
    name_len, extra_len = struct.unpack("<HH", raw[rec.header_offset + 26:rec.header_offset + 30])
    raw[rec.header_offset + 30 + name_len + extra_len + rec.compress_size // 2] ^= 0x55
    path.write_bytes(bytes(raw))


def _wait_for(predicate, what: str, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if proc.poll() is not None:
            raise AssertionError(f"the job ended (rc {proc.returncode}) before {what}: {proc.stdout.read()}")
        if time.monotonic() > deadline:
            proc.kill()
            raise AssertionError(f"no {what} within {timeout} s")
        time.sleep(0.05)


def test_a_tokenizer_training_killed_twice_resumes_and_exports_what_a_straight_run_does(tmp_path):
    from services.model.train_tokenizer import TrainConfig, export_weights, train
    settings = dict(steps=150, batch=2, corpus_size=16, heldout_size=8, val_every=50, ckpt_every_s=0.001,
                    device="cpu")
    train(TrainConfig(**settings, out=str(tmp_path / "straight"), overrides=TINY_TOKENIZER), progress=False)
    export_weights(tmp_path / "straight" / "ckpt-last.pth", tmp_path / "straight.pth")

    out = tmp_path / "killed"
    argv = [sys.executable, "-m", "sculptbot", "train", "tokenizer", "--no-progress", "--out", str(out),
            "--export", str(tmp_path / "killed.pth"), "--model-json", json.dumps(TINY_TOKENIZER),
            *[a for k, v in settings.items() for a in (f"--{k.replace('_', '-')}", str(v))]]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    log = out / "train.log"
    said = lambda text: log.exists() and log.read_text().count(text) > 0   # noqa: E731
    for mark in ("step 50 ", "step 100 "):   # SIGKILL mid-run, checkpointing every step: no handler runs
        proc = subprocess.Popen(argv, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        _wait_for(lambda: said(mark), repr(mark), proc)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
        proc.stdout.close()
    done = subprocess.run(argv, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    resumed = [int(s) for s in re.findall(r"resumed from \S+ at step (\d+)", log.read_text())]
    assert len(resumed) == 2 and resumed[0] >= 49 and resumed[1] >= 99, resumed   # not from zero
    a = torch.load(tmp_path / "straight.pth", weights_only=False)
    b = torch.load(tmp_path / "killed.pth", weights_only=False)
    assert a["step"] == b["step"] == 150 and a["metrics"] == b["metrics"]
    assert a["base_model"].keys() == b["base_model"].keys()
    assert all(torch.equal(a["base_model"][k], b["base_model"][k]) for k in a["base_model"])
    assert not [n for n in os.listdir(out) if n.startswith(".")]   # no temporary file left behind


def _tr(t: int, s: int) -> dict:
    cloud = np.zeros((16, 3), np.float32)
    return {"states": cloud, "next_states": cloud, "actions": np.zeros(5), "requested": np.zeros(5),
            "trajectory": np.int32(t), "step": np.int32(s), "gt_states": cloud, "gt_next": cloud}


@pytest.mark.parametrize("member", ["trajectory.npy", f"{SETTINGS_KEY}.npy"])
def test_a_dataset_file_whose_small_arrays_fail_their_crc_is_refused_naming_it(tmp_path, member, capsys):
    """check_existing read the trajectory ids and the settings outside any check: `collect` failed with
    "sculptbot collect: failed: Bad CRC-32 for file 'trajectory.npy' (BadZipFile; ...)", naming no file."""
    path = tmp_path / "d.npz"
    settings = {"grasps": 1, "seed": 0}
    DatasetFile(str(path), 1, settings=settings).add([_tr(0, 0)])
    _flip_in(path, member)
    damaged = rf"{re.escape(str(path))} is damaged \((BadZipFile|error): .*\): move it away"   # CRC, or inflating
    with pytest.raises(ValueError, match=damaged):
        check_existing(str(path), 1, FIELDS, settings)
    refused(capsys, rf"collect random: error: {damaged}",
            ["collect", "random", "--in-process", "--trajectories", "2", "--grasps", "1", "--out", str(path)])


def _sim_file(path: Path, seed: int = 0, steps: int = 1) -> None:
    """A finished sim_dataset file of one trajectory, as make_sim_dataset writes it (its settings)."""
    arrays = {k: np.asarray([v]) for k, v in _tr(0, 0).items()}
    arrays[SETTINGS_KEY] = np.asarray(json.dumps({"tool": "sim_dataset", "seed": seed, "steps": steps,
                                                  "points": 16}, sort_keys=True))
    np.savez(path, **arrays)


def test_sim_dataset_holds_its_lock_removes_killed_rewrites_and_names_a_damaged_file(tmp_path):
    """Two runs on one file each rewrote it with their own trajectories; a killed rewrite's `.NAME.*.tmp`
    stayed for good; an array failing its CRC ended in a traceback."""
    from sculptbot.apps.sim_dataset import make_sim_dataset
    path = tmp_path / "sim.npz"
    _sim_file(path)
    with OutputLock(str(path), "another sim_dataset"):
        with pytest.raises(OutputBusy, match="being written by another sim_dataset"):
            make_sim_dataset(path, 1, 1, points=16)
    left = tmp_path / ".sim.npz.0123456789ab.tmp"
    left.write_bytes(b"half a file")
    before = path.read_bytes()
    make_sim_dataset(path, 1, 1, points=16, log=lambda _: None)   # finished already: nothing to simulate
    assert not left.exists() and path.read_bytes() == before
    _flip_in(path, "states.npy")
    with pytest.raises(ValueError, match=rf"{re.escape(str(path))} is damaged \(Bad CRC-32 for file 'states.npy'\)"):
        make_sim_dataset(path, 1, 1, points=16)


def test_collect_demo_knows_its_weights_by_content(tmp_path, capsys):
    """A resume of `collect demo --weights W` after W was retrained in place went on with the new model into
    the same file: the weights were compared by path. A file collected before the sha256 was stored is
    known by its path, as before; weights that are not there are refused before any cell."""
    import shutil

    from sculptbot.apps.cli import build_parser, main
    from sculptbot.apps.commands.collect_demo import DEMO_FIELDS, demo_settings
    weights = tmp_path / "w.pt"
    shutil.copy(REPO / "services/model/weights/dynamics_approx.pt", weights)
    out = tmp_path / "demo.npz"
    argv = ["collect", "demo", "--planner", "random", "--weights", str(weights), "--shapes", "line",
            "--per-shape", "1", "--max-grasps", "1", "--fidelity", "fast", "--no-progress", "--out", str(out)]

    def made(settings: dict) -> None:
        cloud = np.zeros((2048, 3), np.float32)
        f = DatasetFile(str(out), None, DEMO_FIELDS, settings=settings)
        f.add([{**_tr(0, 0), "states": cloud, "next_states": cloud, "gt_states": cloud, "gt_next": cloud,
                "target": "line"}],
              {"trajectory": 0, "target": "line", "grasps": 1, "initial_cd": 0.0, "final_cd": 0.0,
               "stop": "max_grasps", "seconds": 0.0})
    settings = demo_settings(build_parser("collect").parse_args(argv), None)
    made(settings)
    assert main(argv) == 0 and "1 of 1 trajectories already" in capsys.readouterr().out
    shutil.copy(REPO / "services/model/weights/dynamics_random2k.pt", weights)   # retrained in place
    refused(capsys, r"demo.npz was collected with other settings: --weights \(its sha256\) [0-9a-f]{12} in the "
                    r"file, [0-9a-f]{12} now", argv)
    out.unlink()
    made({k: v for k, v in settings.items() if k != "weights_sha256"})   # collected before the sha256
    assert main(argv) == 0 and "1 of 1 trajectories already" in capsys.readouterr().out
    refused(capsys, r"collect demo: error: --weights: model weights 'nosuch\.pt': no such file",
            argv[:argv.index("--weights") + 1] + ["nosuch.pt"] + argv[argv.index("--weights") + 2:])


def test_targets_reachable_refuses_a_damaged_out_in_one_line(tmp_path, capsys):
    """Named as `targets reachable`'s --out; it was `sculptbot targets: error: ...`, from the loader's ValueError."""
    out = tmp_path / "r.npz"
    out.write_bytes(b"PK\x03\x04 cut short")
    refused(capsys, rf"^sculptbot targets reachable: error: --out {re.escape(str(out))}: not a reachable-targets "
                    r"file \(not an .npz archive\)$", ["targets", "reachable", "--shapes", "line", "--out", str(out)])


def test_a_refused_training_resume_names_the_flags_to_give():
    from services.model.checkpoints import refuse_changed
    with pytest.raises(SystemExit, match=r"was trained with lr 0.001 \(now 0.01\), split_seed 0 \(now 4\); give "
                                         r"the same flags \(--lr 0.001 --split-seed 0\) to resume it"):
        refuse_changed("ckpt-last.pth", {"lr": 0.001, "split_seed": 0, "seed": 1},
                       {"lr": 0.01, "split_seed": 4, "seed": 1}, ("lr", "split_seed", "seed"))
