"""Secured links: a certificate authority, one certificate per identity, and the zenoh configs that use them.

`sculptbot certs init DIR --machines vision-pc=10.0.0.2 arm-pc=10.0.0.3` (sculptbot/apps/commands/certs.py)
makes, with the `cryptography` package:

- `ca.pem` / `ca-key.pem`: the authority (keep the key off the cell's machines: whoever holds it can mint
  identities);
- per identity (IDENTITIES, and any `--identities` added), `<name>.pem` / `<name>-key.pem`: an ECDSA P-256
  certificate with common name = the identity, valid for the machines' names and addresses, localhost and
  127.0.0.1 (every certificate may serve as the router's);
- per identity, `<name>.json5`: the zenoh config of a client with that identity (mutual TLS to the router);
  `router.json5`: the router's (mutual TLS on its listen endpoints, and the access-control rules below).
  They hold the CA certificate and the identity's certificate and key inline (zenoh's `*_base64` TLS
  settings), not paths: zenoh would resolve a path against each process's working directory, and an absolute
  one breaks once the folder is copied to another machine or path. So a config is as private as its key
  (mode 0600), and the folder works wherever it is copied. `sculptbot certs refresh DIR` (write_configs)
  rewrites them from the .pem files (after replacing a certificate, or for a folder made before configs were
  inline); check() says what in an identity's config would stop zenoh, before zenoh is started.

Access control (zenoh's own, enforced by the router on what it receives; every service of a secured cell is a
client of the router, so nothing bypasses it). Zenoh lets everything through by default, and these denials,
matched by certificate common name, say who may not do what:

- queries to `arm/grasp` and the world's commands (reset, squeeze, snapshots, calibration object): only the
  `planner` and `client` identities (the sculpt client, `sculptbot sculpt`, the experiments) may, not the
  others, nor one added with `--identities` (every identity of the folder is a subject of this rule);
- a `camera` may publish nothing but camera topics and the runtime's own (heartbeats, service info, traces);
- a `viewer` or `recorder` may only subscribe: no puts on the cell's topics, no queries to the arm, world or
  planner (reading the fusion's camera poses and the model's predictions stays allowed: they change nothing).

A peer without a certificate from the CA does not get a TLS session with the router at all.
"""
from __future__ import annotations

import base64
import datetime
import ipaddress
import json
import logging
import os

log = logging.getLogger("sculptbot.security")

IDENTITIES = ("router", "client", "planner", "arm", "camera", "fusion", "model", "world", "viewer", "recorder",
              "custodian")
COMMANDERS = ("planner", "client")
OBSERVERS = ("viewer", "recorder")
# The service kind -> its identity (a launch file's entry may name another with `identity:`).
KIND_IDENTITY = {"arm": "arm", "camera": "camera", "fusion": "fusion", "model": "model", "planner": "planner",
                 "world": "world", "viewer": "viewer", "custodian": "custodian"}
COMMANDS = ("arm/grasp", "world/reset", "world/squeeze", "world/snapshot/save", "world/snapshot/restore",
            "world/calibration_object/place", "world/calibration_object/remove")
CELL_TOPICS = ("camera", "arm", "fusion", "planner", "model", "world")
VALID_DAYS = 3650


def _ns(key: str) -> str:
    return f"sculptbot/*/{key}"


def acl_config(identities: tuple[str, ...] = IDENTITIES) -> dict:
    """The router's access_control section (see the module docstring) for a folder of these identities. Zenoh
    allows what no rule denies, so every identity but the commanders is denied the commands: one left out of
    the subjects (an `--identities` one, or the router's own certificate in a client) could grasp."""
    identities = tuple(dict.fromkeys(IDENTITIES + tuple(identities)))
    others = [i for i in identities if i not in COMMANDERS]
    everywhere_but_camera = [_ns(f"{t}/**") for t in CELL_TOPICS if t != "camera"]
    rules = [
        {"id": "commands", "permission": "deny", "flows": ["ingress"], "messages": ["query"],
         "key_exprs": [_ns(c) for c in COMMANDS]},
        {"id": "camera-publishes-frames-only", "permission": "deny", "flows": ["ingress"],
         "messages": ["put", "delete"], "key_exprs": everywhere_but_camera + [_ns("camera/trigger")]},
        {"id": "observers-only-subscribe", "permission": "deny", "flows": ["ingress"],
         "messages": ["put", "delete"], "key_exprs": [_ns(f"{t}/**") for t in CELL_TOPICS]},
        {"id": "observers-do-not-command", "permission": "deny", "flows": ["ingress"], "messages": ["query"],
         "key_exprs": [_ns("arm/**"), _ns("world/**"), _ns("planner/**")]},
    ]
    subjects = [{"id": name, "cert_common_names": [name]} for name in identities]
    policies = [{"rules": ["commands"], "subjects": others},
                {"rules": ["camera-publishes-frames-only"], "subjects": ["camera"]},
                {"rules": ["observers-only-subscribe", "observers-do-not-command"], "subjects": list(OBSERVERS)}]
    return {"enabled": True, "default_permission": "allow", "rules": rules, "subjects": subjects,
            "policies": policies}


class MissingFile(FileNotFoundError):
    """A certificate or key file an identity's zenoh config needs is not in the certs folder."""


class BadFile(ValueError):
    """A certificate or key file of the certs folder that zenoh or the router would refuse."""


def _inline(folder: str, file: str, name: str) -> str:
    path = os.path.join(folder, file)
    try:
        with open(path, "rb") as f:
            return base64.b64encode(f.read()).decode()
    except FileNotFoundError:
        raise MissingFile(f"{path} is missing: identity {name!r} needs it (copy the whole certs folder, or "
                          f"`sculptbot certs init` with --identities {name} in a new one)") from None


def _tls(folder: str, name: str, listen: bool) -> dict:
    """The TLS settings of identity `name`, with the files' contents inline (see the module docstring)."""
    cert, key = _inline(folder, f"{name}.pem", name), _inline(folder, f"{name}-key.pem", name)
    tls = {"root_ca_certificate_base64": _inline(folder, "ca.pem", name), "enable_mtls": True,
           "verify_name_on_connect": True, "connect_certificate_base64": cert, "connect_private_key_base64": key}
    if listen:
        tls.update(listen_certificate_base64=cert, listen_private_key_base64=key)
    return tls


CONNECT_TIMEOUT_MS = 60_000


def client_config(folder: str, name: str) -> dict:
    # A client needs its router: it waits up to a minute for it (a router restarting, a cell starting up), then
    # fails with zenoh's "Unable to connect" (zenoh's default for clients is to fail at once).
    return {"transport": {"link": {"tls": _tls(folder, name, listen=False)}},
            "connect": {"timeout_ms": {"client": CONNECT_TIMEOUT_MS}}}


def router_config(folder: str) -> dict:
    return {"transport": {"link": {"tls": _tls(folder, "router", listen=True)}},
            "access_control": acl_config(folder_identities(folder))}


def folder_identities(folder: str) -> tuple[str, ...]:
    """The identities that have a certificate (`<name>.pem`) in the folder."""
    return tuple(sorted(f[:-4] for f in os.listdir(folder)
                        if f.endswith(".pem") and f != "ca.pem" and not f.endswith("-key.pem")))


def config_path(folder: str, name: str) -> str:
    """The zenoh config of identity `name` (the router's is router.json5)."""
    return os.path.join(folder, f"{name}.json5")


def write_configs(folder: str, identities: tuple[str, ...] | None = None) -> list[str]:
    """(Re)write `<name>.json5` of every identity (None: every `<name>.pem` in the folder but the CA's) and
    router.json5 (when router.pem is there) from the folder's .pem files. Returns the files written; raises
    MissingFile naming a file an identity needs that is not there, BadFile naming a .pem zenoh would refuse
    (check_pems), and then writes nothing."""
    if identities is None:
        identities = folder_identities(folder)
    configs = {name: router_config(folder) if name == "router" else client_config(folder, name)
               for name in identities}
    for name in identities:   # zenoh would only refuse them later, naming the config and not the .pem
        check_pems(folder, name)
    written = []
    for name, config in configs.items():
        path = config_path(folder, name)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)   # it holds the identity's key
        os.fchmod(fd, 0o600)   # also where an older, world-readable one is replaced
        with os.fdopen(fd, "w") as f:
            f.write(json.dumps(config, indent=2))
        written.append(path)
    return written


def check(folder: str, name: str) -> str | None:
    """What in identity `name`'s zenoh config (`<name>.json5`) would stop zenoh or its handshake, or None
    (config_problem)."""
    path = config_path(folder, name)
    if not os.path.isfile(path):
        known = [i for i in folder_identities(folder) if os.path.isfile(config_path(folder, i))]
        if known and not os.path.isfile(os.path.join(folder, f"{name}.pem")):   # a typo, or not made here
            return (f"{path} is missing: {folder} has no identity {name!r} (it has {', '.join(known)}; "
                    f"`sculptbot certs init` with --identities {name} makes a folder with it)")
        return (f"{path} is missing: identity {name!r} needs it (`sculptbot certs init` with --identities {name}, "
                "or `sculptbot certs refresh` where its .pem files are)")
    problem = config_problem(path)
    return None if problem is None else problem.replace(path, f"{path} (identity {name!r})", 1)


def _tls_section(path: str) -> dict:
    """The transport/link/tls settings of the zenoh config at `path`, the inline (secret) ones included: the
    section's listing leaves them out, so they are asked for by name. zenoh's error if it cannot read it."""
    import zenoh
    conf = zenoh.Config.from_file(path)
    tls = json.loads(conf.get_json("transport/link/tls")) or {}
    for setting in TLS_SETTINGS:
        tls[f"{setting}_base64"] = json.loads(conf.get_json(f"transport/link/tls/{setting}_base64"))
    return tls


def config_problem(path: str) -> str | None:
    """What in a zenoh config's TLS settings would stop zenoh, or make the router refuse the handshake after
    a silent wait, that can be told on this machine; None if nothing. zenoh itself says only "No such file",
    naming none, or nothing at all until a client's connect timeout (CONNECT_TIMEOUT_MS). Checked: the config
    readable; each certificate or key it names there (a relative path, as zenoh reads it, against the working
    directory) or holds inline; each certificate within its validity period, its key the certificate's, and
    signed by the config's own root CA. A private key that others may read (the config holding it inline,
    or the key file it names) is logged as a warning: whoever reads it can pose as that identity."""
    try:
        tls = _tls_section(path)
    except Exception as exc:   # zenoh's ZError on a config it cannot read
        return f"{path} is not a zenoh config zenoh can read: {str(exc).splitlines()[0]}"
    key_files = set()
    try:
        ca = _pem(tls, "root_ca_certificate", path)
        for side in ("connect", "listen"):
            cert, key = _pem(tls, f"{side}_certificate", path), _pem(tls, f"{side}_private_key", path)
            if cert is not None:
                _check_certificate(cert, key, ca, f"{path}: ", f"its {side} certificate",
                                   f"its {side}_private_key", "its root_ca_certificate")
            if key is not None:
                key_files.add(path if tls.get(f"{side}_private_key_base64") else tls[f"{side}_private_key"])
    except _Problem as p:
        return str(p)
    for file in sorted(key_files):
        _warn_if_exposed(file)
    return None


def check_pems(folder: str, name: str) -> None:
    """BadFile naming what in identity `name`'s `<name>.pem` / `<name>-key.pem` (against the folder's ca.pem)
    the handshake would refuse, as config_problem checks a config; MissingFile if one is not there."""
    files = [os.path.join(folder, f) for f in (f"{name}.pem", f"{name}-key.pem", "ca.pem")]
    data = []
    for file in files:
        try:
            with open(file, "rb") as f:
                data.append(f.read())
        except FileNotFoundError:
            raise MissingFile(f"{file} is missing: identity {name!r} needs it (copy the whole certs folder, or "
                              f"`sculptbot certs init` with --identities {name} in a new one)") from None
    try:
        _check_certificate(*data, "", *files)
    except _Problem as p:
        raise BadFile(str(p)) from None
    _warn_if_exposed(files[1])


def _warn_if_exposed(path: str) -> None:
    """A warning if the file holding a private key may be read by others than its owner (as ssh refuses)."""
    try:
        mode = os.stat(path).st_mode & 0o777
    except OSError:
        return
    if os.name == "posix" and mode & 0o077:
        log.warning("%s holds a private key and others may read it (mode %s): whoever can may pose as its "
                    "identity; chmod 600 %s", path, oct(mode)[2:], path)


def handshake_problem(path: str, endpoints: list[str], timeout_s: float = 3.0) -> str | None:
    """Why the routers at `endpoints` (tls/HOST:PORT) refuse a TLS handshake with the zenoh config at `path`,
    found by making one with Python's ssl module, or None (a handshake passed, or nothing answered: then
    there is nothing to tell yet). What config_problem cannot see from this machine is the router's side:
    a router whose certificates come from another certs folder, or not valid for the name connected to.
    zenoh says neither; its client waits out its connect timeout (CONNECT_TIMEOUT_MS) and says "Timeout"."""
    import socket
    import ssl
    import tempfile
    try:
        tls = _tls_section(path)
        ca, cert, key = (_pem(tls, s, path) for s in ("root_ca_certificate", "connect_certificate",
                                                       "connect_private_key"))
    except Exception:   # config_problem says what is wrong with the file itself
        return None
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    context.check_hostname = tls.get("verify_name_on_connect", True) is not False
    if ca is not None:
        context.load_verify_locations(cadata=ca.decode())
    if cert is not None and key is not None:
        with tempfile.TemporaryDirectory() as private:   # ssl loads a certificate chain from files only
            files = []
            for name, data in (("cert.pem", cert), ("key.pem", key)):
                files.append(os.path.join(private, name))
                fd = os.open(files[-1], os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
                with os.fdopen(fd, "wb") as f:
                    f.write(data)
            context.load_cert_chain(*files)
    for endpoint in endpoints:
        host, _, port = endpoint.split("/", 1)[1].split("#")[0].rpartition(":")
        host = host.strip("[]")
        try:
            with socket.create_connection((host, int(port)), timeout=timeout_s) as raw:
                with context.wrap_socket(raw, server_hostname=host) as secured:
                    # TLS 1.3 checks the client's certificate after the client's side of the handshake is
                    # done: a refusal arrives as an alert on the first read. A router that accepted says nothing.
                    secured.settimeout(min(timeout_s, 1.0))
                    try:
                        secured.recv(1)
                    except TimeoutError:
                        pass
        except ssl.SSLCertVerificationError as exc:
            return f"the router at {endpoint} {_refusal(exc, host)}"
        except ssl.SSLError as exc:   # the router's alert: it did not accept this config's certificate
            return (f"the router at {endpoint} refused the handshake ({exc.reason or exc}): its root CA did not "
                    f"sign {path}'s certificate, or the router wants one and it has none")
        except (OSError, ValueError):   # refused, unreachable, not a port: zenoh's own wait and message say so
            continue
    return None


def plain_endpoint_speaks_tls(endpoints: list[str], timeout_s: float = 3.0) -> str | None:
    """The first of `endpoints` (tcp/HOST:PORT) where a TLS listener answers a TLS client hello, or None: a
    client connecting there with plain TCP (a `tcp/` --connect beside a TLS config) gets no session, and
    zenoh says only "Timeout" after its minute of waiting."""
    import socket
    import ssl
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    context.check_hostname, context.verify_mode = False, ssl.CERT_NONE   # only: does it speak TLS at all?
    for endpoint in endpoints:
        host, _, port = endpoint.split("/", 1)[1].split("#")[0].split("?")[0].rpartition(":")
        host = host.strip("[]")
        try:
            with socket.create_connection((host, int(port)), timeout=timeout_s) as raw:
                with context.wrap_socket(raw, server_hostname=host):
                    return endpoint   # a server hello came back: TLS is spoken there
        except ssl.SSLError as exc:
            # A TLS router that wants our certificate may end the handshake with an alert: still TLS.
            if "ALERT" in str(exc).upper() or "CERTIFICATE" in str(exc).upper():
                return endpoint
        except (OSError, ValueError):   # a plain zenoh listener (no hello back), refused, unreachable
            continue
    return None


def _refusal(exc, host: str) -> str:
    """What a failed verification of the router's certificate means, in the certs folders' words."""
    code = getattr(exc, "verify_code", None)
    why = exc.verify_message or str(exc)
    if code in (62, 64):   # X509_V_ERR_HOSTNAME_MISMATCH, X509_V_ERR_IP_ADDRESS_MISMATCH
        return (f"has a certificate that is not valid for {host} ({why}): make the certs folder with `sculptbot "
                f"certs init --machines NAME={host}`, or connect by a name or address it lists")
    if code in (9, 10):   # not yet valid, expired
        return f"has a certificate this machine will not accept now ({why}): is either machine's clock wrong?"
    return (f"has a certificate that this config's root CA did not sign ({why}): the router and this process "
            "use certificates from two different certs folders (`sculptbot certs init` makes a new CA each "
            "time); give every machine a copy of the same folder")


TLS_SETTINGS = ("root_ca_certificate", "connect_certificate", "connect_private_key", "listen_certificate",
                "listen_private_key")


class _Problem(Exception):
    pass


def _pem(tls: dict, setting: str, path: str) -> bytes | None:
    """The PEM bytes of `setting` (inline as `<setting>_base64`, or the file it names), or None if unset."""
    if tls.get(f"{setting}_base64"):
        try:
            return base64.b64decode(tls[f"{setting}_base64"], validate=True)
        except ValueError:
            raise _Problem(f"{path}: {setting}_base64 is not base64") from None
    file = tls.get(setting)
    if not file:
        return None
    if not os.path.isfile(file):
        raise _Problem(f"{path} names {file} ({setting}), which does not exist here: a certs folder made "
                       "elsewhere or moved? `sculptbot certs refresh FOLDER` rewrites its configs with the "
                       "certificates inline")
    with open(file, "rb") as f:
        return f.read()


def _check_certificate(cert_pem: bytes, key_pem: bytes | None, ca_pem: bytes | None, where: str, cert_name: str,
                       key_name: str, ca_name: str) -> None:
    """_Problem if the certificate is not PEM, out of its validity period, without its key, or not signed by
    the CA; `where` starts each message, the names say which certificate, key and CA (setting or file)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization
    try:
        chain = x509.load_pem_x509_certificates(cert_pem)   # the certificate, and any intermediates after it
    except ValueError:
        raise _Problem(f"{where}{cert_name} is not a PEM certificate") from None
    cert = chain[0]
    now = datetime.datetime.now(datetime.timezone.utc)
    if now > cert.not_valid_after_utc:
        raise _Problem(f"{where}{cert_name} expired on {cert.not_valid_after_utc:%Y-%m-%d %H:%M} UTC: "
                       "the router refuses it (`sculptbot certs init` makes new ones)")
    if now < cert.not_valid_before_utc:
        raise _Problem(f"{where}{cert_name} is valid only from {cert.not_valid_before_utc:%Y-%m-%d %H:%M} "
                       "UTC: is this machine's clock right?")
    if key_pem is None:
        raise _Problem(f"{where}{cert_name} is there without its key ({key_name})")
    try:
        key = serialization.load_pem_private_key(key_pem, password=None)
    except (ValueError, TypeError):
        raise _Problem(f"{where}{key_name} is not an unencrypted PEM private key") from None
    raw = lambda k: k.public_bytes(serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)
    if raw(key.public_key()) != raw(cert.public_key()):
        raise _Problem(f"{where}{key_name} is not the key of {cert_name} (another identity's?): the handshake "
                       "would fail")
    if ca_pem is not None:
        try:
            issuers = x509.load_pem_x509_certificates(ca_pem) + chain[1:]   # a bundle of roots, the intermediates
        except ValueError:
            raise _Problem(f"{where}{ca_name} is not a PEM certificate") from None
        if not any(_issued_by(cert, issuer) for issuer in issuers):
            raise _Problem(f"{where}{cert_name} was not signed by {ca_name} (nor by an intermediate in its "
                           "certificate file): certificates from two certs folders mixed?")


def _issued_by(cert, issuer) -> bool:
    try:
        cert.verify_directly_issued_by(issuer)
        return True
    except Exception:   # another issuer's name (ValueError), signature (InvalidSignature) or kind of key
        return False


def init(folder: str, machines: dict[str, list[str]], identities: tuple[str, ...] = IDENTITIES) -> list[str]:
    """Write the CA, every identity's certificate, key and client config, and router.json5 (write_configs; the
    router's identity is always made, as the router.json5 it serves with needs it). machines: name ->
    its addresses (hostnames or IPs), all put in every certificate. Returns the files written. Refuses to
    overwrite an existing CA (that would orphan every certificate it signed)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    identities = tuple(dict.fromkeys(identities + ("router",)))
    if os.path.exists(folder) and not os.path.isdir(folder):
        raise NotADirectoryError(f"{folder} is a file, not a folder for the certificates")
    os.makedirs(folder, exist_ok=True)
    if os.path.exists(os.path.join(folder, "ca.pem")):
        raise FileExistsError(f"{folder}/ca.pem exists: a new CA would orphan the certificates it signed "
                              "(use another folder, or delete the old one first)")
    files = ["ca-key.pem"] + [f for name in identities for f in (f"{name}.pem", f"{name}-key.pem", f"{name}.json5")]
    there = [f for f in files if os.path.exists(os.path.join(folder, f))]
    if there:   # keys of another CA, or of a folder whose ca.pem was removed: not overwritten unasked
        raise FileExistsError(f"{folder} already holds {', '.join(there)}: `certs init` would overwrite them "
                              "(use another folder, or delete them first)")
    now = datetime.datetime.now(datetime.timezone.utc)
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=VALID_DAYS)

    def key():
        return ec.generate_private_key(ec.SECP256R1())

    def write(name: str, data: bytes, private: bool = False) -> str:
        path = os.path.join(folder, name)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if private else 0o644)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        return path

    def pem_key(k) -> bytes:
        return k.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                               serialization.NoEncryption())

    ca_key = key()
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "sculptbot cell CA")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False, data_encipherment=False,
                                       key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    written = [write("ca.pem", ca.public_bytes(serialization.Encoding.PEM)), write("ca-key.pem", pem_key(ca_key), True)]
    alt = [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
    for machine, addresses in machines.items():
        alt.append(x509.DNSName(machine))
        for a in addresses:
            try:
                alt.append(x509.IPAddress(ipaddress.ip_address(a)))
            except ValueError:
                alt.append(x509.DNSName(a))
    for name in identities:
        k = key()
        cert = (x509.CertificateBuilder()
                .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
                .issuer_name(ca_name).public_key(k.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(start).not_valid_after(end)
                .add_extension(x509.SubjectAlternativeName(alt), critical=False)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.ExtendedKeyUsage([x509.oid.ExtendedKeyUsageOID.SERVER_AUTH,
                                                      x509.oid.ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .sign(ca_key, hashes.SHA256()))
        written += [write(f"{name}.pem", cert.public_bytes(serialization.Encoding.PEM)),
                    write(f"{name}-key.pem", pem_key(k), True)]
    return written + write_configs(folder, identities)
