"""`sculptbot replay` / `record` as a `ros2 bag` user drives them: damaged size fields, a file cut short before
its first message, a file named after --topics, ROS-style topics with a leading "/"."""
from __future__ import annotations

import struct

import pytest

from sculptbot.apps.cli import build_parser, main
from sculptbot.interfaces import Tick
from sculptbot.runtime.messages import Header, encode
from sculptbot.runtime.recordings import RecordingReader, RecordingWriter
from sculptbot.runtime.replay import contents
from tests.conftest import refused

T0 = 1_700_000_000_000_000_000
NOWHERE = ["--connect", "tcp/127.0.0.1:1"]   # a refusal must come before connecting: nothing listens there


def _ticks(path, n=5):
    w = RecordingWriter(str(path))
    for i in range(n):
        t = T0 + i * 10_000_000
        w.write("demo/t", encode(Tick(count=i, value=float(i)).with_header(Header("rec", i + 1, t))), t)
    w.close()
    return path


def _first_chunk(data: bytes) -> dict:
    """Byte offsets in the first chunk record: its start, the last (most significant) byte of its uncompressed
    size and of its records' length, and where its compressed records begin (MCAP spec, Chunk)."""
    pos = 8   # after the magic
    while True:
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if opcode == 0x06:
            size_at = pos + 9 + 16   # opcode, length; message start and end times
            name_len = struct.unpack_from("<I", data, size_at + 8 + 4)[0]   # after the size and the CRC
            records_at = size_at + 8 + 4 + 4 + name_len
            return {"chunk": pos, "size_top": size_at + 7, "records_len_top": records_at + 7,
                    "records": records_at + 8}
        pos += 9 + length


def _flipped(src, dst, at: int, mask: int):
    data = bytearray(src.read_bytes())
    data[at] ^= mask
    dst.write_bytes(bytes(data))
    return dst


@pytest.mark.parametrize("field", ["size_top", "records_len_top"])
def test_a_damaged_size_field_is_reported_as_damage(tmp_path, capsys, field):
    """A flipped top bit in a chunk's uncompressed size or its records' length (no CRC covers either) ended
    `replay` and `recordings info|cat` with "failed: Python int too large to convert to C ssize_t"."""
    good = _ticks(tmp_path / "good.mcap")
    bad = _flipped(good, tmp_path / "bad.mcap", _first_chunk(good.read_bytes())[field], 0xFF)
    held = contents(str(bad))
    assert held.damaged and "corrupt at byte" in held.damaged[0], held
    for action in ("info", "cat"):
        capsys.readouterr()
        assert main(["recordings", action, str(bad)]) == 1
        said = capsys.readouterr()
        said = said.out + said.err
        assert "DAMAGED" in said and "failed" not in said and "Error" not in said, said


def test_no_flipped_bit_in_a_chunks_head_escapes_the_reader(tmp_path):
    """Every byte of the first chunk's head and the start of its zstd frame (whose header holds the frame's
    content size, which a flip made a MemoryError), flipped: the reader either reads every message or says
    what it could not read; it never raises."""
    good = _ticks(tmp_path / "good.mcap")
    data = good.read_bytes()
    at = _first_chunk(data)
    for i in range(at["chunk"], at["records"] + 16):
        for mask in (0xFF, 0x80):
            bad = _flipped(good, tmp_path / "bad.mcap", i, mask)
            reader = RecordingReader(str(bad))
            read = sum(1 for _ in reader.messages())
            assert read == 5 or reader.corrupt or not reader.finished, (i, mask, read)
            contents(str(bad))


def test_a_file_cut_short_before_its_first_message_says_so(tmp_path, capsys):
    """It said only "holds no SculptBot bus messages ... (it holds none, over 0.000 s)"."""
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(_ticks(tmp_path / "good.mcap").read_bytes()[:10])
    refused(capsys, r"^sculptbot replay: error: .*cut.mcap holds no SculptBot bus messages, nothing to replay "
                    r"\(it holds none, over 0.000 s\); it ends early: cut short at byte 8 of 10",
            ["replay", str(cut), *NOWHERE])


def test_a_recording_after_topics_is_taken_as_the_file(tmp_path, capsys):
    """`replay --topics demo/t run.mcap` said "no recording given": --topics had taken the file (a valid key
    expression) as a topic. Now the file is the file; and a leading "/" (ROS's /demo/t) is dropped."""
    path = str(_ticks(tmp_path / "run.mcap"))
    refused(capsys, r"--topics nothing/\*\* matches none of the recording's topics \(it holds demo/t",
            ["replay", "--topics", "nothing/**", path, *NOWHERE])
    refused(capsys, r"--topics nothing matches none of the recording's topics",
            ["replay", "--topics", "/nothing", path, *NOWHERE])
    refused(capsys, r"^sculptbot replay: error: --topics took .*run.mcap as its value: give the recording first",
            ["replay", "--topics", path, *NOWHERE])
    line = refused(capsys, r"^sculptbot replay: error: no recording given: sculptbot replay FILE", ["replay"])
    assert "ValueError" not in line and "traceback" not in line, line


def test_record_and_replay_take_ros_style_topics(router, tmp_path, capsys):
    """A leading "/" (as ROS writes topics) was refused: "'/demo/t' is not a key expression". `record` drops it;
    `replay` plays what it selects; two are still refused, naming what was given."""
    args = build_parser("record").parse_args(["record", "-o", "x.mcap", "--topics", "/demo/**", "camera/*/frame"])
    assert args.topics == ["demo/**", "camera/*/frame"]
    with pytest.raises(SystemExit):
        build_parser("record").parse_args(["record", "-o", "x.mcap", "--topics", "//demo"])
    assert "'//demo'" in capsys.readouterr().err
    path = str(_ticks(tmp_path / "run.mcap"))
    capsys.readouterr()
    assert main(["replay", path, "--topics", "/demo/t", "--rate", "1000", "--delay", "0", *router.to_args()]) == 0
    assert "replayed 5 messages" in capsys.readouterr().err


def test_replay_of_a_damaged_size_field_says_so_and_exits_1(router, tmp_path, capsys):
    good = _ticks(tmp_path / "good.mcap")
    bad = _flipped(good, tmp_path / "bad.mcap", _first_chunk(good.read_bytes())["size_top"], 0xFF)
    capsys.readouterr()
    assert main(["replay", str(bad), "--rate", "1000", "--delay", "0", *router.to_args()]) == 1
    err = capsys.readouterr().err
    assert "DAMAGED: corrupt at byte" in err and "failed" not in err, err


def _two_topics(path):
    """demo/t every 0.1 s from 0 to 2 s; late/t once, at 1.5 s."""
    w = RecordingWriter(str(path))
    for i in range(21):
        t = T0 + i * 100_000_000
        w.write("demo/t", encode(Tick(count=i, value=0.0).with_header(Header("rec", i + 1, t))), t)
        if i == 15:
            w.write("late/t", encode(Tick(count=0, value=0.0).with_header(Header("rec2", 1, t))), t)
    w.close()
    return str(path)


@pytest.mark.parametrize("flags, match", [
    (["--playback-duration", "0"], r"argument --playback-duration: must be more than 0 seconds"),
    (["--playback-duration", "-1"], r"argument --playback-duration: must be more than 0 seconds"),
    (["--playback-duration", "nan"], r"argument --playback-duration: must be more than 0 seconds"),
    (["--topics", "late/t", "--playback-duration", "1"],
     r"--playback-duration 1 s from 0 s into the recording holds none of the messages selected \(it holds demo/t, "
     r"late/t, over 2.000 s\)$"),
    (["--topics", "late/t", "--start-offset", "1.6", "--playback-duration", "1"], r"--start-offset 1.6 s is past"),
    (["--check", "doubler", "--playback-duration", "1"], r"--playback-duration applies only to playback"),
])
def test_playback_duration_flags_that_select_nothing_are_usage_errors(tmp_path, capsys, flags, match):
    path = _two_topics(tmp_path / "two.mcap")
    capsys.readouterr()
    try:
        rc = main(["replay", path, *flags, *NOWHERE])
    except SystemExit as exc:   # argparse's own refusal (the flag's type)
        rc = exc.code
    said = [line for line in capsys.readouterr().err.splitlines() if line.startswith("sculptbot")]
    assert rc == 2 and len(said) == 1 and said[0].startswith("sculptbot replay: error: "), said
    import re
    assert re.search(match, said[0]), said


def test_playback_duration_plays_that_window_of_the_recording(router, tmp_path):
    """ros2 bag play's --playback-duration: seconds of recording time from the start offset, on each pass."""
    import threading
    from sculptbot.runtime.bus import Bus
    from sculptbot.runtime.replay import PlayOptions, play
    path = _two_topics(tmp_path / "two.mcap")
    counts, two_passes, stop = [], threading.Event(), threading.Event()

    def heard(msg):
        counts.append(msg.count)
        if len(counts) > 6:   # a second pass has begun
            two_passes.set()
    with Bus(router) as bus, Bus(router) as listener:
        first = play(bus, path, PlayOptions(rate=1000, duration_s=0.5))
        later = play(bus, path, PlayOptions(rate=1000, start_offset_s=1.0, duration_s=0.5))
        listener.subscribe("demo/t", heard, Tick)
        looping = threading.Thread(target=play, args=(bus, path, PlayOptions(rate=1000, duration_s=0.5, loop=True),
                                                      stop))
        looping.start()
        try:
            assert two_passes.wait(30), counts
        finally:
            stop.set()
            looping.join(30)
    assert first.sent == 6 and not first.notes(), first   # 0.0 .. 0.5 s; no "ends early" for what was not read
    assert later.sent == 7 and later.skipped == {"before --start-offset": 10}, later   # 1.0 .. 1.5 s, late/t too
    assert set(counts) <= set(range(6)), counts   # every pass stopped at 0.5 s
