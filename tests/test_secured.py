"""A secured cell across two network namespaces (as tests/test_multihost.py): `security:` in the launch file,
certificates from `sculptbot certs init`. Host a runs the router (tls/ only, zenoh access control), the
simulated world and the arm; host b an adder service and a recorder, both clients over mutual TLS. From b: a
peer without a certificate cannot connect; the camera identity's grasp is denied and never reaches the arm;
the client identity's grasp runs; the recording made across the secured link passes `replay --check`."""
from __future__ import annotations

import os
import signal
import subprocess
import textwrap

import pytest

from sculptbot.apps import cli
from sculptbot.runtime.messages import decode
from sculptbot.runtime.recordings import iter_messages
from tests.conftest import ROOT, refused, stop
from tests.test_multihost import ADDR_A, NS_A, NS_B, in_ns, two_hosts  # noqa: F401  (two_hosts: the fixture)

ROUTER = f"tls/{ADDR_A}:7447"

PROBE = """
import json, sys, time
import numpy as np
from sculptbot.runtime.bus import Bus, BusConfig, QueryError
from sculptbot.interfaces import GraspRequest, GraspResult, Numbers, Total
robot, router, certs = sys.argv[1:4]

def bus(identity):
    return Bus(BusConfig(robot=robot, mode="client", connect=[router], config_file=f"{certs}/{identity}.json5",
                         shared_memory=False))

open(f"{certs}/nobody.json5", "w").write(json.dumps({"transport": {"link": {"tls": {
    "root_ca_certificate": f"{certs}/ca.pem"}}}}))      # trusts the router, has no certificate of its own
for endpoint, identity in ((router, "nobody"), (router.replace("tls/", "tcp/"), "nobody")):
    try:
        Bus(BusConfig(robot=robot, mode="client", connect=[endpoint], config_file=f"{certs}/{identity}.json5",
                      shared_memory=False)).close()
        print("connected without a certificate", endpoint, flush=True)
    except Exception as exc:
        print("refused", endpoint.split("/")[0], type(exc).__name__, flush=True)

grasp = GraspRequest(action=np.array([0.6, 0.0, 0.235, 0.0, 0.03]))
with bus("client") as client:
    deadline = time.monotonic() + 150
    # The recorder's token says it has subscribed: the sum below is then recorded, for replay --check
    # (before, a recorder slower than the adder missed it, and the check had nothing to compare).
    while "recorder" not in {s for s, _ in client.live_services()}:
        if time.monotonic() > deadline:
            raise SystemExit("the recorder never came up")
        time.sleep(0.2)
    while True:   # the adder (host b) and the arm (host a) are up when both answer
        try:
            total = client.query("demo/sum", Numbers(values=np.array([2.0, 3.5])), Total, timeout=3).total
            break
        except QueryError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)
    print("sum", total, flush=True)
    while not client.live_services() or "arm" not in {s for s, _ in client.live_services()}:
        if time.monotonic() > deadline:
            raise SystemExit("the arm never came up")
        time.sleep(0.5)
    for _ in range(20):
        try:
            result = client.query("arm/grasp", grasp, GraspResult, timeout=60)
            break
        except QueryError:   # the arm's robot link may still be starting
            time.sleep(2)
    print("client grasp", result.status, flush=True)
    print("client", client.instance, flush=True)
    with bus("camera") as camera:   # the arm is up and serving: a refusal now is the router's
        print("camera", camera.instance, flush=True)
        time.sleep(1.0)
        try:
            camera.query("arm/grasp", grasp, GraspResult, timeout=8)
            print("camera grasp ANSWERED", flush=True)
        except QueryError as exc:
            print("camera grasp denied", flush=True)
"""


@pytest.mark.slow

def expired_certificate(folder, name: str) -> tuple[bytes, bytes]:
    """(certificate, key) PEM of identity `name`, signed by the certs folder's CA, valid until yesterday."""
    import datetime

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID
    ca_key = serialization.load_pem_private_key((folder / "ca-key.pem").read_bytes(), None)
    ca = x509.load_pem_x509_certificate((folder / "ca.pem").read_bytes())
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
            .issuer_name(ca.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(days=30)).not_valid_after(now - datetime.timedelta(days=1))
            .sign(ca_key, hashes.SHA256()))
    return (cert.public_bytes(serialization.Encoding.PEM),
            key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                              serialization.NoEncryption()))

def test_a_secured_cell_lets_only_authorised_identities_command_the_arm(two_hosts, tmp_path):  # noqa: F811
    robot = f"sec{os.getpid()}"
    certs = tmp_path / "certs"
    assert cli.main(["certs", "init", str(certs), "--machines", f"a={ADDR_A}"]) == 0
    launch = tmp_path / "secured.yaml"
    launch.write_text(textwrap.dedent(f"""
        robot: {robot}
        security: {{certs: certs}}
        router: {{listen: [{ROUTER}], machine: a}}
        bus: {{no_shm: true}}
        services:
          - {{name: world, kind: world, machine: a, config: {{fidelity: fast, robot_host: 127.0.0.2}}}}
          - name: arm
            kind: arm
            backend: franky
            machine: a
            config: {{host: 127.0.0.2, dynamics_factor: 0.5, gripper_speed: 0.1, realtime: ignore}}
          - {{name: adder, kind: adder, machine: b, identity: fusion}}
    """))
    rec = tmp_path / "secured.mcap"
    logs = {k: open(tmp_path / f"{k}.log", "w+") for k in ("a", "b", "rec")}
    procs = [subprocess.Popen(in_ns(ns, "-m", "sculptbot", "up", str(launch), "--machine", m), cwd=ROOT,
                              stdout=logs[m], stderr=subprocess.STDOUT, text=True)
             for ns, m in ((NS_A, "a"), (NS_B, "b"))]
    recorder = subprocess.Popen(in_ns(NS_B, "-m", "sculptbot", "record", "-o", str(rec), "--robot", robot,
                                      "--mode", "client", "--connect", ROUTER, "--config", str(certs / "recorder.json5"),
                                      "--no-shm"), cwd=ROOT, stdout=logs["rec"], stderr=subprocess.STDOUT, text=True)
    try:
        probe = subprocess.run(in_ns(NS_B, "-c", PROBE, robot, ROUTER, str(certs)), cwd=ROOT, capture_output=True,
                               text=True, timeout=300)
        lines = probe.stdout.splitlines()
        assert probe.returncode == 0, probe.stdout + probe.stderr
        assert lines[:2] == ["refused tls SessionOpenError", "refused tcp SessionOpenError"], lines   # no certificate, no session
        assert "sum 5.5" in lines and "camera grasp denied" in lines and "client grasp executed" in lines, lines
    finally:
        recorder.send_signal(signal.SIGINT)
        recorder.wait(60)
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs + [recorder]:
            if p.poll() is None:
                p.wait(60)
            stop(p)
        text = {}
        for k, log in logs.items():
            log.seek(0)
            text[k] = log.read()
            log.close()
    # The arm never saw the camera's query: every grasp request it traced is the client's (the first ones
    # may be answered with an error while the arm's link to the robot starts), and the last one ran.
    who = dict(line.split() for line in lines if line.startswith(("client ", "camera ")) and "grasp" not in line)
    traces = [decode(r.payload) for r in iter_messages(str(rec), ["_trace/arm/grasp"])]
    assert {t.request_source for t in traces if t.role == "request"} == {who["client"]}, (traces, text)
    served = [t for t in traces if t.role != "failed"]   # "failed": a querier's own trace of a query no one answered
    assert who["camera"] != who["client"] and served[-1].role == "reply", traces
    assert {t.request_source for t in traces if t.role == "failed"} <= {who["camera"]}, traces   # the denied one
    # The recording made over the secured link re-executes exactly.
    assert cli.main(["replay", str(rec), "--check", "adder"]) == 0, text


def _launch(tmp_path, body: str):
    from sculptbot.runtime.launch import load_launch
    path = tmp_path / "cell.yaml"
    path.write_text(textwrap.dedent(body))
    return load_launch(str(path))


def test_a_secured_launch_file_makes_every_process_a_tls_client_and_checks_what_it_needs(tmp_path, capsys):
    from sculptbot.runtime.launch import LaunchError, plan
    from sculptbot.runtime.security import acl_config
    with pytest.raises(LaunchError, match=r"cell.yaml:2: security.certs: .*holds no ca.pem: make it with"):
        _launch(tmp_path, """
            security: {certs: nowhere}
        """)
    assert cli.main(["certs", "init", str(tmp_path / "certs")]) == 0
    refused(capsys, "ca.pem exists", ["certs", "init", str(tmp_path / "certs")])   # a second CA would orphan the first's
    with pytest.raises(LaunchError, match=r"router: with security every link is TLS: .*tcp/127.0.0.1:7447"):
        _launch(tmp_path, """
            security: {certs: certs}
            router: {listen: [tcp/127.0.0.1:7447]}
        """)
    with pytest.raises(LaunchError, match=r"cell.yaml:5: ticker: with security it needs an identity"):
        _launch(tmp_path, """
            security: {certs: certs}
            router: {listen: [tls/127.0.0.1:7447]}
            services:
              - {name: ticker, kind: ticker}
        """)
    doc = _launch(tmp_path, """
        security: {certs: certs}
        router: {listen: [tls/0.0.0.0:7447]}
        services:
          - {name: cam0, kind: camera, backend: sim}
          - {name: ticker, kind: ticker, identity: planner}
    """)
    entries = {e.name: e.cmd for e in plan(doc)}
    assert entries["router"][-2:] == ["--config", str(tmp_path / "certs" / "router.json5")]
    for name, identity in (("cam0", "camera"), ("ticker", "planner"), ("custodian", "custodian")):
        cmd = " ".join(entries[name])
        assert "--mode client --connect tls/127.0.0.1:7447" in cmd and "--listen" not in cmd, cmd
        assert f"--config {tmp_path / 'certs' / identity}.json5" in cmd, cmd
    os.remove(tmp_path / "certs" / "router.json5")   # the router's own config is checked too, before anything starts
    with pytest.raises(LaunchError, match=r"router \(machine any\): .*router.json5 is missing: identity 'router'"):
        _launch(tmp_path, """
            security: {certs: certs}
            router: {listen: [tls/0.0.0.0:7447]}
            services:
              - {name: cam0, kind: camera, backend: sim}
        """)
    rules = {p["subjects"][0]: p["rules"] for p in acl_config()["policies"]}
    assert "planner" not in sum((p["subjects"] for p in acl_config()["policies"]), [])   # the planner commands
    assert rules["camera"] == ["camera-publishes-frames-only"]


def test_a_certs_folder_works_wherever_it_is_copied_and_says_what_is_missing(tmp_path, monkeypatch, capsys):
    """The README copies the certs folder to each machine: the configs `certs init` wrote must not depend on
    where it was made (they held absolute paths: a moved folder's router failed with zenoh's "Invalid TLS
    private key file: No such file or directory", naming no file), nor on the working directory."""
    import json
    import shutil

    import numpy as np

    from sculptbot.interfaces import Numbers, Total
    from sculptbot.runtime import security
    from sculptbot.runtime.bus import Bus, BusConfig, QueryError
    from sculptbot.runtime.launch import plan
    from tests.conftest import free_port
    made = tmp_path / "made" / "certs"
    assert cli.main(["certs", "init", str(made)]) == 0
    cell = tmp_path / "m2" / "cell"
    cell.mkdir(parents=True)
    shutil.move(str(made), str(cell / "certs"))   # copied to another machine, the original gone
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")     # zenoh would resolve a relative path against this
    certs = cell / "certs"
    assert not any(str(made) in p.read_text() for p in certs.glob("*.json5"))
    assert oct((certs / "arm.json5").stat().st_mode & 0o777) == "0o600"   # it holds the arm's key
    port = free_port()
    doc = _launch(cell, f"""
        robot: moved{os.getpid()}
        security: {{certs: certs}}
        router: {{listen: [tls/127.0.0.1:{port}]}}
        services:
          - {{name: cam0, kind: camera, backend: sim}}
    """)
    entries = {e.name: e.cmd for e in plan(doc)}
    assert all(security.check(str(certs), i) is None for i in ("router", "camera", "custodian", "client"))

    def bus(mode: str, config: str) -> Bus:
        return Bus(BusConfig(robot=doc.robot, mode=mode, listen=[f"tls/127.0.0.1:{port}"],
                             connect=[f"tls/127.0.0.1:{port}"], config_file=config, shared_memory=False))

    ask = Numbers(values=np.array([2.0, 3.5]))
    with bus("router", entries["router"][-1]), bus("client", str(certs / "arm.json5")) as arm:
        arm.serve("arm/grasp", lambda n: Total(total=float(n.values.sum()), count=len(n.values)), Numbers)
        with bus("client", str(certs / "client.json5")) as client:   # mutual TLS from the moved folder
            assert client.query("arm/grasp", ask, Total, timeout=10).total == 5.5
        camera_config = entries["cam0"][entries["cam0"].index("--config") + 1]
        assert camera_config == str(certs / "camera.json5")
        with bus("client", camera_config) as camera:    # the router still knows who is who: denied
            with pytest.raises(QueryError):
                camera.query("arm/grasp", ask, Total, timeout=1.5)

    # What a config needs and lacks is named, with its identity, before zenoh starts (zenoh names no file).
    (certs / "fusion.json5").unlink()
    assert security.check(str(certs), "fusion") == (
        f"{certs}/fusion.json5 is missing: identity 'fusion' needs it (`sculptbot certs init` with --identities "
        "fusion, or `sculptbot certs refresh` where its .pem files are)")
    old = {"transport": {"link": {"tls": {"root_ca_certificate": str(made / "ca.pem"),
                                          "connect_private_key": str(made / "arm-key.pem")}}}}
    (certs / "arm.json5").write_text(json.dumps(old))   # as an older `certs init` wrote it
    assert f"names {made}/ca.pem (root_ca_certificate), which does not exist" in security.check(str(certs), "arm")
    assert cli.main(["certs", "refresh", str(certs)]) == 0
    assert security.check(str(certs), "arm") is None and security.check(str(certs), "fusion") is None
    (certs / "viewer-key.pem").unlink()
    refused(capsys, r"certs refresh: .*/viewer-key.pem is missing: identity 'viewer' needs it",
            ["certs", "refresh", str(certs)])
    with pytest.raises(security.MissingFile, match="router-key.pem is missing: identity 'router'"):
        (certs / "router-key.pem").unlink()
        security.router_config(str(certs))


def test_a_config_whose_certificate_would_be_refused_says_why_before_the_silent_wait(tmp_path, capsys):
    """zenoh waits a client's whole connect timeout (a minute) on a handshake the router refuses, then says
    "Timeout!"; what can be told on this machine is said at once, naming the file: another identity's key,
    a certificate of another CA, an expired one, a file that is not there."""
    import base64
    import json

    from sculptbot.runtime import security
    for folder in ("a", "b"):
        assert cli.main(["certs", "init", str(tmp_path / folder), "--identities", "client", "camera"]) == 0
    a, b = tmp_path / "a", tmp_path / "b"
    good = json.loads((a / "client.json5").read_text())
    assert security.config_problem(str(a / "client.json5")) is None

    def variant(name: str, **tls) -> str:
        conf = json.loads(json.dumps(good))
        conf["transport"]["link"]["tls"].update(tls)
        (tmp_path / name).write_text(json.dumps(conf))
        return str(tmp_path / name)

    inline = lambda path: base64.b64encode(path.read_bytes()).decode()
    expired, expired_key = expired_certificate(a, "client")
    pem = lambda data: base64.b64encode(data).decode()
    cases = {
        variant("other-key.json5", connect_private_key_base64=inline(a / "camera-key.pem")): "is not the key of its connect",
        variant("other-ca.json5", root_ca_certificate_base64=inline(b / "ca.pem")): "was not signed by its root_ca",
        variant("expired.json5", connect_certificate_base64=pem(expired),
                connect_private_key_base64=pem(expired_key)): "expired on",
        variant("gone.json5", connect_private_key=str(tmp_path / "nowhere-key.pem"),
                connect_private_key_base64=""): "nowhere-key.pem (connect_private_key), which does not exist",
    }
    bundle = variant("bundle.json5", root_ca_certificate_base64=base64.b64encode(
        (b / "ca.pem").read_bytes() + (a / "ca.pem").read_bytes()).decode())
    assert security.config_problem(bundle) is None   # the issuing CA second in a bundle of roots: fine
    for path, why in cases.items():
        assert why in security.config_problem(path), path
        line = refused(capsys, "sculptbot status: error: --config ", ["status", "--mode", "client", "--connect",
                                                                       "tls/127.0.0.1:1", "--config", path])
        assert path in line and why in line


def test_a_router_that_refuses_the_handshake_fails_the_open_in_seconds_saying_why(tmp_path):
    """Certificates from two certs folders: each config is sound on its own machine (config_problem finds
    nothing), and zenoh's client waits its whole connect timeout (a minute), then says "Timeout". One TLS
    handshake of our own, made when the open has not returned after TLS_PROBE_AFTER_S, tells the two sides
    of the refusal apart: the client not trusting the router's certificate, and the router not trusting the
    client's."""
    import base64
    import json
    import time

    from sculptbot.runtime import security
    from sculptbot.runtime.bus import Bus, BusConfig
    from sculptbot.runtime.session import SessionOpenError
    from tests.conftest import free_port
    for folder in ("a", "b"):
        assert cli.main(["certs", "init", str(tmp_path / folder), "--identities", "client"]) == 0
    a, b = tmp_path / "a", tmp_path / "b"
    trusting_both = json.loads((b / "client.json5").read_text())   # b's certificate, and a's CA among its roots
    trusting_both["transport"]["link"]["tls"]["root_ca_certificate_base64"] = base64.b64encode(
        (a / "ca.pem").read_bytes() + (b / "ca.pem").read_bytes()).decode()
    (tmp_path / "both.json5").write_text(json.dumps(trusting_both))
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"

    def bus(mode: str, config) -> Bus:
        return Bus(BusConfig(robot=f"refused{os.getpid()}", mode=mode, listen=[endpoint], connect=[endpoint],
                             config_file=str(config), shared_memory=False))

    with bus("router", a / "router.json5"):
        with bus("client", a / "client.json5"):   # the same folder's: it opens, and the probe never runs
            pass
        for config, why in ((b / "client.json5", "has a certificate that this config's root CA did not sign"),
                            (tmp_path / "both.json5", "refused the handshake")):
            assert security.config_problem(str(config)) is None
            started = time.monotonic()
            with pytest.raises(SessionOpenError) as refusal:
                bus("client", config)
            assert time.monotonic() - started < security.CONNECT_TIMEOUT_MS / 1e3 / 3, refusal.value
            assert f"the router at {endpoint} {why}" in str(refusal.value), refusal.value
    # No router there any more: nothing to tell, and zenoh's own wait and message stand.
    assert security.handshake_problem(str(b / "client.json5"), [endpoint]) is None
