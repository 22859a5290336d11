"""Recorder and recording tools: multi-process recording over loopback, kill -9 recovery, info/cat/recover."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from sculptbot.apps import cli
from sculptbot.runtime.bus import Bus
from sculptbot.runtime.message_descriptions import json_schema
from sculptbot.runtime.messages import Header, decode, encode
from sculptbot.runtime.recorder import Recorder
from sculptbot.runtime.recording_tools import format_info, summarize
from sculptbot.runtime.recordings import STATS_METADATA, RecordingReader, RecordingWriter, iter_messages
from sculptbot.interfaces import Numbers, QueryTrace, ServiceInfo, Tick
from tests.conftest import ROOT, sculptbot_cmd, start, stop

# Publishes n Ticks on demo/data (printing "seq stamp_ns" for each), then sends `queries` sum queries.
PUBLISHER = r"""
import sys, time
import numpy as np
from sculptbot.runtime.bus import Bus, BusConfig, QueryError
from sculptbot.interfaces import Numbers, Tick, Total
robot, endpoint, n, period, queries = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4]), int(sys.argv[5])
bus = Bus(BusConfig(robot=robot, connect=[endpoint]))
time.sleep(1.0)  # a new session learns the others' subscriptions asynchronously
pub = bus.publisher("demo/data", Tick)
for i in range(n):
    m = pub.put(Tick(count=i, value=float(i)))
    print(m.header.seq, m.header.stamp_ns, flush=True)
    time.sleep(period)
ok = 0
for i in range(queries):
    for attempt in range(40):
        try:
            bus.query("demo/sum", Numbers(values=np.arange(i + 1.0)), Total)
            ok += 1
            break
        except QueryError:  # no route to the queryable yet
            time.sleep(0.25)
print("queries", ok, flush=True)
bus.close()
"""

SUBSCRIBER = r"""
import signal, sys, threading
from sculptbot.runtime.bus import Bus, BusConfig
from sculptbot.interfaces import Tick
bus = Bus(BusConfig(robot=sys.argv[1], connect=[sys.argv[2]]))
count = [0]
bus.subscribe("demo/data", lambda msg: count.__setitem__(0, count[0] + 1), Tick)
done = threading.Event()
signal.signal(signal.SIGTERM, lambda *_: done.set())
print("ready", flush=True)
done.wait()
print("received", count[0], flush=True)
bus.close()
"""


def python(script: str, *args, **popen) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", script, *map(str, args)], cwd=ROOT, text=True, **popen)


def start_recorder(cfg, path, *extra) -> subprocess.Popen:
    """`sculptbot record`; returns once it has subscribed (it creates the file only after subscribing)."""
    proc = start(cfg, "record", "-o", str(path), *extra, stdout=subprocess.PIPE, text=True, cwd=ROOT)
    deadline = time.monotonic() + 30
    while not (os.path.exists(path) and os.path.getsize(path) > 0):
        assert proc.poll() is None, "recorder exited early"
        assert time.monotonic() < deadline, "recorder did not start"
        time.sleep(0.05)
    time.sleep(0.3)  # its subscription reaches the router
    return proc


def stop_recorder(proc: subprocess.Popen, sig=signal.SIGINT) -> str:
    proc.send_signal(sig)
    try:
        out, _ = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGUSR1)   # sculptbot/apps/cli.py: its threads' stacks go to stderr
        time.sleep(2)
        proc.kill()
        proc.communicate()
        raise AssertionError(f"the recorder did not stop within 30 s of {signal.Signals(sig).name}: its threads' "
                             "stacks are in the captured stderr above") from None
    assert proc.returncode == 0
    return out


def wait_live(cfg, service: str, timeout: float = 30.0) -> None:
    bus = Bus(cfg)
    try:
        deadline = time.monotonic() + timeout
        while not any(s == service for s, _ in bus.live_services(timeout=0.5)):
            assert time.monotonic() < deadline, f"{service} did not come up"
            time.sleep(0.2)
    finally:
        bus.close()


def test_multiprocess_recording_counts_and_query_traces(router, tmp_path):
    path = tmp_path / "rec.mcap"
    endpoint = router.connect[0]
    adder = start(router, "run", "adder", cwd=ROOT)
    wait_live(router, "adder")  # before the recorder: it must ask for the adder's ServiceInfo
    rec = start_recorder(router, path)
    sub = python(SUBSCRIBER, router.robot, endpoint, stdout=subprocess.PIPE)
    try:
        assert sub.stdout.readline().strip() == "ready"
        pub = python(PUBLISHER, router.robot, endpoint, 200, 0.005, 5, stdout=subprocess.PIPE)
        out, _ = pub.communicate(timeout=60)
        lines = out.split("\n")
        published = [tuple(map(int, ln.split())) for ln in lines if ln and not ln.startswith("queries")]
        assert len(published) == 200 and "queries 5" in out
        time.sleep(0.5)
        sub.terminate()
        sub_out, _ = sub.communicate(timeout=20)
    finally:
        stop(adder)
        summary = stop_recorder(rec, signal.SIGTERM)
        stop(sub)
    assert "received 200" in sub_out
    assert "dropped 0 " in summary and "service infos fetched 1" in summary

    reader = RecordingReader(str(path))
    ticks, traces, infos = [], [], []
    for r in reader.messages():
        if r.topic == "demo/data":
            ticks.append(r)
        elif r.topic == "_trace/demo/sum":
            traces.append(decode(r.payload, expect=QueryTrace))
        elif r.topic == "_info/adder":
            infos.append(decode(r.payload, expect=ServiceInfo))
    assert reader.finished and not reader.error
    channel = reader.channels[ticks[0].channel_id]
    schema = reader.schemas[channel.schema_id]
    assert channel.message_encoding == "msgpack" and schema.encoding == "jsonschema"
    assert schema.name == "sculptbot.Tick" and json.loads(schema.data) == json_schema(Tick)
    assert [t.sequence for t in ticks] == [seq for seq, _ in published]  # every one, in order
    assert [t.publish_time for t in ticks] == [stamp for _, stamp in published]
    assert all(t.log_time >= t.publish_time for t in ticks)
    publisher = decode(ticks[0].payload).header.source
    requests = [t for t in traces if t.role == "request" and t.request_source == publisher]
    replies = [t for t in traces if t.role == "reply" and t.request_source == publisher]
    assert len(requests) == 5 and len(replies) == 5
    assert sorted(decode(t.payload).total for t in replies) == [0.0, 1.0, 3.0, 6.0, 10.0]
    assert infos and infos[0].kind == "adder"
    assert int(reader.last_metadata(STATS_METADATA)["dropped"]) == 0

    # The clean stop left an indexed file that the standard (seeking) reader accepts.
    with open(path, "rb") as f:
        summary_rec = make_reader(f).get_summary()
    assert summary_rec.chunk_indexes
    assert summary_rec.statistics.message_count == sum(1 for _ in iter_messages(str(path)))


def test_killed_recorder_file_is_recovered(router, tmp_path):
    path, fixed = tmp_path / "killed.mcap", tmp_path / "fixed.mcap"
    rec = start_recorder(router, path, "--flush-interval", "1.0")
    pub = python(PUBLISHER, router.robot, router.connect[0], 2000, 0.01, 0, stdout=subprocess.PIPE)
    try:
        assert pub.stdout.readline()  # publishing has begun
        time.sleep(3.0)
        kill_ns = time.time_ns()
        os.kill(rec.pid, signal.SIGKILL)
        rec.wait(10)
    finally:
        stop(rec)
        pub.terminate()
    out, _ = pub.communicate(timeout=20)
    published = [tuple(map(int, ln.split())) for ln in out.split("\n") if ln and not ln.startswith("queries")]

    assert not RecordingReader(str(path)).finished
    result = subprocess.run(sculptbot_cmd("recordings", "recover", str(path), "-o", str(fixed)), cwd=ROOT,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    recovered = {r.sequence for r in iter_messages(str(fixed), ["demo/data"])}
    older = {seq for seq, stamp in published if stamp < kill_ns - 1_000_000_000}
    assert len(older) > 100
    assert older <= recovered, f"lost {sorted(older - recovered)[:10]}"
    with open(fixed, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary.chunk_indexes
    with open(fixed, "rb") as f:  # readable through the indexes, not only by a linear scan
        assert sum(1 for _ in make_reader(f).iter_messages(topics=["demo/data"])) == len(recovered)


def _tick(source, seq, t):
    return encode(Tick(count=seq, value=seq * 0.5).with_header(Header(source, seq, t)))


def _write_gappy(path):
    w = RecordingWriter(str(path))
    t0 = 1_700_000_000_000_000_000
    for i in range(1, 11):
        if i != 5:  # the dropped message
            w.write("demo/t", _tick("A", i, t0 + i * 10**8), t0 + i * 10**8 + 1000)
        if i <= 5:
            w.write("demo/t", _tick("B", i, t0 + i * 10**8 + 10), t0 + i * 10**8 + 2000)
    w.write("demo/t", b"\xc1garbage", t0 + 11 * 10**8)
    w.write("demo/n", encode(Numbers(values=np.arange(3.0)).with_header(Header("C", 1, t0 + 12 * 10**8))),
            t0 + 12 * 10**8)
    w.close()


def test_info_shows_counts_and_sequence_gaps(tmp_path, capsys):
    path = tmp_path / "gappy.mcap"
    _write_gappy(path)
    assert cli.main(["recordings", "info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "(finished)" in out
    line = next(ln for ln in out.splitlines() if ln.startswith("demo/t "))
    assert "sculptbot.Tick" in line and " 15 " in line and "+1 undecodable" in line
    assert "demo/t from A: 1 missing of 10 (seq 5)" in out
    assert "from B" not in out and "from C" not in out

    assert cli.main(["recordings", "cat", str(path), "--topics", "demo/n"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1 and '"values": "<float64 3>"' in lines[0]
    assert cli.main(["recordings", "cat", str(path), "--limit", "3"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 3 and "src=A seq=1" in lines[0] and "src=B seq=1" in lines[1]


def test_truncated_file_is_readable_and_recoverable(tmp_path, capsys):
    path, cut, fixed = tmp_path / "full.mcap", tmp_path / "cut.mcap", tmp_path / "fixed.mcap"
    w = RecordingWriter(str(path), chunk_size=2000)  # small chunks, as frequent flushes make them
    t0 = 1_700_000_000_000_000_000
    for i in range(1, 201):
        w.write("demo/t", _tick("A", i, t0 + i), t0 + i)
    w.close()
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    got = [r.sequence for r in iter_messages(str(cut))]
    assert 50 < len(got) < 200 and got == list(range(1, len(got) + 1))  # a clean prefix, in order

    assert cli.main(["recordings", "info", str(cut)]) == 0
    assert "NOT finished" in capsys.readouterr().out
    assert cli.main(["recordings", "recover", str(cut), "-o", str(fixed)]) == 0
    reader = RecordingReader(str(fixed))
    assert [r.sequence for r in reader.messages()] == got and reader.finished
    assert reader.last_metadata("sculptbot.recovered")["source_finished"] == "False"


def test_drops_are_counted_logged_and_stored(router, tmp_path, caplog):
    """A queue smaller than one big message: every big one is dropped, the small ones still get through."""
    path = tmp_path / "drops.mcap"
    bus, pub_bus = Bus(router), Bus(router)
    # Overlapping patterns: each sample is still recorded once.
    rec = Recorder(bus, str(path), topics=["demo/**", "demo/small"], max_queue_bytes=4000, flush_interval_s=0.2)
    try:
        rec.start()
        time.sleep(0.5)
        big, small = pub_bus.publisher("demo/big", Numbers), pub_bus.publisher("demo/small", Tick)
        other = pub_bus.publisher("other/x", Tick)
        for i in range(10):
            big.put(Numbers(values=np.zeros(1000)))  # 8 KB each
            small.put(Tick(count=i, value=0.0))
            other.put(Tick(count=i, value=0.0))
            time.sleep(0.01)
        time.sleep(1.0)
        stats = rec.stop()
    finally:
        pub_bus.close()
        bus.close()
    assert stats["dropped"] == 10 and stats["dropped_bytes"] > 80_000
    assert any("dropped" in r.getMessage() and "queue" in r.getMessage() for r in caplog.records)
    reader = RecordingReader(str(path))
    topics = [r.topic for r in reader.messages()]
    assert topics.count("demo/small") == 10 and "demo/big" not in topics and "other/x" not in topics
    assert reader.last_metadata(STATS_METADATA)["dropped"] == "10"
    assert "dropped 10 (" in format_info(summarize(str(path)))


def test_chunks_are_zstd_compressed_by_default_and_read_the_same_as_plain_ones(tmp_path):
    from mcap.reader import make_reader
    frames = [encode(Numbers(values=np.repeat(np.arange(2000.0), 20) + i).with_header(Header("C", i, i * 10)))
              for i in range(1, 6)]                                         # 320 KB each, very compressible
    sizes, read = {}, {}
    for compression in ("zstd", "none"):
        path = tmp_path / f"{compression}.mcap"
        w = RecordingWriter(str(path), compression=compression)
        for i, payload in enumerate(frames, 1):
            w.write("camera/x", payload, i * 10)
        w.close()
        with open(path, "rb") as f:
            kinds = {c.compression for c in make_reader(f).get_summary().chunk_indexes}
        assert kinds == ({"zstd"} if compression == "zstd" else {""})      # the file says how it was written
        sizes[compression] = path.stat().st_size
        read[compression] = [r.payload for r in iter_messages(str(path))]
    assert read["zstd"] == read["none"] == frames                          # byte-exact either way
    assert sizes["zstd"] * 5 < sizes["none"]
    with pytest.raises(ValueError, match="compression must be one of"):
        RecordingWriter(str(tmp_path / "x.mcap"), compression="gzip")


def test_topic_reads_use_the_index_and_match_a_linear_scan(tmp_path):
    path = tmp_path / "mixed.mcap"
    w = RecordingWriter(str(path))
    big = np.zeros(300_000)  # 2.4 MB: a chunk of its own
    for i in range(1, 21):
        w.write("demo/t", _tick("A", i, i * 1000), i * 1000)
        if i % 5 == 0:
            w.write("camera/x", encode(Numbers(values=big).with_header(Header("B", i // 5, i * 1000 + 1))), i * 1000 + 1)
    w.close()
    linear = [r for r in RecordingReader(str(path)).records() if hasattr(r, "channel_id") and hasattr(r, "sequence")]
    reader = RecordingReader(str(path))
    indexed = list(reader.messages(["demo/**"]))
    assert reader.finished and [r.sequence for r in indexed] == list(range(1, 21))
    assert [(r.log_time, r.sequence) for r in indexed] == [(m.log_time, m.sequence) for m in linear
                                                            if reader.channels[m.channel_id].topic == "demo/t"]
    assert [r.sequence for r in iter_messages(str(path), ["camera/*"])] == [1, 2, 3, 4]


def _small_chunks(path, n=200, compression="zstd"):
    w = RecordingWriter(str(path), chunk_size=2000, compression=compression)
    t0 = 1_700_000_000_000_000_000
    for i in range(1, n + 1):
        w.write("demo/t", _tick("A", i, t0 + i), t0 + i)
    w.close()
    return path.read_bytes()


def _chunk_offsets(data: bytes) -> list[int]:
    from mcap.reader import make_reader
    import io
    return sorted(c.chunk_start_offset for c in make_reader(io.BytesIO(data)).get_summary().chunk_indexes)


@pytest.mark.parametrize("compression", ["zstd", "none"])
@pytest.mark.parametrize("where", ["data", "framing"])
def test_damage_is_reported_and_recover_keeps_every_intact_chunk(tmp_path, capsys, where, compression):
    """Flipped bytes inside one chunk's data fail its CRC (plain) or its decompression (zstd); flipped bytes in
    its framing (opcode and length) break the record structure. Either way `recordings info` says "corrupt at
    byte N", readers skip only that chunk, in both the linear and the indexed path, and `recover` keeps all the
    others."""
    path, damaged, fixed = tmp_path / "full.mcap", tmp_path / "damaged.mcap", tmp_path / "fixed.mcap"
    data = bytearray(_small_chunks(path, compression=compression))
    offsets = _chunk_offsets(bytes(data))
    victim = offsets[len(offsets) // 2]
    if where == "data":
        # Plain: inside the records. zstd: the frame's magic number, at the start of the chunk's data (after
        # the record head, three times, sizes, CRC, "zstd" and the data length: 53 bytes), so it cannot decompress.
        at = victim + (53 if compression == "zstd" else 200)
        data[at: at + 4] = b"\xde\xad\xbe\xef"
    else:
        data[victim: victim + 9] = b"\xff" * 9
    damaged.write_bytes(bytes(data))

    assert cli.main(["recordings", "info", str(damaged)]) == 1
    out = capsys.readouterr().out
    assert f"corrupt at byte {victim}" in out, out
    everything = list(range(1, 201))
    linear = [r.sequence for r in iter_messages(str(damaged))]
    assert 150 < len(linear) < 200 and set(linear) < set(everything) and linear == sorted(linear)
    reader = RecordingReader(str(damaged))
    if where == "data":  # the summary is intact: the indexed path reads only wanted chunks, and checks them
        assert [r.sequence for r in reader.messages(["demo/**"])] == linear
        assert reader.corrupt and f"byte {victim}" in reader.corrupt[0]
        assert ("does not decompress" if compression == "zstd" else "fails its CRC") in reader.corrupt[0]
    assert cli.main(["recordings", "recover", str(damaged), "-o", str(fixed)]) == 0
    assert "skipped: corrupt at byte" in capsys.readouterr().out
    recovered = RecordingReader(str(fixed))
    assert [r.sequence for r in recovered.messages()] == linear and recovered.finished and not recovered.corrupt


def test_a_file_that_is_not_mcap_is_refused(tmp_path, capsys):
    path = tmp_path / "hello.mcap"
    path.write_bytes(b"hello world " * 100)
    for argv in (["recordings", "info", str(path)], ["recordings", "cat", str(path)],
                 ["replay", str(path), "--check", "fusion"]):
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err
        assert "is not an MCAP recording" in err and "Traceback" not in err, err


def _frames_twice(path, n=4, compression="none"):
    """A simulated capture as recorded: each frame first inside the world's traced render reply, then as the
    camera's frame (the same arrays, another header); a small message between them."""
    w = RecordingWriter(str(path), compression=compression)
    rng = np.random.default_rng(0)
    sent = []
    for i in range(1, n + 1):
        frame = Numbers(values=rng.random(40_000))                      # 320 KB of array bytes
        reply = encode(frame.with_header(Header("world", i, i * 100)))
        trace = encode(QueryTrace(key="world/render", role="reply", request_source="cam0", request_seq=i,
                                  payload=reply).with_header(Header("world", i, i * 100 + 1)))
        camera = encode(frame.with_header(Header("cam0", i, i * 100 + 2)))
        for topic, payload, t in (("_trace/world/render", trace, i * 100 + 1), ("demo/t", _tick("A", i, i), i * 100 + 2),
                                  ("camera/cam0/frames", camera, i * 100 + 3)):
            w.write(topic, payload, t)
            w.flush()                                                      # a chunk each, as a recorder's flushes
            sent.append((topic, payload))
    w.close()
    return sent


def test_frames_traced_and_published_are_stored_once_and_read_back_exactly(tmp_path, capsys):
    once, twice = tmp_path / "once.mcap", tmp_path / "twice.mcap"
    sent = _frames_twice(once)
    w = RecordingWriter(str(twice), compression="none", store_once=False)
    for i, (topic, payload) in enumerate(sent):
        w.write(topic, payload, i)
    w.close()
    assert once.stat().st_size < 0.55 * twice.stat().st_size              # the camera frames are references
    # Every reader gets the payloads as received: a linear scan, an indexed read of the camera alone (its
    # arrays live in trace chunks it does not read), and a recovered copy.
    assert [(r.topic, r.payload) for r in iter_messages(str(once))] == sent
    cams = [p for t, p in sent if t.startswith("camera/")]
    reader = RecordingReader(str(once))
    assert [r.payload for r in reader.messages(["camera/**"])] == cams and not reader.corrupt
    assert all(r.encoding == "msgpack" for r in RecordingReader(str(once)).messages())
    fixed = tmp_path / "fixed.mcap"
    assert cli.main(["recordings", "recover", str(once), "-o", str(fixed)]) == 0
    assert [(r.topic, r.payload) for r in iter_messages(str(fixed))] == sent
    assert cli.main(["recordings", "info", str(once)]) == 0
    assert "camera/cam0/frames" in capsys.readouterr().out


def _with_second_trace_damaged(path):
    """Two frames stored once, written to `path`; returns (what was sent, the file's bytes with the second
    trace's chunk damaged, the summary of the intact file)."""
    sent = _frames_twice(path, compression="zstd")
    data = bytearray(path.read_bytes())
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    trace_ids = {cid for cid, c in summary.channels.items() if c.topic == "_trace/world/render"}
    victim = sorted(c.chunk_start_offset for c in summary.chunk_indexes if trace_ids & set(c.message_index_offsets))[1]
    data[victim + 53: victim + 57] = b"\xde\xad\xbe\xef"
    return sent, data, summary


def test_a_frame_whose_stored_arrays_are_damaged_is_reported_and_skipped(tmp_path, capsys):
    path, damaged = tmp_path / "once.mcap", tmp_path / "damaged.mcap"
    sent, data, _summary = _with_second_trace_damaged(path)
    damaged.write_bytes(bytes(data))
    for topics in (None, ["camera/**"]):
        reader = RecordingReader(str(damaged))
        got = [(r.topic, r.payload) for r in reader.messages(topics)]
        lost = {sent[3], sent[5]}                                          # the second trace, and its frame
        assert got == [s for s in sent if s not in lost and (topics is None or s[0].startswith("camera/"))], topics
        assert any("camera/cam0/frames" in c and "cannot be restored" in c for c in reader.corrupt), reader.corrupt
    assert cli.main(["recordings", "info", str(damaged)]) == 1
    assert "cannot be restored" in capsys.readouterr().out
    fixed = tmp_path / "fixed.mcap"
    assert cli.main(["recordings", "recover", str(damaged), "-o", str(fixed)]) == 0
    recovered = RecordingReader(str(fixed))
    assert [(r.topic, r.payload) for r in recovered.messages()] == [s for s in sent if s not in {sent[3], sent[5]}]
    assert not recovered.corrupt


def test_a_recording_whose_file_is_deleted_mid_run_fails_saying_so(router, tmp_path):
    """Its folder removed while it records: the recorder stops and exits 1 saying what was lost, rather than
    'recorded N messages to' a file that is gone."""
    folder = tmp_path / "recdir"
    folder.mkdir()
    path = folder / "a.mcap"
    proc = start(router, "record", "-o", str(path), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                 cwd=ROOT)
    try:
        deadline = time.monotonic() + 30
        while not (path.exists() and path.stat().st_size > 0):
            assert proc.poll() is None and time.monotonic() < deadline, "recorder did not start"
            time.sleep(0.05)
        shutil.rmtree(folder)
        out, err = proc.communicate(timeout=30)   # it ends by itself within a heartbeat
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 1, out + err
    assert "was removed or replaced while recording" in err and "recorded" not in out, out + err


def test_a_file_both_cut_short_and_damaged_is_read_as_far_as_it_can_be(tmp_path, capsys):
    """With no summary a reference is looked up by a scan from the start, which met the same reference again:
    every reader, recover included, ended in a RecursionError."""
    path, broken = tmp_path / "once.mcap", tmp_path / "broken.mcap"
    sent, data, summary = _with_second_trace_damaged(path)
    broken.write_bytes(bytes(data[:summary.chunk_indexes[-1].chunk_start_offset + 40]))   # and no footer
    reader = RecordingReader(str(broken))
    got = [(r.topic, r.payload) for r in reader.messages()]
    assert got and all(s in sent for s in got) and sent[3] not in got and sent[5] not in got
    assert any("cannot be restored" in c for c in reader.corrupt), reader.corrupt
    assert cli.main(["recordings", "recover", str(broken), "-o", str(tmp_path / "fixed.mcap")]) == 0


def test_a_second_recorder_of_the_same_file_is_refused_naming_the_first(router, tmp_path, capsys):
    """Two at once (or an --overwrite of a file another records) interleaved their chunks into a file neither
    could read, and both said "recorded N messages"."""
    from sculptbot.runtime.output_lock import lock_path
    from tests.conftest import refused
    path = tmp_path / "same.mcap"
    first = start(router, "record", "-o", str(path), "--duration", "60", stdout=subprocess.DEVNULL,
                  stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not (path.exists() and os.path.exists(lock_path(str(path)))) and time.monotonic() < deadline:
            time.sleep(0.1)   # the file is opened only once the lock is held
        assert path.exists(), "the first recorder never started"
        for more in ([], ["--overwrite"]):
            refused(capsys, r"record: .*same\.mcap is being written by sculptbot record \(pid \d+",
                    ["record", "-o", str(path), *more, *router.to_args()])
    finally:
        stop(first)
    assert cli.main(["recordings", "info", str(path)]) == 0   # the first recorder's file is whole
    capsys.readouterr()
    refused(capsys, r"--flush-interval must be in \[0.01, ", ["record", "-o", str(tmp_path / "b.mcap"),
                                                            "--flush-interval", "1e-9", *router.to_args()])


def test_record_with_the_namespace_in_its_topics_says_so_and_that_nothing_matched(router, tmp_path, capsys):
    """Topics are relative to the robot namespace: `--topics sculptbot/ROBOT/fusion/**` recorded nothing,
    and said only "recorded 0 messages"."""
    path = tmp_path / "none.mcap"
    capsys.readouterr()
    robot = router.robot
    rc = cli.main(["record", "-o", str(path), "--duration", "0.5", "--topics", f"sculptbot/{robot}/fusion/**",
                   *router.to_args()])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "did you mean fusion/**?" in err
    assert f"no message on robot {robot} matched --topics sculptbot/{robot}/fusion/**" in err


def test_record_to_a_fifo_is_refused_at_once(tmp_path):
    """Before: `record -o FIFO` waited for ever in open() for a reader, deaf to SIGINT and SIGTERM (kill -9
    ended it, leaving .FIFO.lock beside it)."""
    fifo = tmp_path / "p"
    os.mkfifo(fifo)
    r = subprocess.run(sculptbot_cmd("record", "-o", str(fifo), "--duration", "1", "--robot", "nobody", "--connect",
                                     "tcp/127.0.0.1:9"), cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and f"record: error: -o {fifo} is a FIFO (named pipe), not a regular file" in r.stderr
    assert os.listdir(tmp_path) == ["p"]


def _misplace_chunk_index(data: bytes) -> bytes:
    """The file with every ChunkIndex's chunk_start_offset one byte on and the summary CRC 0 ("not given",
    which the MCAP spec allows): a summary that disagrees with the file, as a buggy writer's would."""
    import struct
    data = bytearray(data)
    footer = len(data) - 8 - 29   # the footer record (opcode, length, 20 bytes), then the magic
    summary_start, offsets_start = struct.unpack_from("<QQ", data, footer + 9)
    pos, end = summary_start, offsets_start or footer
    while pos < end:
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if opcode == 0x08:   # ChunkIndex: start and end time, then chunk_start_offset
            struct.pack_into("<Q", data, pos + 9 + 16, struct.unpack_from("<Q", data, pos + 9 + 16)[0] + 1)
        pos += 9 + length
    struct.pack_into("<I", data, footer + 9 + 16, 0)
    return bytes(data)


def test_a_chunk_index_that_disagrees_with_the_file_is_not_used(tmp_path, capsys):
    """Before: `cat F --topics demo/a` said "corrupt at byte N: the indexed chunk is unreadable" for every chunk
    and then "no message matching", though a linear read had every message."""
    path = tmp_path / "index.mcap"
    w = RecordingWriter(str(path), chunk_size=2000)
    t0 = 1_700_000_000_000_000_000
    for i in range(1, 101):
        w.write("demo/a" if i % 2 else "demo/b", _tick("A", i, t0 + i), t0 + i)
    w.close()
    path.write_bytes(_misplace_chunk_index(path.read_bytes()))
    reader = RecordingReader(str(path))
    assert [r.sequence for r in reader.messages(["demo/a"])] == list(range(1, 101, 2)) and not reader.corrupt
    assert len(reader.warnings) == 1 and "chunk index disagrees with the file" in reader.warnings[0]
    assert cli.main(["recordings", "cat", str(path), "--topics", "demo/a"]) == 0
    said = capsys.readouterr()
    assert len(said.out.splitlines()) == 50 and "DAMAGED" not in said.err and "linear scan" in said.err, said.err


def test_info_of_log_times_out_of_order_spans_the_earliest_to_the_latest(tmp_path, capsys):
    """Before: log times T, T-5 s, T+1 ns, T+2 ns read "4 in 0.000 s" and 1.5e9 Hz (the span ended at the last
    message in file order)."""
    path = tmp_path / "disorder.mcap"
    w = RecordingWriter(str(path))
    t0 = 1_700_000_000_000_000_000
    for i, t in enumerate([t0, t0 - 5 * 10**9, t0 + 1, t0 + 2], 1):
        w.write("demo/t", _tick("A", i, t), t)
    w.close()
    assert cli.main(["recordings", "info", str(path)]) == 0
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if ln.startswith("demo/t "))
    assert "messages:  4 in 5.000 s" in out and line.split()[-1] == "0.6", out
