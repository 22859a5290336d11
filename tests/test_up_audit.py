"""`sculptbot up` as a user writing their own launch files meets it: files that are no launch file, configs
no command line can carry, listen addresses this host has not, and the supervisor's words for a crash loop,
a service stuck starting, a second Ctrl-C, and the children a killed `up` left running."""
from __future__ import annotations

import io
import os
import select
import subprocess
import sys
import textwrap
import threading
import time

import psutil
import pytest

from sculptbot.runtime import launch
from sculptbot.runtime.launch import Entry, LaunchError, Supervisor, load_launch
from tests.conftest import ROOT, free_port, sculptbot_cmd, wait_until

ADDER = "services: [{kind: adder}]\n"


def _bomb(levels: int = 9) -> str:
    """A billion laughs: nine lines of aliases that expand to 9**9 strings."""
    lines = ["x-a: &a [lol, lol, lol, lol, lol, lol, lol, lol, lol]"]
    for i in range(1, levels):
        lines.append(f"x-{chr(97 + i)}: &{chr(97 + i)} [" + ", ".join([f"*{chr(96 + i)}"] * 9) + "]")
    return "\n".join(lines) + f"\nservices: [{{kind: ticker, config: {{topic: *{chr(96 + levels)}}}}}]\n"


@pytest.mark.parametrize("text, message", [
    # Expanded, it was walked for ever (`up --dry-run` never returned); now its size is counted, not built.
    (_bomb(), r"bad.yaml:10: services\[0\] \(ticker\).config: is more than 128 KiB as JSON \(aliases expanded\)"),
    # One command-line argument takes 128 KiB on Linux: every start failed with "Argument list too long".
    ("services: [{kind: ticker, config: {topic: '" + "a" * 140_000 + "'}}]\n", r"config: is more than 128 KiB"),
    # A RecursionError (exit 1, no file named), in PyYAML's composer.
    ("services: [{kind: ticker, config: {topic: " + "[" * 2000 + "]" * 2000 + "}}]\n", r"bad.yaml: .*nested too deeply"),
    ("robot: r\n" + ADDER + "? [a, b]\n: c\n", r"bad.yaml:3: a key is a list \(\['a', 'b'\]\); keys are names"),
    # An error message shows a value cut short: the repr of an alias bomb is as big as its JSON.
    ("x-a: &a [[[[[[[[x, y]]]]]]]]\nrobot: *a\n" + ADDER, r"bad.yaml:2: robot: bad robot name \[\[\[\[\.\.\.\]\]\]\]"),
    # A client's listen endpoints were dropped without a word (BusConfig.to_args).
    ("bus: {listen: [tcp/127.0.0.1:0]}\nmachines:\n  a: {mode: client}\n" + ADDER,
     r"bad.yaml:3: machines.a: mode client with listen \['tcp/127.0.0.1:0'\] \(inherited from bus:\): a client "
     r"listens nowhere; give this machine `listen: \[\]`"),
])
def test_a_file_that_would_hang_or_crash_up_is_refused_naming_its_line(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    t0 = time.monotonic()
    with pytest.raises(LaunchError, match=message):
        load_launch(str(path))
    assert time.monotonic() - t0 < 10


def test_what_is_no_launch_file_is_refused_and_a_pipe_is_read(tmp_path):
    with pytest.raises(LaunchError, match=r"/dev/zero: more than 1 MB, so not a launch file"):
        load_launch("/dev/zero")   # read whole, it filled the memory
    with pytest.raises(LaunchError, match=r": is a folder, not a launch file"):
        load_launch(str(tmp_path))
    big = tmp_path / "big.yaml"
    big.write_text(ADDER + "# padding\n" * 120_000)
    with pytest.raises(LaunchError, match=r"big.yaml: more than 1 MB"):
        load_launch(str(big))
    fifo = tmp_path / "cell.fifo"   # as `sculptbot up <(envsubst < cell.yaml.in)` passes it
    os.mkfifo(fifo)
    writer = threading.Thread(target=lambda: fifo.write_text("robot: piped\n" + ADDER), daemon=True)
    writer.start()
    try:
        assert load_launch(str(fifo)).robot == "piped"
    finally:
        writer.join(10)


def test_dry_run_refuses_listen_addresses_this_host_has_not_and_names_the_routers_config(tmp_path):
    """A router told to listen on another machine's address, or a service on a name nothing resolves, failed
    at every start: `up` restarted them for ever. A router's zenoh config it cannot read was named without
    its file and line."""
    (tmp_path / "bad.json5").write_text("{mode: ")
    path = tmp_path / "cell.yaml"
    path.write_text(textwrap.dedent(f"""\
        robot: audit{os.getpid()}
        router: {{listen: tcp/192.0.2.1:{free_port()}, config: {tmp_path / "bad.json5"}}}
        custodian: false
        bus: {{listen: [tcp/999.1.1.1:0]}}
        services: [{{kind: adder}}]
    """))
    out = subprocess.run(sculptbot_cmd("up", str(path), "--dry-run"), cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 2 and not out.stdout, out.stderr
    for said in (f"{path}:2: router: cannot listen on tcp/192.0.2.1:",
                 ": 192.0.2.1 is not an address of this machine",
                 f"{path}:5: service 'adder': cannot listen on tcp/999.1.1.1:0: 999.1.1.1 does not resolve here",
                 f"{path}:2: router: --config {tmp_path / 'bad.json5'}: zenoh cannot read it"):
        assert said in out.stderr, (said, out.stderr)


def test_a_fixed_port_another_process_of_the_machine_listens_on_is_refused_before_anything_starts(tmp_path):
    """A service told to listen on the router's port (or on one another service of its machine has) could
    never bind it, and `up` restarted it for ever. Judged on the planned command lines, as their own parsers
    read them: by address and protocol, so the same port at another address, or over UDP, is no clash."""
    port, other = free_port(), free_port()

    def dry_run(name: str, *args: str):
        """`up --dry-run` of a file of a router on `port` and an adder, a doubler and a ticker given `args`."""
        path = tmp_path / name
        path.write_text(f"robot: ports{os.getpid()}\nrouter: {{listen: [tcp/127.0.0.1:{port}]}}\nservices:\n"
                        + "".join(f"  - {{kind: {kind}, args: {arg}}}\n"
                                  for kind, arg in zip(("adder", "doubler", "ticker"), args)))
        return path, subprocess.run(sculptbot_cmd("up", str(path), "--dry-run"), cwd=ROOT, capture_output=True,
                                    text=True, timeout=120)
    clash, out = dry_run("clash.yaml", f'[-l, "tcp/127.0.0.1:{port}"]', f'["--listen=tcp/0.0.0.0:{other}"]',
                         f'[--listen, "tcp/127.0.0.1:{other}"]')
    assert out.returncode == 2 and not out.stdout, out.stderr
    for said in (f"{clash}:4: service 'adder': cannot listen on tcp/127.0.0.1:{port}: {clash}:2: router listens on "
                 f"tcp/127.0.0.1:{port} on the same machine",
                 f"{clash}:6: service 'ticker': cannot listen on tcp/127.0.0.1:{other}: {clash}:5: service 'doubler' "
                 f"listens on tcp/0.0.0.0:{other}"):
        assert said in out.stderr, (said, out.stderr)
    _, out = dry_run("fine.yaml", f'[-l, "udp/127.0.0.1:{port}"]', f'[--listen, "tcp/127.0.0.2:{port}"]',
                     '[--listen, "tcp/127.0.0.1:0"]')
    assert out.returncode == 0 and "cannot listen" not in out.stderr, out.stderr


def _supervise(entries, **kwargs):
    log = io.StringIO()
    sup = Supervisor(entries, out=log, err=log, **kwargs)
    result = []
    runner = threading.Thread(target=lambda: result.append(sup.run()))
    runner.start()
    return sup, log, runner, result


def test_a_crash_loop_is_said_with_the_services_last_lines_and_it_goes_on_restarting():
    crasher = Entry("crasher", [sys.executable, "-c", "import sys; print('arm: robot 10.0.0.9 unreachable', "
                                                      "file=sys.stderr); sys.exit(1)"])
    sup, log, runner, _ = _supervise([crasher])
    sup.children[0].backoff = 0.05   # the loop, not its 0.5-30 s backoff, is what is tested
    try:
        wait_until(lambda: log.getvalue().count("started crasher") > launch.CRASH_LOOP_AFTER, 60,
                   "a restart after the crash-loop notice")
    finally:
        sup.stop()
        runner.join(30)
    text = log.getvalue()
    assert text.count("crasher keeps failing") == 1, text
    assert f"crasher keeps failing: {launch.CRASH_LOOP_AFTER} exits in a row, each within 30 s of its start" in text
    assert "up      |     crasher | arm: robot 10.0.0.9 unreachable" in text, text


def test_a_refused_start_is_said_with_its_error_and_the_end_names_what_failed():
    refused = Entry("refused", [sys.executable, "-c", "import sys; print('run: error: bad --set', file=sys.stderr); "
                                                      "sys.exit(2)"])
    once = Entry("once", [sys.executable, "-c", "pass"], restart=False)
    sup, log, runner, result = _supervise([refused, once])
    runner.join(60)
    assert result == [1], log.getvalue()
    text = log.getvalue()
    assert "refused exited with code 2 after" in text and "(its error: run: error: bad --set)" in text, text
    assert "every process has exited and none restarts; failed: refused (code 2)" in text, text


def test_a_service_that_never_serves_is_said_once(monkeypatch):
    monkeypatch.setattr(launch, "STARTING_SAY_AFTER_S", 1e9)   # lowered once it has written its line
    stuck = Entry("stuck", [sys.executable, "-c", "import sys, time; print('opening /dev/ttyUSB0', file=sys.stderr, "
                                                  "flush=True); time.sleep(120)"], watchdog_s=5)
    sup, log, runner, _ = _supervise([stuck])
    try:
        # A loaded machine may take over a second to start Python: the line first, then the threshold passed.
        wait_until(lambda: "stuck | opening /dev/ttyUSB0" in log.getvalue(), 60, "the service's first line")
        monkeypatch.setattr(launch, "STARTING_SAY_AFTER_S", 0.0)
        wait_until(lambda: "has not served yet" in log.getvalue(), 30, "the note of a service stuck starting")
        time.sleep(0.5)   # ten passes of the main loop: said once, not at each
    finally:
        sup.stop()
        runner.join(30)
    text = log.getvalue()
    assert text.count("has not served yet") == 1 and "Its last line: opening /dev/ttyUSB0" in text, text
    assert "stuck exited" not in text   # not killed: it may still be starting


IGNORES_TERM = ("import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); print('deaf', flush=True); "
                "time.sleep(300)")


def test_a_second_stop_signal_kills_what_a_long_stop_timeout_would_wait_for():
    sup, log, runner, result = _supervise([Entry("deaf", [sys.executable, "-c", IGNORES_TERM])], stop_timeout=600)
    wait_until(lambda: "deaf | deaf" in log.getvalue(), 30, "the service to ignore SIGTERM")
    sup.stop()
    wait_until(lambda: "Ctrl-C again to SIGKILL at once" in log.getvalue(), 30, "the stop to begin")
    t0 = time.monotonic()
    sup.stop()
    runner.join(60)
    assert not runner.is_alive() and result == [0], log.getvalue()
    assert time.monotonic() - t0 < 30
    assert "still running at the second stop signal: SIGKILL" in log.getvalue()


KILLED_UP = """
import sys
from sculptbot.runtime.launch import Entry, Supervisor
sys.exit(Supervisor([Entry("deaf", [sys.executable, "-c", sys.argv[1]])]).run())
"""


def test_the_next_up_stops_what_a_killed_up_left_running(tmp_path, monkeypatch):
    """`up` SIGKILLed (the OOM killer): its children get SIGTERM (parent-death signal), but one deaf to it (a
    handler deadlocked in its event loop) ran on for good, holding its ports beside the next `up`'s services."""
    import tempfile
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    up = subprocess.Popen([sys.executable, "-c", KILLED_UP, IGNORES_TERM], cwd=ROOT, stdout=subprocess.PIPE,
                          env=dict(os.environ, TMPDIR=str(tmp_path)))
    try:
        assert select.select([up.stdout], [], [], 60)[0], "the supervised child printed nothing in 60 s"
        assert up.stdout.readline().strip().endswith(b"deaf")   # it runs, and ignores SIGTERM
        deaf = next(p for p in psutil.Process(up.pid).children() if IGNORES_TERM in " ".join(p.cmdline()))

        def noted():   # `up` notes its children just after starting them; the child may print first
            folders = [d for d in os.listdir(tmp_path) if d.startswith(launch.WATCHDOG_DIR_PREFIX)]
            path = os.path.join(tmp_path, folders[0], launch.CHILDREN_FILE) if folders else ""
            return bool(path) and os.path.exists(path) and str(deaf.pid) in open(path).read()
        wait_until(noted, 30, "up to note its child")
        up.kill()
        up.wait(30)
        time.sleep(0.5)   # the parent-death SIGTERM, which it ignores, has long come
        assert deaf.is_running() and deaf.status() != psutil.STATUS_ZOMBIE
        said = []
        launch.remove_orphans(stop_timeout=1.0, say=said.append)
        assert said and f"deaf (pid {deaf.pid})" in said[0] and "killed outright" in said[0], said
        # gone when it returns, not only signalled: the next `up` checks the router's port right after
        assert not deaf.is_running() or deaf.status() == psutil.STATUS_ZOMBIE
        assert not [d for d in os.listdir(tmp_path) if d.startswith(launch.WATCHDOG_DIR_PREFIX)]
    finally:
        for p in psutil.Process(up.pid).children(recursive=True) if psutil.pid_exists(up.pid) else []:
            p.kill()
        if up.poll() is None:
            up.kill()
        try:
            deaf.kill()
        except (NameError, psutil.Error):
            pass
