"""`sculptbot certs` and the secured links' checks (sculptbot/runtime/security.py) on bad input: an identity
added with --identities is denied the commands like the standard ones; `certs refresh` names the .pem file
that zenoh would refuse (and writes nothing); `certs init` overwrites no key; a private key others may read
is warned about; a typo'd identity lists the folder's; a router certificate not valid for the address
connected to says so (it was reported as another CA's)."""
from __future__ import annotations

import logging
import os
import shutil

import numpy as np
import pytest

from sculptbot.apps import cli
from sculptbot.runtime import security
from tests.conftest import free_port, refused
from tests.test_secured import expired_certificate


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """One certs folder with an added identity `tool`, copied by the tests that spoil it."""
    folder = tmp_path_factory.mktemp("made") / "certs"
    assert cli.main(["certs", "init", str(folder), "--identities", "tool"]) == 0
    return folder


def copy(made, tmp_path):
    shutil.copytree(made, tmp_path / "certs")
    return tmp_path / "certs"


def test_an_added_identity_and_the_routers_own_are_denied_the_commands(made):
    """Zenoh allows what no rule denies: an identity outside the rules' subjects (one made with --identities,
    or a client holding the router's certificate) could query arm/grasp, which only the planner and the
    client may."""
    from sculptbot.interfaces import Numbers, Total
    from sculptbot.runtime.bus import Bus, BusConfig, QueryError
    from tests.conftest import wait_until
    acl = security.acl_config(security.folder_identities(str(made)))
    denied = next(p["subjects"] for p in acl["policies"] if p["rules"] == ["commands"])
    assert {"tool", "router", "camera", "viewer"} <= set(denied) and not {"planner", "client"} & set(denied)
    endpoint = f"tls/127.0.0.1:{free_port()}"

    def bus(mode: str, identity: str) -> Bus:
        return Bus(BusConfig(robot=f"audit{os.getpid()}", mode=mode, listen=[endpoint], connect=[endpoint],
                             config_file=str(made / f"{identity}.json5"), shared_memory=False))

    ask = Numbers(values=np.array([2.0, 3.5]))
    with bus("router", "router"), bus("client", "arm") as arm:
        arm.serve("arm/grasp", lambda n: Total(total=float(n.values.sum()), count=len(n.values)), Numbers)
        with bus("client", "client") as client:
            def answered():
                try:
                    return client.query("arm/grasp", ask, Total, timeout=2).total == 5.5
                except QueryError:
                    return False
            wait_until(answered, 30, "the client's grasp to be answered")
        for identity in ("tool", "router"):
            with bus("client", identity) as other:
                with pytest.raises(QueryError, match="no reply"):
                    other.query("arm/grasp", ask, Total, timeout=1.5)


def test_refresh_names_the_pem_file_zenoh_would_refuse_and_writes_nothing(made, tmp_path, tmp_path_factory, capsys):
    """It inlined whatever the .pem files held and said "rewrote 12 zenoh configs"; the problem showed only
    at `up`, naming the .json5 and not the file to replace."""
    certs = copy(made, tmp_path)
    other = tmp_path_factory.mktemp("other") / "certs"
    assert cli.main(["certs", "init", str(other)]) == 0
    before = (certs / "planner.json5").read_bytes()
    cert, key = expired_certificate(certs, "planner")
    spoilt = {
        "planner.pem": (b"not a certificate\n", f"{certs}/planner.pem is not a PEM certificate"),
        "planner-key.pem": ((certs / "camera-key.pem").read_bytes(),
                            f"{certs}/planner-key.pem is not the key of {certs}/planner.pem"),
        "ca.pem": ((other / "ca.pem").read_bytes(), f"{certs}/arm.pem was not signed by {certs}/ca.pem"),   # the first
    }
    for file, (data, why) in spoilt.items():
        good = (certs / file).read_bytes()
        (certs / file).write_bytes(data)
        line = refused(capsys, r"^sculptbot certs refresh: error: ", ["certs", "refresh", str(certs)])
        assert why in line, line
        (certs / file).write_bytes(good)
    (certs / "planner.pem").write_bytes(cert)
    (certs / "planner-key.pem").write_bytes(key)
    line = refused(capsys, r"^sculptbot certs refresh: error: ", ["certs", "refresh", str(certs)])
    assert f"{certs}/planner.pem expired on " in line, line
    assert (certs / "planner.json5").read_bytes() == before   # nothing was written
    assert security.check(str(certs), "planner") is None      # the old config still serves


def test_init_overwrites_no_key_and_says_when_the_folder_is_a_file(made, tmp_path, capsys):
    folder = tmp_path / "partial"
    folder.mkdir()
    shutil.copy(made / "client-key.pem", folder)   # its ca.pem removed, or keys gathered from elsewhere
    key = (folder / "client-key.pem").read_bytes()
    refused(capsys, r"certs init: error: .*partial already holds client-key.pem: `certs init` would overwrite",
            ["certs", "init", str(folder)])
    assert (folder / "client-key.pem").read_bytes() == key and not (folder / "ca.pem").exists()
    (tmp_path / "afile").write_text("")
    refused(capsys, r"certs init: error: .*afile is a file, not a folder", ["certs", "init", str(tmp_path / "afile")])
    refused(capsys, r"certs init: error: .*ca.pem exists", ["certs", "init", str(made)])


def test_a_private_key_others_may_read_is_warned_about(made, tmp_path, caplog):
    certs = copy(made, tmp_path)
    with caplog.at_level(logging.WARNING, logger="sculptbot.security"):
        assert security.config_problem(str(certs / "router.json5")) is None
        assert cli.main(["certs", "refresh", str(certs)]) == 0
    assert not caplog.records   # `certs init` made them 0600
    os.chmod(certs / "client.json5", 0o644)
    os.chmod(certs / "viewer-key.pem", 0o640)
    with caplog.at_level(logging.WARNING, logger="sculptbot.security"):
        assert security.config_problem(str(certs / "client.json5")) is None   # a warning, not a refusal
        warned = [r.getMessage() for r in caplog.records]
        assert len(warned) == 1 and f"{certs}/client.json5 holds a private key and others may read it (mode 644)" \
            in warned[0], warned
        caplog.clear()
        assert cli.main(["certs", "refresh", str(certs)]) == 0
    assert [r.getMessage() for r in caplog.records if "viewer-key.pem" in r.getMessage()], caplog.records
    assert oct((certs / "client.json5").stat().st_mode & 0o777) == "0o600"   # refresh rewrote it private


def test_an_identity_the_folder_lacks_lists_those_it_has(made):
    problem = security.check(str(made), "planer")
    assert "has no identity 'planer' (it has arm, camera, client," in problem and "tool" in problem, problem


def test_a_router_certificate_not_valid_for_the_address_connected_to_says_so(made):
    """A router on 127.0.0.2, which its certificates do not list: reported as "a certificate that this
    config's root CA did not sign" (only host names, not IP addresses, were told apart)."""
    from sculptbot.runtime.bus import Bus, BusConfig
    from sculptbot.runtime.session import SessionOpenError
    endpoint = f"tls/127.0.0.2:{free_port()}"

    def bus(mode: str, identity: str) -> Bus:
        return Bus(BusConfig(robot=f"audit{os.getpid()}", mode=mode, listen=[endpoint], connect=[endpoint],
                             config_file=str(made / f"{identity}.json5"), shared_memory=False))

    with bus("router", "router"):
        with pytest.raises(SessionOpenError, match=r"has a certificate that is not valid for 127.0.0.2"):
            bus("client", "client")


def test_a_plain_tcp_connect_to_a_tls_router_is_named_not_waited_out(made):
    """`--connect tcp/H:P` beside a certs folder's config, to a router that speaks TLS on that port: zenoh
    waits its minute and says "Timeout"; the open says what is wrong after TLS_PROBE_AFTER_S."""
    import time

    from sculptbot.runtime.bus import Bus, BusConfig
    from sculptbot.runtime.session import SessionOpenError
    port = free_port()
    router = Bus(BusConfig(robot=f"audit{os.getpid()}", mode="router", listen=[f"tls/127.0.0.1:{port}"],
                           config_file=str(made / "router.json5"), shared_memory=False))
    with router:
        t0 = time.monotonic()
        with pytest.raises(SessionOpenError, match=rf"the router at tcp/127.0.0.1:{port} speaks TLS, and this "
                                                   rf"session connects there with plain TCP: --connect "
                                                   rf"tls/127.0.0.1:{port}"):
            Bus(BusConfig(robot=f"audit{os.getpid()}", mode="client", connect=[f"tcp/127.0.0.1:{port}"],
                          config_file=str(made / "client.json5"), shared_memory=False))
        assert time.monotonic() - t0 < 30   # not zenoh's minute
