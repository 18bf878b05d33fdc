"""`skycell credentials init DIR`: the files a secure swarm needs (protocol/security.py).

    DIR/ca.pem            the swarm's CA certificate (public; every member needs it)
    DIR/ca.key            the CA's private key (keep it off the swarm's hosts; only to make
                          more certificates)
    DIR/hub.pem, hub.key  the hub's certificate (common name "hub") and private key
    DIR/agent-J.pem, .key agent J's (common name "agent-J"), J = 0 .. N-1

Keys are ECDSA P-256, certificates X.509 v3 signed by the CA with SHA-256, made with the
`cryptography` library; private keys are written 0600. The CA's subject says how many agents
the swarm has (``agents=N``): every agent's access control names each other agent, and an
agent learns N from the CA certificate it already holds. Every certificate is good for client
and server use (a peer both listens and connects) and names ``localhost``, ``127.0.0.1`` and
any ``--host`` given, though the swarm's sessions identify members by common name, not by
host name.

`skycell up` makes a fresh set in a temporary folder for every run (`make_temporary`), so its
default swarm is secure with no step of the user's.

`skycell credentials revoke DIR agent-J` revokes agent J's certificate (stolen, or re-issued
and the old one still about): Zenoh 1.10.2 checks no revocation list (eclipse-zenoh/zenoh#2749)
and its access control matches certificates by common name, so instead the member gets a new
generation of its identity, a new key and a certificate named ``agent-J.gG`` (G one more than
before), written over DIR/agent-J.pem and .key, and every other member (the hub and each
agent) a new certificate for its same key whose subject records the generations in force
(``generations=J:G;...``). A hub started with its new one names only ``agent-J.gG`` in its
access control, and so does, in peer mode, every agent started with its new one: the old
certificate, though signed by the same CA and within its dates, opens a link but gets nothing
in or out. An agent still running on (or started with) its older certificate accepts
``agent-J.gG`` too (protocol/security.py `peer_names`), but cannot refuse the old name. The
hub itself, or the CA's key, is revoked by rotating the CA: `credentials init DIR --force`
(docs/ZENOH.md, "Revocation").
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from skycell.protocol.codec import MAX_AGENTS
from skycell.protocol.security import (
    HUB_NAME,
    CredentialError,
    Credentials,
    agent_id_of,
    agent_name,
    format_generations,
    generation_of,
)

CA_NAME = "skycell swarm CA"
MAX_DAYS = 3650  # ten years; `--agents` stops at MAX_AGENTS, the most UAVs a scenario has


def _write_key(key: Any, path: Path) -> None:
    from cryptography.hazmat.primitives import serialization

    data = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _san(hosts: Sequence[str]) -> Any:
    from cryptography import x509

    names: list[Any] = []
    for h in ["localhost", "127.0.0.1", *hosts]:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    return x509.SubjectAlternativeName(names)


def init(
    folder: str | Path,
    agents: int,
    days: int = 365,
    hosts: Sequence[str] = (),
    overwrite: bool = False,
) -> Path:
    """Writes the CA, the hub's and `agents` agents' keys and certificates into `folder`."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    if type(agents) is not int or not 1 <= agents <= MAX_AGENTS:  # a scenario's UAVs at most
        raise ValueError(f"--agents must be an int in 1..{MAX_AGENTS}, got {agents!r}")
    if type(days) is not int or not 1 <= days <= MAX_DAYS:
        raise ValueError(f"--days must be an int in 1..{MAX_DAYS}, got {days!r}")
    d = Path(folder)
    d.mkdir(parents=True, exist_ok=True)
    if (d / "ca.pem").exists() and not overwrite:
        raise FileExistsError(f"{d / 'ca.pem'} exists; give --force to replace the credentials")
    now = datetime.datetime.now(datetime.UTC)
    start, end = now - datetime.timedelta(hours=1), now + datetime.timedelta(days=days)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_subject = x509.Name(
        [
            x509.NameAttribute(NameOID.COMMON_NAME, CA_NAME),
            x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, f"agents={agents}"),
        ]
    )
    ca = (
        x509.CertificateBuilder()
        .subject_name(ca_subject)
        .issuer_name(ca_subject)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=False,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), False)
        .sign(ca_key, hashes.SHA256())
    )
    from cryptography.hazmat.primitives.serialization import Encoding

    (d / "ca.pem").write_bytes(ca.public_bytes(Encoding.PEM))
    _write_key(ca_key, d / "ca.key")
    san = _san(hosts)
    for name in [HUB_NAME, *(agent_name(j) for j in range(agents))]:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = _issue(ca, ca_key, name, key.public_key(), start, end, san)
        (d / f"{name}.pem").write_bytes(cert.public_bytes(Encoding.PEM))
        _write_key(key, d / f"{name}.key")
    return d


def _issue(ca: Any, ca_key: Any, name: str, public_key: Any, start: Any, end: Any, san: Any,
           unit: str | None = None) -> Any:  # fmt: skip
    """A member's certificate: common name `name` (and an organizational unit `unit`, the
    hub's record of generations), client and server use, signed by the CA."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    attrs = [x509.NameAttribute(NameOID.COMMON_NAME, name)]
    if unit:
        attrs.append(x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, unit))
    usage = x509.ExtendedKeyUsage(
        [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
    )
    aki = x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key())
    return (
        x509.CertificateBuilder()
        .subject_name(x509.Name(attrs))
        .issuer_name(ca.subject)
        .public_key(public_key)
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(san, critical=False)
        .add_extension(usage, critical=False)
        .add_extension(aki, critical=False)
        .sign(ca_key, hashes.SHA256())
    )


def revoke(folder: str | Path, member: str, days: int = 365) -> tuple[str, Path]:
    """Revokes `member`'s certificate (``agent-J``, by its id: whatever generation is in
    force) in the credentials folder `folder`: a new key and a certificate of the next
    generation ``agent-J.gG`` over DIR/agent-J.pem and .key, and for the hub and every other
    agent whose certificate is there a new one (same key, same common name) recording the
    generations in force: the hub's access control reads the record from its certificate,
    and so does each agent's in peer mode, where agents check each other. Returns the new
    common name and the folder."""
    import datetime

    from cryptography import x509
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.hazmat.primitives.serialization import Encoding, load_pem_private_key

    d = Path(folder)
    j = agent_id_of(member)
    if member == HUB_NAME:
        raise ValueError(
            "the hub is revoked by rotating the CA: `skycell credentials init DIR --force`, "
            "then every member's new files (docs/ZENOH.md, Revocation)"
        )
    if j is None or member != agent_name(j):
        raise ValueError(f"member {member!r}: give agent-J, J the agent's id")
    if type(days) is not int or not 1 <= days <= MAX_DAYS:
        raise ValueError(f"--days must be an int in 1..{MAX_DAYS}, got {days!r}")
    for f in ("ca.pem", "ca.key", "hub.pem", "hub.key"):
        if not (d / f).is_file():
            raise FileNotFoundError(
                f"{d / f}: missing (revoke needs the CA's key and the hub's files)"
            )
    hub = Credentials.from_dir(d, HUB_NAME)  # checks the CA, the hub's files and dates
    if j >= hub.agents:
        raise ValueError(f"member {member!r}: the swarm has agents 0..{hub.agents - 1}")
    ca = x509.load_pem_x509_certificate((d / "ca.pem").read_bytes())
    ca_key = load_pem_private_key((d / "ca.key").read_bytes(), password=None)
    if ca_key.public_key().public_numbers() != ca.public_key().public_numbers():
        raise ValueError(f"{d / 'ca.key'}: not the key of {d / 'ca.pem'}")
    old = d / f"{member}.pem"
    in_force = hub.generations.get(j, 1)
    if old.is_file():  # never go back to a generation already issued
        in_force = max(in_force, generation_of(_name_in(old)))
    gen = in_force + 1
    hub_cert = x509.load_pem_x509_certificate((d / "hub.pem").read_bytes())
    san = hub_cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    now = datetime.datetime.now(datetime.UTC)
    start, end = now - datetime.timedelta(hours=1), now + datetime.timedelta(days=days)
    name = agent_name(j, gen)
    key = ec.generate_private_key(ec.SECP256R1())
    generations = {**hub.generations, j: gen}
    unit = format_generations(generations)
    hub_key = load_pem_private_key((d / "hub.key").read_bytes(), password=None)
    cert = _issue(ca, ca_key, name, key.public_key(), start, end, san, unit)
    out = {
        f"{member}.pem": cert,
        "hub.pem": _issue(ca, ca_key, HUB_NAME, hub_key.public_key(), start, end, san, unit),
    }
    for k in range(hub.agents):  # the others: same key, same name, the new record
        path = d / f"{agent_name(k)}.pem"
        if k != j and path.is_file():
            other = x509.load_pem_x509_certificate(path.read_bytes())
            out[path.name] = _issue(ca, ca_key, _name_in(path), other.public_key(), start, end,
                                    san, unit)  # fmt: skip
    for f, c in out.items():
        (d / f"{f}.tmp").write_bytes(c.public_bytes(Encoding.PEM))
    _write_key(key, d / f"{member}.key.tmp")
    for f in (f"{member}.key", *out):
        (d / f"{f}.tmp").replace(d / f)
    return name, d


def _name_in(path: Path) -> str:
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    cert = x509.load_pem_x509_certificate(path.read_bytes())
    attrs = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(attrs[0].value) if attrs else ""


def make_temporary(agents: int, parent: str | Path | None = None) -> Path:
    """A fresh set for one run (`skycell up`), valid for a day, in a new private folder."""
    d = Path(tempfile.mkdtemp(prefix="skycell-creds-", dir=parent))
    return init(d, agents, days=1)


def cmd_credentials(args: argparse.Namespace) -> int:
    from skycell.protocol.config import ConfigError

    try:
        d = init(args.dir, args.agents, args.days, args.host, overwrite=args.force)
    except (ValueError, FileExistsError) as exc:
        raise ConfigError("credentials", args.dir, str(exc)) from None
    print(
        f"credentials for a hub and {args.agents} agents in {d}:\n"
        f"  every host:  ca.pem\n"
        f"  the hub:     hub.pem hub.key   (skycell hub --ca ca.pem --cert hub.pem "
        f"--key hub.key --listen tls/0.0.0.0:7447)\n"
        f"  agent J:     agent-J.pem agent-J.key   (skycell agent --ca ca.pem --cert "
        f"agent-J.pem --key agent-J.key --connect tls/HUB:7447)\n"
        f"  ca.key signs certificates only: keep it off the swarm's hosts"
    )
    return 0


def cmd_revoke(args: argparse.Namespace) -> int:
    from skycell.protocol.config import ConfigError

    try:
        name, d = revoke(args.dir, args.member, args.days)
    except CredentialError:
        raise
    except (ValueError, OSError) as exc:
        raise ConfigError("credentials revoke", args.dir, str(exc)) from None
    print(
        f"revoked every earlier certificate of {args.member}: its identity is now {name}\n"
        f"  agent {args.member[6:]}'s host: {args.member}.pem {args.member}.key (new key)\n"
        f"  the hub:   hub.pem (same key; it names {name} in its access control)\n"
        f"  every other agent: its agent-K.pem (same key; in peer mode it names {name})\n"
        f"  restart the hub, then the agents: each refuses the old certificate from its start"
    )
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("credentials", help="make a secure swarm's CA, keys and certificates")
    csub = p.add_subparsers(dest="action", required=True)
    q = csub.add_parser("init", help="a CA, the hub's and each agent's key and certificate")
    q.add_argument("dir", metavar="DIR", help="folder to write them into")
    q.add_argument("--agents", type=int, default=8, help="agents in the swarm (default 8)")
    q.add_argument("--days", type=int, default=365, help="validity in days (default 365)")
    q.add_argument(
        "--host",
        action="append",
        default=[],
        metavar="NAME",
        help="a host name or address to add to every certificate (repeatable)",
    )
    q.add_argument("--force", action="store_true", help="replace credentials already there")
    q.set_defaults(func=cmd_credentials)
    q = csub.add_parser(
        "revoke",
        help="revoke a member's certificate: a new generation of its identity (agent-J.gG) "
        "and a hub certificate that names only that one",
    )
    q.add_argument("dir", metavar="DIR", help="the credentials folder (with ca.key)")
    q.add_argument("member", metavar="agent-J", help="the member whose certificates to revoke")
    q.add_argument("--days", type=int, default=365, help="validity in days (default 365)")
    q.set_defaults(func=cmd_revoke)
