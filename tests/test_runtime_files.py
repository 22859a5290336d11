"""sculptbot/runtime/files.py: a file is replaced whole or not at all, and hashed in blocks."""
import hashlib
import os

import pytest

from sculptbot.runtime.files import atomic_write, file_sha256, remove_leftovers, temp_path


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "weights.pt"
    path.write_bytes(b"old")

    def half_then_fail(tmp):
        with open(tmp, "wb") as fh:
            fh.write(b"ne")
        raise KeyboardInterrupt   # Ctrl-C mid-write

    with pytest.raises(KeyboardInterrupt):
        atomic_write(path, half_then_fail)
    assert path.read_bytes() == b"old" and os.listdir(tmp_path) == ["weights.pt"]

    def whole(tmp):
        with open(tmp, "wb") as fh:
            fh.write(b"new")
    atomic_write(path, whole)
    assert path.read_bytes() == b"new" and os.listdir(tmp_path) == ["weights.pt"]


def test_the_temporary_is_hidden_beside_the_file_with_the_callers_suffix(tmp_path):
    seen = []

    def write(tmp):
        seen.append(os.path.basename(tmp))
        with open(tmp, "w") as fh:
            fh.write("x")
    atomic_write(tmp_path / "sub" / "data.npz", write, suffix=".part")   # the folder is made
    assert seen[0].startswith(".data.npz.") and seen[0].endswith(".part")
    assert (tmp_path / "sub" / "data.npz").read_text() == "x"


def test_sha256_of_a_file_larger_than_one_block(tmp_path):
    data = os.urandom((1 << 20) + 123)
    (tmp_path / "f").write_bytes(data)
    assert file_sha256(tmp_path / "f") == hashlib.sha256(data).hexdigest()


def test_a_write_that_fails_names_the_file_and_the_space_left(tmp_path):
    from sculptbot.runtime.files import FileWriteError

    def full(tmp):
        raise OSError(28, "No space left on device")
    with pytest.raises(FileWriteError, match=r"ckpt.pth: could not be written \(OSError: .*No space left.*\) — the "
                                             r"disk is full; [\d.]+ MB free there; the previous file, if any, is kept"):
        atomic_write(tmp_path / "ckpt.pth", full)
    assert os.listdir(tmp_path) == []


def test_a_killed_writes_temporaries_are_removed_and_nothing_else(tmp_path):
    ckpt = tmp_path / "ckpt-last.pth"
    killed = [temp_path(ckpt), temp_path(tmp_path / "corpus.npy"), temp_path(ckpt, ".part")]
    kept = [tmp_path / ".ckpt-last.pth.notours.tmp", tmp_path / "ckpt-last.pth", tmp_path / ".hidden.tmp"]
    for path in killed + kept:
        open(path, "w").close()
    remove_leftovers(ckpt)
    assert not os.path.exists(killed[0]) and all(os.path.exists(p) for p in killed[1:] + kept)
    remove_leftovers(tmp_path, every=True)
    assert not os.path.exists(killed[1]) and os.path.exists(killed[2]) and all(os.path.exists(p) for p in kept)
