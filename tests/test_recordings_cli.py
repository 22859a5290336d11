"""`sculptbot recordings export|recover|info|cat`: nothing is lost (the input, an existing output, an interrupted
copy) and nothing is dropped unsaid (conversion failures, a missing SDK, a second recording after the footer)."""
from __future__ import annotations

import os
import sys

import numpy as np
import pytest

from sculptbot.apps.cli import main
from sculptbot.interfaces import ArmState, Tick
from sculptbot.runtime.messages import Header, encode
from sculptbot.runtime.recordings import RecordingReader, RecordingWriter
from tests.conftest import refused

T0 = 1_700_000_000_000_000_000


def write_ticks(path, count=5, topic="demo/t") -> bytes:
    """A small finished recording of Ticks; returns its bytes."""
    w = RecordingWriter(str(path))
    for i in range(count):
        t = T0 + i * 100_000_000
        w.write(topic, encode(Tick(count=i, value=float(i)).with_header(Header("rec", i + 1, t))), t)
    w.close()
    return path.read_bytes()


def ran(capsys, argv) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = main(argv)
    out = capsys.readouterr()
    return rc, out.out, out.err


# ------------------------------------------------------------------------------- export and recover: outputs

@pytest.mark.parametrize("action", ["export", "recover"])
@pytest.mark.parametrize("link", ["same path", "symbolic link", "hard link", "part is a link"])
def test_the_output_is_never_the_input(tmp_path, capsys, action, link):
    """Before: `export keep.mcap -o keep.mcap` left 295 bytes and said "exported 0"; `recover good -o hard`
    (a hard link) emptied good.mcap and blamed the input."""
    src = tmp_path / "keep.mcap"
    kept = write_ticks(src)
    out = tmp_path / "out.mcap"
    if link == "same path":
        out = src
    elif link == "symbolic link":
        out.symlink_to(src)
    elif link == "hard link":
        os.link(src, out)
    else:
        os.link(src, str(out) + ".part")
    extra = ["--foxglove"] if action == "export" else []
    for overwrite in ([], ["--overwrite"]):
        refused(capsys, rf"^sculptbot recordings {action}: .* is the input .*keep\.mcap: give a new -o$",
                ["recordings", action, str(src), *extra, "-o", str(out), *overwrite])
    assert src.read_bytes() == kept


@pytest.mark.parametrize("action", ["export", "recover"])
@pytest.mark.parametrize("existing", ["", ".part"])
def test_an_existing_output_is_replaced_only_with_overwrite(tmp_path, capsys, action, existing):
    src, out = tmp_path / "in.mcap", tmp_path / "out.mcap"
    if action == "export":
        _write_arm_states(src, 3)   # ticks have nothing to view (export writes no file then)
    else:
        write_ticks(src)
    theirs = tmp_path / f"out.mcap{existing}"
    theirs.write_bytes(b"someone's file")
    extra = ["--foxglove"] if action == "export" else []
    argv = ["recordings", action, str(src), *extra, "-o", str(out)]
    refused(capsys, rf"recordings {action}: .*out\.mcap{existing} exists \(14 bytes\): give a new -o, or --overwrite",
            argv)
    assert theirs.read_bytes() == b"someone's file"
    rc, _, err = ran(capsys, [*argv, "--overwrite"])
    assert rc == 0, err
    written = RecordingReader(str(out))
    list(written.messages())
    assert written.finished and not os.path.exists(str(out) + ".part")


@pytest.mark.parametrize("action", ["export", "recover"])
def test_a_bad_input_leaves_the_output_as_it_was(tmp_path, capsys, action):
    """Before: `recover text.mcap -o keep2.mcap` said error but had already truncated keep2.mcap."""
    bad, out = tmp_path / "text.mcap", tmp_path / "keep2.mcap"
    bad.write_text("hello world\n")
    kept = write_ticks(out)
    extra = ["--foxglove"] if action == "export" else []
    refused(capsys, "not an MCAP recording", ["recordings", action, str(bad), *extra, "-o", str(out), "--overwrite"])
    assert out.read_bytes() == kept and not os.path.exists(str(out) + ".part")


# ------------------------------------------------------------------------------- recover: interrupted, marked

@pytest.mark.parametrize("existing", [False, True])
def test_an_interrupted_recover_leaves_no_file_that_looks_finished(tmp_path, capsys, monkeypatch, existing):
    """Before: Ctrl-C during recover wrote a footer on the partial copy, and `info` called it "(finished)"."""
    src, out = tmp_path / "in.mcap", tmp_path / "out.mcap"
    write_ticks(src, count=10)
    kept = write_ticks(out, count=2) if existing else None
    copy = RecordingWriter.write_raw
    copied = []

    def interrupted(self, *args, **kwargs):
        if len(copied) == 3:
            raise KeyboardInterrupt
        copied.append(1)
        return copy(self, *args, **kwargs)

    monkeypatch.setattr(RecordingWriter, "write_raw", interrupted)
    overwrite = ["--overwrite"] if existing else []
    rc, _, err = ran(capsys, ["recordings", "recover", str(src), "-o", str(out), *overwrite])
    assert rc == 130 and "interrupted" in err
    assert (out.read_bytes() == kept) if existing else not out.exists()
    assert not os.path.exists(str(out) + ".part")


def test_info_says_a_file_was_recovered_and_from_what(tmp_path, capsys):
    src, out = tmp_path / "in.mcap", tmp_path / "fixed.mcap"
    whole = write_ticks(src, count=20)
    src.write_bytes(whole[:len(whole) // 2])  # a recorder killed mid-write
    assert ran(capsys, ["recordings", "recover", str(src), "-o", str(out)])[0] == 0
    rc, info, _ = ran(capsys, ["recordings", "info", str(out)])
    assert rc == 0
    recovered = [line for line in info.splitlines() if line.startswith("recovered:")]
    assert len(recovered) == 1 and str(src) in recovered[0] and "cut short" in recovered[0], info


# ------------------------------------------------------------------------------- export: conversion failures

def test_record_viewable_without_the_foxglove_sdk_is_refused_before_anything_is_written(tmp_path, capsys,
                                                                                          monkeypatch):
    from tests.conftest import refused
    out = tmp_path / "run.mcap"
    monkeypatch.setitem(sys.modules, "foxglove", None)  # `import foxglove` raises ImportError
    refused(capsys, r"^sculptbot record: error: --viewable: .*pip install foxglove-sdk",
            ["record", "-o", str(out), "--viewable", "--connect", "tcp/127.0.0.1:1"])
    assert not out.exists()


def test_export_without_the_foxglove_sdk_names_the_package(tmp_path, capsys, monkeypatch):
    """Before: "exported 0 viewable messages", exit 0: every conversion failed on the import, uncounted."""
    src, out = tmp_path / "in.mcap", tmp_path / "view.mcap"
    write_ticks(src)
    monkeypatch.setitem(sys.modules, "foxglove", None)  # `import foxglove` raises ImportError
    refused(capsys, r"^sculptbot recordings export: error: --foxglove: .*pip install foxglove-sdk",
            ["recordings", "export", str(src), "--foxglove", "-o", str(out)])
    assert not out.exists() and not os.path.exists(str(out) + ".part")


def test_export_says_how_many_messages_could_not_be_converted_and_why(tmp_path, capsys):
    """An arm state with a zero quaternion has no rotation: it was dropped and never mentioned."""
    src, out = tmp_path / "arm.mcap", tmp_path / "view.mcap"
    w = RecordingWriter(str(src))
    for i, quat in enumerate([[0, 0, 0, 1.0], [0, 0, 0, 0.0], [0, 0, 0, 0.0]]):
        t = T0 + i * 100_000_000
        state = ArmState(position=np.zeros(3), quaternion_xyzw=np.array(quat)).with_header(Header("arm", i + 1, t))
        w.write("arm/state", encode(state), t)
    w.close()
    rc, said, err = ran(capsys, ["recordings", "export", str(src), "--foxglove", "-o", str(out)])
    assert rc == 0 and "/view/tf 1" in said, said + err
    assert "2 messages could not be converted whole (first: ArmState on arm/state: an arm state with no " \
        "fingertip pose" in err, err


# ------------------------------------------------------------------------------- a recording appended

def test_data_after_the_footer_is_reported(tmp_path, capsys):
    """`cat a.mcap b.mcap > c.mcap`: every reader stops at a's footer; before, without a word about b."""
    a, b, both = tmp_path / "a.mcap", tmp_path / "b.mcap", tmp_path / "both.mcap"
    first, second = write_ticks(a, 3), write_ticks(b, 7, topic="demo/other")
    both.write_bytes(first + second)
    warning = f"{len(second)} bytes after the footer at byte {len(first)} (another recording appended?)"
    rc, info, _ = ran(capsys, ["recordings", "info", str(both)])
    assert rc == 0 and warning in info, info
    rc, _, err = ran(capsys, ["recordings", "cat", str(both)])
    assert rc == 0 and warning in err, err
    rc, _, err = ran(capsys, ["recordings", "recover", str(both), "-o", str(tmp_path / "fixed.mcap")])
    assert rc == 0 and warning in err and "not copied" in err, err
    _, info, _ = ran(capsys, ["recordings", "info", str(a)])
    assert "after the footer" not in info


# ------------------------------------------------------------------------------- cat --topics and "/"

def test_cat_selects_topics_that_begin_with_a_slash(tmp_path, capsys):
    """The viewable copies live on /view/...: before, "**" matched none of them and "/view/**" was refused."""
    path = tmp_path / "mixed.mcap"
    w = RecordingWriter(str(path))
    w.write("demo/t", encode(Tick(count=0, value=0.0).with_header(Header("rec", 1, T0))), T0)
    w.write_foreign("/view/arm/gripper", ("sculptbot.viewer.view.arm.gripper", "jsonschema", b"{}"), "json",
                    b'{"width": 0.0}', T0 + 1)
    w.close()

    def topics(*patterns) -> list[str]:
        rc, said, err = ran(capsys, ["recordings", "cat", str(path), "--topics", *patterns])
        assert rc == 0, err
        return [line.split()[1] for line in said.splitlines()]

    assert topics("/view/**") == ["/view/arm/gripper"]
    assert topics("view/arm/*") == ["/view/arm/gripper"]
    assert topics("**") == ["demo/t", "/view/arm/gripper"]
    assert topics("demo/**") == ["demo/t"]
    capsys.readouterr()
    with pytest.raises(SystemExit) as usage:  # argparse's own refusal
        main(["recordings", "cat", str(path), "--topics", "/view//x"])
    assert usage.value.code == 2 and "'/view//x'" in capsys.readouterr().err


def test_info_tells_repeated_sequence_numbers_from_gaps_and_disorder(tmp_path, capsys):
    """Before: a publisher repeating its numbers read "0 missing of 5 (seq ); 4 out of order"."""
    path = tmp_path / "repeats.mcap"
    w = RecordingWriter(str(path))
    for i, seq in enumerate([1, 1, 1, 3, 2]):   # twice the same, a gap (2), then 2 late
        t = T0 + i * 100_000_000
        w.write("demo/t", encode(Tick(count=i, value=0.0).with_header(Header("rec", seq, t))), t)
    w.close()
    rc, out, _ = ran(capsys, ["recordings", "info", str(path)])
    assert rc == 0 and "demo/t from rec: 1 missing of 6 (seq 2); 2 repeated; 1 out of order" in out, out


def _write_arm_states(path, count: int) -> bytes:
    w = RecordingWriter(str(path))
    for i in range(count):
        t = T0 + i * 100_000_000
        state = ArmState(position=np.zeros(3), quaternion_xyzw=np.array([0, 0, 0, 1.0])).with_header(Header("arm", i + 1, t))
        w.write("arm/state", encode(state), t)
    w.close()
    return path.read_bytes()


def test_exporting_a_recording_cut_short_says_it_ends_early(tmp_path, capsys):
    """As `recordings cat` does; export used to say nothing of the messages the file never got."""
    pytest.importorskip("foxglove")
    src = tmp_path / "cut.mcap"
    src.write_bytes(_write_arm_states(tmp_path / "whole.mcap", count=20)[:-120])   # the footer and summary lost
    rc, out, err = ran(capsys, ["recordings", "export", str(src), "--foxglove", "-o", str(tmp_path / "v.mcap")])
    assert rc == 0 and f"note: {src} ends early (" in err, err
    rc, out, err = ran(capsys, ["recordings", "export", str(tmp_path / "whole.mcap"), "--foxglove", "-o",
                                str(tmp_path / "w.mcap")])
    assert rc == 0 and "ends early" not in err


def test_exporting_nothing_viewable_fails_and_leaves_no_empty_file(tmp_path, capsys):
    """Before: "exported 0 viewable messages", exit 0, and an empty file that Foxglove opens without a word."""
    pytest.importorskip("foxglove")
    src, out = tmp_path / "ticks.mcap", tmp_path / "v.mcap"
    write_ticks(src, topic="demo/t")
    rc, said, err = ran(capsys, ["recordings", "export", str(src), "--foxglove", "-o", str(out)])
    assert rc == 1 and "nothing in" in err and "are on demo/t, none of which is drawn" in err, err
    assert not out.exists() and not os.path.exists(str(out) + ".part")
    out.write_bytes(b"mine")
    rc, said, err = ran(capsys, ["recordings", "export", str(src), "--foxglove", "-o", str(out), "--overwrite"])
    assert rc == 1 and out.read_bytes() == b"mine" and "the file there is as it was" in err, err
    out.unlink()
    _write_arm_states(tmp_path / "arm.mcap", 3)
    assert ran(capsys, ["recordings", "export", str(tmp_path / "arm.mcap"), "--foxglove", "-o", str(out)])[0] == 0
    rc, said, err = ran(capsys, ["recordings", "export", str(out), "--foxglove", "-o", str(tmp_path / "again.mcap")])
    assert rc == 1 and "holds viewable copies already (/view/" in err, err


def test_cat_says_when_no_topic_matches_and_names_the_recorded_ones(tmp_path, capsys):
    """Before: a pattern that matched nothing printed nothing at all, as if the file were empty."""
    path = tmp_path / "ticks.mcap"
    write_ticks(path, topic="fusion/t")
    rc, said, err = ran(capsys, ["recordings", "cat", str(path), "--topics", "sculptbot/default/fusion/**"])
    assert rc == 0 and said == ""
    assert "no message" in err and "sculptbot/default/fusion/**" in err and "its topics: fusion/t" in err
    rc, said, err = ran(capsys, ["recordings", "cat", str(path), "--topics", "fusion/**"])
    assert rc == 0 and len(said.splitlines()) == 5 and "no message" not in err


def test_record_hints_at_a_topic_written_with_the_namespace():
    from sculptbot.apps.commands.record import namespace_hints
    hints = namespace_hints(["sculptbot/demo/fusion/**", "demo/camera/*/frame", "fusion/**", "sculptbot/**"],
                            "sculptbot/demo")
    assert len(hints) == 3
    assert "did you mean fusion/**?" in hints[0] and "did you mean camera/*/frame?" in hints[1]
    assert "records sculptbot/demo/sculptbot/**" in hints[2]
    assert "give --robot lab --topics fusion/**" in namespace_hints(["sculptbot/lab/fusion/**"], "sculptbot/demo")[0]
    assert "did you mean **?" in namespace_hints(["sculptbot/demo"], "sculptbot/demo")[0]
    for over_robots in ("sculptbot/**", "sculptbot/*/fusion/**"):
        (hint,) = namespace_hints([over_robots], "sculptbot/demo")
        assert "--robot NAME for each robot" in hint and "--robot *" not in hint
    # A robot named like a service: its name leading a pattern is a topic, not the namespace.
    assert namespace_hints(["camera/*/frame"], "sculptbot/camera") == []


def test_replay_check_takes_an_existing_path_after_the_services_as_the_file(tmp_path, capsys):
    """`replay --check fusion notes.txt` said "no recording given"; the file it was given is refused as such."""
    text = tmp_path / "notes.txt"
    text.write_text("not a recording\n")
    rc, _, err = ran(capsys, ["replay", "--check", "fusion", str(text)])
    assert rc != 0 and f"{text} is not an MCAP recording" in err and "no recording given" not in err


def test_a_runs_recording_names_the_messages_its_recorder_missed(tmp_path):
    """A router restart mid-sculpt lost 114 arm states from the recording, and the run called itself clean."""
    from sculptbot.apps.run_recording import RunRecording
    path = tmp_path / "run.mcap"
    w = RecordingWriter(str(path))
    for i, seq in enumerate([1, 2, 3, 7, 8]):   # 4, 5 and 6 never reached the recorder
        t = T0 + i * 100_000_000
        w.write("arm/state", encode(Tick(count=i, value=0.0).with_header(Header("arm", seq, t))), t)
        w.write("demo/t", encode(Tick(count=i, value=0.0).with_header(Header("other", i + 1, t))), t)
    w.close()
    run = RunRecording(cell=None, bus_args=[], path=str(path))
    assert run.missed() == {"arm/state": (3, 8)}
    assert RunRecording(cell=None, bus_args=[], path=str(tmp_path / "none.mcap")).missed() == {}


def test_an_empty_segment_a_recorder_left_on_a_full_disk_is_not_called_a_recording(tmp_path):
    from sculptbot.apps.run_recording import RunRecording
    first, empty = tmp_path / "run.mcap", tmp_path / "run-2.mcap"
    write_ticks(first)
    empty.write_bytes(b"")   # the new recorder could not write the file's header
    run = RunRecording(cell=None, bus_args=[], path=str(first))
    run.segments.append(str(empty))
    assert run.written == [str(first)]
    run.stop()
    assert first.exists() and not empty.exists()


# ------------------------------------------------------------------------------- outputs that are no file

def _special(tmp_path, kind: str):
    """A path holding `kind`: a FIFO, a symbolic link (dangling, or to a regular file), a socket."""
    import socket
    path = tmp_path / f"{kind.replace(' ', '_')}"
    if kind == "fifo":
        os.mkfifo(path)
    elif kind == "dangling link":
        path.symlink_to(tmp_path / "nowhere")
    elif kind == "link to a file":
        (tmp_path / "theirs").write_bytes(b"their file")
        path.symlink_to(tmp_path / "theirs")
    else:
        sock = socket.socket(socket.AF_UNIX)
        sock.bind(str(path))
        sock.close()
    return path


@pytest.mark.parametrize("action", ["export", "recover"])
@pytest.mark.parametrize("kind, said", [("fifo", "a FIFO"), ("dangling link", "a dangling symbolic link"),
                                        ("link to a file", "a symbolic link"), ("socket", "a socket")])
@pytest.mark.parametrize("at", ["", ".part"])
def test_an_output_that_is_no_regular_file_is_refused_even_with_overwrite(tmp_path, capsys, action, kind, said, at):
    """Before: `recover killed.mcap -o FIFO` said "recovered 814 messages into FIFO", and the FIFO had become a
    regular file (as root, `-o /dev/null` replaced /dev/null); a dangling link was replaced the same way."""
    src = tmp_path / "in.mcap"
    _write_arm_states(src, 3)
    out = tmp_path / "out.mcap"
    special = _special(tmp_path, kind)
    os.rename(special, str(out) + at)
    extra = ["--foxglove"] if action == "export" else []
    for overwrite in ([], ["--overwrite"]):
        refused(capsys, rf"recordings {action}: error: -o .*out\.mcap{at} is {said}.*, not a regular file",
                ["recordings", action, str(src), *extra, "-o", str(out), *overwrite])
    import stat
    assert not stat.S_ISREG(os.lstat(str(out) + at).st_mode), "it was replaced by a regular file"
    assert not (at == "" and os.path.exists(str(out) + ".part"))
    if kind == "link to a file":
        assert (tmp_path / "theirs").read_bytes() == b"their file"


def test_a_device_is_called_one():
    from sculptbot.apps.commands.record import output_problem
    from sculptbot.runtime.recordings import not_a_regular_file
    assert not_a_regular_file("/dev/null") == "a character device"
    assert "is a character device, not a regular file" in output_problem("/dev/null", overwrite=True)


@pytest.mark.parametrize("action", ["export", "recover"])
@pytest.mark.parametrize("output", ["", "sub/"])
def test_an_output_that_names_no_file_is_refused_before_anything_is_written(tmp_path, capsys, monkeypatch,
                                                                             action, output):
    """Before: `recover X -o ""` copied everything into ".part", then failed renaming it to ""."""
    src = tmp_path / "in.mcap"
    _write_arm_states(src, 3)
    monkeypatch.chdir(tmp_path)
    extra = ["--foxglove"] if action == "export" else []
    refused(capsys, rf"recordings {action}: error: -o '{output}' names no file",
            ["recordings", action, str(src), *extra, "-o", output])
    assert sorted(os.listdir(tmp_path)) == ["in.mcap"]


def test_info_of_a_fifo_says_it_is_no_regular_file(tmp_path, capsys):
    """Before: "no such recording", though the FIFO was there."""
    fifo = _special(tmp_path, "fifo")
    rc, _, err = ran(capsys, ["recordings", "info", str(fifo)])
    assert rc == 2 and "a FIFO (named pipe), not a regular file" in err and "no such" not in err, err


# ------------------------------------------------------------------------------- a full disk

@pytest.mark.parametrize("action", ["export", "recover"])
@pytest.mark.parametrize("room", ["none", "half", "all but one byte"])
def test_a_full_disk_leaves_no_part_and_the_earlier_output(tmp_path, capsys, monkeypatch, action, room):
    """Before: an export that filled the disk failed with Errno 28 and left OUTPUT.part: its cleanup closed
    the writer, which wrote the summary again, and raised again before removing the .part. "none": the file's
    first bytes fail; "half": the disk fills while messages are written; "all but one byte": only the close
    fails. Chunks of 1000 bytes and no buffer, so each write reaches the disk when it is made."""
    import errno
    import io

    from sculptbot.runtime import recordings
    if action == "export":
        pytest.importorskip("foxglove")
    src, out = tmp_path / "in.mcap", tmp_path / "out.mcap"
    _write_arm_states(src, 60)
    init = recordings.RecordingWriter.__init__
    monkeypatch.setattr(recordings.RecordingWriter, "__init__",
                        lambda self, path, **kwargs: init(self, path, **{**kwargs, "chunk_size": 1000}))
    extra = ["--foxglove"] if action == "export" else []
    rc, _, err = ran(capsys, ["recordings", action, str(src), *extra, "-o", str(tmp_path / "whole.mcap")])
    assert rc == 0, err
    whole = os.path.getsize(tmp_path / "whole.mcap")
    limit = {"none": 0, "half": whole // 2, "all but one byte": whole - 1}[room]

    class FullDisk(io.FileIO):
        def write(self, data):
            if self.tell() + len(data) > limit:
                raise OSError(errno.ENOSPC, "No space left on device")
            return super().write(data)

    def opened(path, mode="r", *args, **kwargs):
        return io.BufferedWriter(FullDisk(path, "w"), buffer_size=1) if "w" in mode else open(path, mode, *args,
                                                                                                 **kwargs)

    monkeypatch.setattr(recordings, "open", opened, raising=False)
    out.write_bytes(b"the earlier output")
    rc, _, err = ran(capsys, ["recordings", action, str(src), *extra, "-o", str(out), "--overwrite"])
    assert rc == 1 and "No space left on device" in err, err
    assert out.read_bytes() == b"the earlier output" and not os.path.exists(str(out) + ".part")


# ------------------------------------------------------------------------------- flags given twice

def test_cat_topics_given_twice_selects_both_lists(tmp_path, capsys):
    """Before: `--topics fusion/x --topics 'demo/**'` kept only the last list, dropping fusion/x silently."""
    path = tmp_path / "two.mcap"
    w = RecordingWriter(str(path))
    for i, topic in enumerate(["fusion/x", "demo/t", "arm/state"]):
        w.write(topic, encode(Tick(count=i, value=0.0).with_header(Header("rec", 1, T0 + i))), T0 + i)
    w.close()
    rc, said, err = ran(capsys, ["recordings", "cat", str(path), "--topics", "fusion/x", "--topics", "demo/**"])
    assert rc == 0 and [line.split()[1] for line in said.splitlines()] == ["fusion/x", "demo/t"], said + err


@pytest.mark.parametrize("argv, dest", [(["record", "-o", "r.mcap"], "topics"), (["replay", "r.mcap"], "topics"),
                                        (["replay", "r.mcap"], "check"), (["recordings", "cat", "r.mcap"], "topics")])
def test_every_list_option_given_twice_keeps_both_lists(argv, dest):
    from sculptbot.apps.cli import build_parser
    flag = f"--{dest}"
    args = build_parser(argv[0]).parse_args([*argv, flag, "fusion/a", "arm/b", flag, "model/**"])
    assert getattr(args, dest) == ["fusion/a", "arm/b", "model/**"]
