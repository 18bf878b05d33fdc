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

from skycell.protocol.security import HUB_NAME, agent_name

CA_NAME = "skycell swarm CA"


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
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    if type(agents) is not int or agents < 1:
        raise ValueError(f"--agents must be an int >= 1, got {agents!r}")
    if type(days) is not int or days < 1:
        raise ValueError(f"--days must be an int >= 1, got {days!r}")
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
    usage = x509.ExtendedKeyUsage(
        [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
    )
    aki = x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key())
    for name in [HUB_NAME, *(agent_name(j) for j in range(agents))]:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
            .issuer_name(ca_subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(start)
            .not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(san, critical=False)
            .add_extension(usage, critical=False)
            .add_extension(aki, critical=False)
            .sign(ca_key, hashes.SHA256())
        )
        (d / f"{name}.pem").write_bytes(cert.public_bytes(Encoding.PEM))
        _write_key(key, d / f"{name}.key")
    return d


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
