"""`sculptbot certs init DIR --machines NAME=ADDRESS,...`: the CA, certificates and zenoh configs of a secured
cell (sculptbot/runtime/security.py). A launch file with `security: {certs: DIR}` uses them. The configs hold the
certificates inline, so the folder works wherever it is copied; `sculptbot certs refresh DIR` rewrites them from
the folder's .pem files."""
from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("certs", help="certificates for secured links (mutual TLS and access control)")
    csub = p.add_subparsers(dest="what", required=True, metavar="WHAT")
    i = csub.add_parser("init", help="make a CA, one certificate per identity, and their zenoh configs")
    i.add_argument("folder")
    i.add_argument("--machines", nargs="+", default=[], metavar="NAME[=ADDRESS,...]",
                   help="the cell's machines: their names and addresses go in every certificate (the router "
                        "may run on any of them), e.g. vision-pc=10.0.0.2 arm-pc=10.0.0.3")
    i.add_argument("--identities", nargs="+", default=[], metavar="NAME",
                   help="identities beyond the standard ones (router, client, planner, arm, camera, ...)")
    i.set_defaults(func=cmd_init)
    r = csub.add_parser("refresh", help="rewrite the zenoh configs (*.json5) from the folder's .pem files "
                                        "(after replacing a certificate, or for a folder from an older version)")
    r.add_argument("folder")
    r.set_defaults(func=cmd_refresh)


def _host_or_ip(text: str) -> bool:
    """An IPv4/IPv6 address, or a DNS host name (letters, digits, hyphens, dot-separated labels)."""
    import ipaddress
    import re
    try:
        ipaddress.ip_address(text)
        return True
    except ValueError:
        return bool(re.fullmatch(r"(?=.{1,253}$)([A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?\.?)+", text))


def cmd_init(args) -> int:
    import re

    from sculptbot.runtime import security
    machines = {}
    for m in args.machines:
        name, _, addresses = m.partition("=")
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
            raise ValueError(f"--machines {m!r}: a machine is NAME or NAME=ADDRESS[,ADDRESS...]")
        if name in machines:   # two addresses of one machine go in one entry, NAME=A,B
            raise ValueError(f"--machines names {name!r} twice; give its addresses once: {name}=ADDRESS,ADDRESS")
        machines[name] = [a for a in addresses.split(",") if a]
        for address in machines[name]:
            if not _host_or_ip(address):
                raise ValueError(f"--machines {m!r}: {address!r} is neither an IP address nor a host name")
    for ident in args.identities:
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", ident):
            raise ValueError(f"--identities {ident!r}: letters, digits, _ . - only (it is a file name)")
    identities = tuple(dict.fromkeys(security.IDENTITIES + tuple(args.identities)))
    try:
        written = security.init(args.folder, machines, identities)
    except (FileExistsError, NotADirectoryError) as exc:
        raise SystemExit(f"certs init: {exc}") from None
    print(f"certs init: wrote {len(written)} files to {args.folder}: ca.pem (keep ca-key.pem off the cell), "
          f"{len(identities)} identities ({', '.join(identities)}), router.json5 and one <identity>.json5 each.\n"
          f"In the launch file: `security: {{certs: {args.folder}}}` and a tls/ router endpoint; a client "
          f"(sculptbot sculpt, record, ...): --mode client --connect tls/HOST:7447 --config "
          f"{args.folder}/client.json5 (recorder.json5 for a recorder). Copy the whole folder to each machine "
          "(any path): the configs hold their certificates and keys inline.")
    return 0


def cmd_refresh(args) -> int:
    import os

    from sculptbot.runtime import security
    if not os.path.isfile(os.path.join(args.folder, "ca.pem")):
        raise SystemExit(f"certs refresh: {args.folder} holds no ca.pem (not a folder `sculptbot certs init` made)")
    try:
        written = security.write_configs(args.folder)
    except (security.MissingFile, security.BadFile) as exc:   # then it wrote nothing
        raise SystemExit(f"certs refresh: {exc}") from None
    print(f"certs refresh: rewrote {len(written)} zenoh configs in {args.folder}: "
          f"{', '.join(os.path.basename(w) for w in written)}")
    return 0
