"""Revoking a member's certificate and checking validity dates (issue 23, item 7; docs/ZENOH.md,
"Revocation").

Zenoh 1.10.2 checks no revocation list (eclipse-zenoh/zenoh#2749) and its access control
matches certificates by common name, so a stolen or re-issued agent-2 certificate worked until
it expired (a year by default). `skycell credentials revoke DIR agent-J` issues the next
generation of that member's identity (`agent-J.gG`) and a hub certificate that records it; a
hub started with it names only the new one, so the old certificate, signed by the same CA and
within its dates, gets nothing in. `Credentials.load` now checks validity dates, for the hub as
for agents: an expired certificate used to fail later as "no Welcome" (exit 3), and a hub with
one started and waited.
"""

from __future__ import annotations

import datetime
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_hostile_members import KEYS, Member, scenario, until_hub_ends

from skycell.protocol.codec import decode, encode
from skycell.protocol.messages import Join
from skycell.protocol.security import (
    CredentialError,
    Credentials,
    agent_id_of,
    generation_of,
    hub_acl,
)
from skycell.tools.credentials import init, revoke
from skycell.tools.zenoh_swarm import Swarm, skycell_cmd

NOW = datetime.datetime.now(datetime.UTC)
DAY = datetime.timedelta(days=1)


def names_in(acl: dict) -> set[str]:
    return {n for s in acl["subjects"] for n in s["cert_common_names"]}


def test_revoke_issues_the_next_generation_and_the_hub_names_only_it(tmp_path):
    d = init(tmp_path / "c", 3, days=2)
    old = (d / "agent-2.pem").read_bytes()
    name, _ = revoke(d, "agent-2")
    assert name == "agent-2.g2" and (d / "agent-2.pem").read_bytes() != old
    assert (d / "agent-2.key").stat().st_mode & 0o777 == 0o600
    hub = Credentials.from_dir(d, "hub")
    assert hub.generations == {2: 2}
    new = Credentials.from_dir(d, "agent-2")
    assert new.name == "agent-2.g2" and new.agent_id == 2
    acl = hub_acl(KEYS, 3, router=True, generations=hub.generations)
    assert names_in(acl) == {"agent-0", "agent-1", "agent-2.g2"}  # agent-2 dropped
    assert revoke(d, "agent-2")[0] == "agent-2.g3"  # and again
    assert Credentials.from_dir(d, "hub").generations == {2: 3}
    assert agent_id_of("agent-2.g3") == 2 and generation_of("agent-2.g3") == 3
    assert agent_id_of("agent-2.g1") is None and agent_id_of("agent-2.g0") is None
    for bad in ("hub", "agent-9", "agent-02", "bob"):
        with pytest.raises(ValueError):
            revoke(d, bad)


def test_credentials_revoke_on_the_command_line(tmp_path):
    d = tmp_path / "c"
    init(d, 2)
    r = subprocess.run(skycell_cmd() + ["credentials", "revoke", str(d), "agent-1"],
                       capture_output=True, text=True, timeout=60)  # fmt: skip
    assert r.returncode == 0 and "agent-1.g2" in r.stdout, r.stderr
    r = subprocess.run(skycell_cmd() + ["credentials", "revoke", str(d), "hub"],
                       capture_output=True, text=True, timeout=60)  # fmt: skip
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "rotating the CA" in r.stderr


class Seen(Member):
    """Welcomed only by the Welcome of its own session."""

    def _on_welcome(self, _key: str, payload: bytes) -> None:
        w = decode(payload)
        self.welcomed = self.welcomed or (w.agent == self.j and w.session == self.zid)


@pytest.mark.slow
def test_a_revoked_certificate_is_refused_by_a_real_hub(tmp_path):
    """Agent 1's certificate is kept aside, then revoked. A hub started with the new hub
    certificate never welcomes the old one (its Joins for 5 s change nothing) and flies with
    agent 1's new generation."""
    sw = Swarm(scenario(2, 10), workdir=tmp_path / "sw", log=None)
    stolen = tmp_path / "stolen"
    stolen.mkdir()
    for f in ("ca.pem", "agent-1.pem", "agent-1.key"):
        shutil.copy2(sw.credentials / f, stolen / f)
    revoke(sw.credentials, "agent-1")
    members: list[Member] = []
    try:
        sw.start_hub()
        members.append(Seen(sw.endpoint, sw.credentials, 0))
        members[0].join()
        thief = Seen(sw.endpoint, stolen, 1)
        members.append(thief)
        join = encode(Join(session=thief.zid, method="any", wanted=1))
        t_end = time.monotonic() + 5
        while time.monotonic() < t_end:
            thief.bus.publish(KEYS.join_as(1), join, attachment=thief.att)
            thief.bus.declare_token(KEYS.live(1))
            for m in members:
                m.pump(0.1)
        assert not thief.welcomed and sw.hub.poll() is None
        real = Seen(sw.endpoint, sw.credentials, 1)  # agent-1.g2
        members.append(real)
        real.join()
        flying = [members[0], real]
        until_hub_ends(sw, members, reporting=flying, timeout=90)
        out = sw.wait(timeout=30)
    finally:
        for m in members:
            m.close()
        sw.close()
    assert sw.hub_rc == 0 and out["steps"] == 10 and out["joins"] == 2
    assert not thief.obs  # nothing addressed to agent 1 reached the old certificate
    assert out["missed_actions"] == 0 and out["impostor_actions"] == 0


def _cert(d: Path, name: str, start: datetime.datetime, end: datetime.datetime) -> Path:
    """A certificate of `name` for DIR/NAME.key's key, signed by DIR's CA, valid start..end."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.serialization import Encoding, load_pem_private_key
    from cryptography.x509.oid import NameOID

    ca = x509.load_pem_x509_certificate((d / "ca.pem").read_bytes())
    ca_key = load_pem_private_key((d / "ca.key").read_bytes(), password=None)
    key = load_pem_private_key((d / f"{name}.key").read_bytes(), password=None)
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
        .issuer_name(ca.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .sign(ca_key, hashes.SHA256())
    )
    out = d / f"{name}-dated.pem"
    out.write_bytes(cert.public_bytes(Encoding.PEM))
    return out


@pytest.mark.parametrize("name", ["hub", "agent-0"])
def test_an_expired_or_not_yet_valid_certificate_fails_at_load_in_one_line(tmp_path, name):
    d = init(tmp_path / "c", 1)
    for start, end, word in [
        (NOW - 30 * DAY, NOW - DAY, "expired"),
        (NOW + DAY, NOW + 30 * DAY, "not yet valid"),
    ]:
        cert = _cert(d, name, start, end)
        with pytest.raises(CredentialError) as exc:
            Credentials.load(d / "ca.pem", cert, d / f"{name}.key")
        text = str(exc.value)
        assert "\n" not in text and "--cert" in text and str(cert) in text and word in text
        assert f"{start:%Y-%m-%d}" in text and f"{end:%Y-%m-%d}" in text
    assert Credentials.load(d / "ca.pem", _cert(d, name, NOW - DAY, NOW + DAY), d / f"{name}.key")


def test_a_hub_with_an_expired_certificate_does_not_start(tmp_path):
    """It used to start and wait; now `skycell hub` exits 2 with one line naming the file."""
    d = init(tmp_path / "c", 1)
    cert = _cert(d, "hub", NOW - 30 * DAY, NOW - DAY)
    cmd = skycell_cmd() + [
        "hub", "--agents", "1", "--steps", "1", "--listen", "tls/127.0.0.1:0",
        "--ca", str(d / "ca.pem"), "--cert", str(cert), "--key", str(d / "hub.key"),
    ]  # fmt: skip
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "expired" in lines[0] and str(cert) in lines[0], r.stderr


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q", "-n", "0"]))
