"""`record`, `recordings` and `replay` as a new user drives them after a sculpt: a hard link to a file being
recorded, a file-size limit at the first bytes and midway, a file this user cannot read, a copy that lost
the last bytes of its closing magic, a recording holding message versions this SculptBot lacks, slow topics
in `info`, a --topics pattern that matches nothing, a recover that finds nothing."""
from __future__ import annotations

import os
import resource
import subprocess
import time

import msgpack
import numpy as np
from mcap.writer import Writer

from sculptbot.apps.cli import main
from sculptbot.interfaces import Numbers, Tick
from sculptbot.runtime.bus import Bus
from sculptbot.runtime.messages import Header, encode
from sculptbot.runtime.recordings import START_METADATA, RecordingReader, RecordingWriter
from sculptbot.runtime.replay import PlayOptions, contents, play, unmatched_patterns
from tests.conftest import ROOT, refused, sculptbot_cmd, start
from tests.test_replay import _Wire

T0 = 1_700_000_000_000_000_000


def _ticks(path, n=5, period_ns=100_000_000, version=None):
    """A recording of n Ticks on demo/t; with `version`, as another SculptBot would write them (that version
    in the envelope and the channel's metadata)."""
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="sculptbot")
        sid = w.register_schema("sculptbot.Tick", "jsonschema", b'{"type": "object"}')
        cid = w.register_channel("demo/t", "msgpack", sid, {"schema_version": str(version or 1)})
        w.add_metadata(START_METADATA, {"robot": "tour", "topics": "**"})
        for i in range(n):
            t = T0 + i * period_ns
            payload = encode(Tick(count=i, value=float(i)).with_header(Header("rec", i + 1, t)))
            if version is not None:
                envelope = msgpack.unpackb(payload)
                envelope["version"] = version
                payload = msgpack.packb(envelope)
            w.add_message(cid, t, payload, t, i + 1)
        w.finish()
    return path


def _wait_for_bytes(path, proc, timeout=60.0) -> None:
    deadline = time.monotonic() + timeout
    while not (os.path.exists(path) and os.path.getsize(path) > 0):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the recorder did not start"
        time.sleep(0.05)


def test_a_hard_link_to_a_file_being_recorded_is_refused(router, tmp_path, capsys):
    """The lock beside a recording is by name: `record -o LINK --overwrite` through a hard link truncated the
    file another recorder wrote; the first then said "recorded 9 messages" of a file holding 2 and junk."""
    path, link = tmp_path / "run.mcap", tmp_path / "link.mcap"
    first = start(router, "record", "-o", str(path), "--duration", "60", stdout=subprocess.PIPE,
                  stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        _wait_for_bytes(path, first)
        os.link(path, link)
        refused(capsys, r"record: .*link\.mcap is being written by another recorder under another name",
                ["record", "-o", str(link), "--overwrite", "--duration", "1", *router.to_args()])
    finally:
        first.terminate()
        out, err = first.communicate(timeout=30)
    assert first.returncode == 0, err
    assert "MB received, " in out and "MB on disk" in out, out   # the payloads' size is not the file's
    reader = RecordingReader(str(path))
    list(reader.messages())
    assert reader.finished and not reader.corrupt and reader.after_footer is None


def _limited(size: int):
    return lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (size, size))


def test_a_file_size_limit_at_the_first_bytes_names_the_file_and_leaves_no_empty_file(router, tmp_path):
    """`ulimit -f 0`: "failed: [Errno 27] File too large (OSError; ...)" named no file, and a 0-byte file was
    left that `recordings info` then called "not an MCAP recording". (--no-shm: zenoh's shared memory is a
    file too, and the limit fails the session before the recorder writes.)"""
    path = tmp_path / "none.mcap"
    r = subprocess.run(sculptbot_cmd("record", "--no-shm", "-o", str(path), "--duration", "5", *router.to_args()),
                       cwd=ROOT, capture_output=True, text=True, timeout=120, preexec_fn=_limited(0))
    assert r.returncode == 1, r.stderr
    assert f"sculptbot record: failed: cannot write {path} (File too large)" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and not path.exists()


def test_a_disk_that_fills_midway_fails_saying_so_and_keeps_what_was_flushed(router, tmp_path):
    """A file-size limit reached mid-recording: `failed:` naming the file and how far it got, and a recover
    command that runs as written (it lacked its -o); every message of a chunk flushed before is recovered."""
    path, fixed = tmp_path / "full.mcap", tmp_path / "fixed.mcap"
    proc = subprocess.Popen(sculptbot_cmd("record", "--no-shm", "-o", str(path), "--flush-interval", "0.1",
                                          "--compression", "none", *router.to_args()),
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_limited(256 << 10))
    bus = Bus(router)
    try:
        _wait_for_bytes(path, proc)
        pub = bus.publisher("demo/data", Numbers)
        deadline = time.monotonic() + 60
        while proc.poll() is None and time.monotonic() < deadline:   # 16 kB a message, until the limit
            pub.put(Numbers(values=np.arange(2000.0)))
            time.sleep(0.02)
        out, err = proc.communicate(timeout=30)
    finally:
        bus.close()
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 1, err
    said = [line for line in err.splitlines() if line.startswith("sculptbot record: failed:")]
    assert len(said) == 1 and f"writing {path}: OSError: [Errno 27] File too large, after " in said[0], err
    assert f"`sculptbot recordings recover {path} -o FIXED.mcap`" in said[0], err
    assert "Traceback" not in err and "recorded" not in out
    assert main(["recordings", "recover", str(path), "-o", str(fixed)]) == 0
    kept = [r for r in RecordingReader(str(fixed)).messages() if r.topic == "demo/data"]
    written = int(said[0].split(", after ")[1].split(" ")[0])
    assert 0 < len(kept) <= written, (len(kept), written)


def test_a_recording_this_user_cannot_read_is_refused_as_bad_input(tmp_path, capsys, monkeypatch):
    """Was "failed: [Errno 13] Permission denied: 'x.mcap' (PermissionError; --log-level DEBUG shows the
    traceback)", exit 1, as if the tool had failed."""
    path = _ticks(tmp_path / "x.mcap")
    path.chmod(0)
    if os.access(path, os.R_OK):   # root reads it anyway: the check asks os.access, so have it answer as a user
        real = os.access
        monkeypatch.setattr(os, "access", lambda p, mode, *a, **k: False if str(p) == str(path) and mode == os.R_OK
                            else real(p, mode, *a, **k))
    out = tmp_path / "out.mcap"
    for argv in (["recordings", "info", str(path)], ["recordings", "cat", str(path)],
                 ["recordings", "recover", str(path), "-o", str(out)],
                 ["recordings", "export", "--foxglove", str(path), "-o", str(out)],
                 ["replay", str(path), "--connect", "tcp/127.0.0.1:1"], ["replay", str(path), "--check", "fusion"]):
        refused(capsys, r"x\.mcap: cannot be read \(permission denied\)", argv)
    assert not out.exists()


def test_an_mcap_of_another_major_version_is_named_so(tmp_path, capsys):
    """"MCAP1" was "not an MCAP recording (it does not begin with the MCAP magic bytes)"."""
    path = tmp_path / "v1.mcap"
    path.write_bytes(_ticks(tmp_path / "t.mcap").read_bytes().replace(b"\x89MCAP0", b"\x89MCAP1", 1))
    refused(capsys, r"v1\.mcap is an MCAP file of major version 1, which this reader \(of version 0\) cannot read",
            ["recordings", "info", str(path)])


def test_a_closing_magic_cut_short_is_no_appended_recording(tmp_path, capsys):
    """A copy that lost its last byte was "finished" with "7 bytes after the footer (another recording
    appended?)": they were the closing magic's first seven. Cut into the footer, it is unfinished."""
    data = _ticks(tmp_path / "whole.mcap").read_bytes()
    for lost in (1, 8):
        cut = tmp_path / f"cut{lost}.mcap"
        cut.write_bytes(data[:-lost])
        capsys.readouterr()
        assert main(["recordings", "info", str(cut)]) == 0
        shown = capsys.readouterr().out
        assert "(finished)" in shown and "messages:  5 " in shown, shown
        assert f"closing magic is cut short ({8 - lost} of 8 bytes)" in shown and "after the footer" not in shown
    cut = tmp_path / "footer.mcap"
    cut.write_bytes(data[:-9])
    capsys.readouterr()
    assert main(["recordings", "info", str(cut)]) == 0
    assert "NOT finished" in capsys.readouterr().out


def test_messages_of_a_version_this_sculptbot_lacks_are_named(tmp_path, capsys):
    """A recording made by a newer SculptBot: `info` said nothing, and `replay` called its messages "payloads
    that are no SculptBot message"."""
    path = _ticks(tmp_path / "newer.mcap", version=9)
    capsys.readouterr()
    assert main(["recordings", "info", str(path)]) == 0
    shown = capsys.readouterr().out
    assert "5 messages of types this SculptBot does not know (sculptbot.Tick v9" in shown, shown
    assert "+5 of unknown type" in shown, shown
    result = play(_Wire(), str(path), PlayOptions(rate=1000))
    assert result.sent == 5 and result.unknown == {"sculptbot.Tick v9": 5} and not result.undecodable, result
    note = " ".join(result.notes())
    assert "sculptbot.Tick v9 (5): recorded by another version of it?" in note and "no SculptBot" not in note


def test_info_gives_slow_rates_in_figures_and_keeps_its_columns(tmp_path, capsys):
    """A topic every 40 s read "0.0" Hz, and a viewable channel's long schema name pushed its row's counts out
    of their column; the count now says how many are viewable copies."""
    path = tmp_path / "slow.mcap"
    w = RecordingWriter(str(path))
    for i in range(3):
        t = T0 + i * 40_000_000_000
        w.write("demo/t", encode(Tick(count=i, value=0.0).with_header(Header("rec", i + 1, t))), t)
        w.write_foreign("/view/a/very/long/topic/name", ("sculptbot.viewer.a.very.long.schema.name", "jsonschema",
                                                         b"{}"), "json", b"{}", t)
    w.write_foreign("/chatter", ("std_msgs/msg/String", "ros2msg", b"string data"), "cdr", b"\0\1\0\0", T0)
    w.close()
    capsys.readouterr()
    assert main(["recordings", "info", str(path)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "messages:  7 in 80.000 s (3 bus messages, 3 viewable copies, 1 of other encodings)" in lines, lines
    table = [line for line in lines if line.startswith(("topic ", "demo/t ", "/view/"))]
    assert len(table) == 3 and len({len(line) for line in table}) == 1, table   # right-aligned to one edge
    assert table[1].split()[-1] == "0.025" and table[2].split()[-1] == "0.025", table
    capsys.readouterr()
    assert main(["recordings", "cat", str(path), "--topics", "/chatter"]) == 0
    assert "(std_msgs/msg/String, cdr, 4 bytes: not a SculptBot bus message)" in capsys.readouterr().out


def test_replay_names_a_topic_pattern_that_matches_nothing(tmp_path):
    """`--topics demo/** _trace/fusion/calibration` of a recording without fusion's traces played demo/t and
    said nothing of the camera poses the viewer then lacked."""
    held = contents(str(_ticks(tmp_path / "t.mcap")))
    options = PlayOptions(topics=["demo/**", "_trace/fusion/calibration"], include_runtime=True)
    assert unmatched_patterns(held, options) == ["_trace/fusion/calibration"]
    assert unmatched_patterns(held, PlayOptions()) == []
    path = tmp_path / "viewable.mcap"   # a refusal named each of the 21 viewable copies' topics: 1300 characters
    w = RecordingWriter(str(path))
    w.write("demo/t", encode(Tick(count=0, value=0.0).with_header(Header("rec", 1, T0))), T0)
    for cam in range(4):
        w.write_foreign(f"/view/camera/cam{cam}/color", ("foxglove.RawImage", "protobuf", b""), "protobuf", b"", T0)
    w.write_foreign("/chatter", ("std_msgs/msg/String", "ros2msg", b"string data"), "cdr", b"", T0)
    w.close()
    assert contents(str(path)).topics() == ("demo/t, /chatter (cdr), 4 topics of viewable copies (/view/...: not bus "
                                            "messages)")


def test_recovering_a_file_that_holds_nothing_says_so(tmp_path, capsys):
    """A file cut before its first message "recovered 0 messages (input stopped at cut short at ...)", and
    nothing else: the empty copy could be taken for the run."""
    src = tmp_path / "cut.mcap"
    src.write_bytes(_ticks(tmp_path / "whole.mcap").read_bytes()[:60])
    capsys.readouterr()
    assert main(["recordings", "recover", str(src), "-o", str(tmp_path / "fixed.mcap")]) == 0
    said = capsys.readouterr()
    assert "recovered 0 messages" in said.out and "(input ends early: cut short at byte" in said.out, said
    assert "holds no message that could be recovered" in said.err, said


def test_a_recorder_refused_before_it_writes_removes_the_file_it_made(tmp_path):
    """The recorder makes its file before it connects: a session that could not open left a 0-byte file."""
    path = tmp_path / "never.mcap"
    r = subprocess.run(sculptbot_cmd("record", "-o", str(path), "--duration", "1", "--mode", "client",
                                     "--connect", "tcp/127.0.0.1:1"),
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "sculptbot record: failed:" in r.stderr, r.stderr
    assert not path.exists()
