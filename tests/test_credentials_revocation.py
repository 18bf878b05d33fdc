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

Peer mode (agents check each other's messages): every agent named its peers by generation 1,
so its peers refused a re-issued agent-J.g2 (its telemetry dropped both ways, counted as
missed, silently) and accepted the revoked agent-J certificate. Now `revoke` re-issues every
member's certificate with the record of generations, each agent names its peers by it, and
accepts the next few generations too, so a peer still on its older certificate does not
refuse the new one.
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
    GENERATIONS_AHEAD,
    CredentialError,
    Credentials,
    agent_acl,
    agent_id_of,
    generation_of,
    hub_acl,
)
from skycell.tools import scenario as sc
from skycell.tools.swarm.credentials import init, revoke
from skycell.tools.swarm.zenoh_swarm import Swarm, skycell_cmd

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


def test_revoke_records_the_generations_in_every_members_certificate(tmp_path):
    """Peers learn who is in force from their own certificate: each gets the record, keeps
    its key and name, and names the re-issued member (and its next generations), never the
    revoked one."""
    d = init(tmp_path / "c", 3, days=2)
    keys = {f: (d / f).read_bytes() for f in ("hub.key", "agent-0.key", "agent-2.key")}
    revoke(d, "agent-1")
    assert {f: (d / f).read_bytes() for f in keys} == keys  # the others keep their keys
    for name in ("hub", "agent-0", "agent-2"):
        c = Credentials.from_dir(d, name)
        assert c.generations == {1: 2} and c.name == name
    acl = agent_acl(KEYS, 0, 3, router=False, generations={1: 2})
    ahead = {f"agent-1.g{g}" for g in range(2, 3 + GENERATIONS_AHEAD)}
    two = {"agent-2"} | {f"agent-2.g{g}" for g in range(2, 2 + GENERATIONS_AHEAD)}
    assert names_in(acl) == {"hub"} | ahead | two
    assert "agent-1" not in names_in(acl)
    # an agent on a certificate from before the revocation: the new one is among its names
    assert "agent-1.g2" in names_in(agent_acl(KEYS, 0, 3, router=False))
    # behind a router an agent accepts the hub alone, whatever the record
    assert names_in(agent_acl(KEYS, 0, 3, router=True, generations={1: 2})) == {"hub"}


@pytest.mark.slow
def test_in_peer_mode_a_reissued_member_flies_and_its_old_certificate_is_refused(tmp_path):
    """A peer swarm of 3 after agent 1's revocation: the hub and agent 0 on their new
    certificates, agent 2 still on its certificate from before (a peer not yet restarted),
    agent 1 on its new generation, and a thief holding agent 1's old certificate, subscribed
    to the telemetry addressed to agent 1. Before: both peers refused agent-1.g2 (every one
    of its telemetry messages missed, both ways, silently) and both sent their telemetry to
    the thief. Now nothing is missed, agent 0 sends the thief nothing, and agent 2, which
    cannot know agent-1 is revoked, still does (the documented residual: restart every peer
    with its new certificate)."""
    from test_zenoh_security import Hostile, tls_section

    s = sc.load(
        "paper-gmm",
        [
            "method=cmad",
            "uavs.count=3",
            "steps=150",
            "episodes=1",
            "seed=11",
            "users.0.count=30",
            "users.1.count=30",
            "comms.range_m=100000",
        ],
    )  # fmt: skip  (all neighbours, always)
    sw = Swarm(s, workdir=tmp_path / "sw", log=None, hub_args=["--pace", "0.03"])
    creds = sw.credentials
    stolen = tmp_path / "stolen"
    stolen.mkdir()
    for f in ("ca.pem", "agent-1.pem", "agent-1.key"):
        shutil.copy2(creds / f, stolen / f)
    stale = (creds / "agent-2.pem").read_bytes()
    revoke(creds, "agent-1")
    (creds / "agent-2.pem").write_bytes(stale)
    thief = None
    try:
        sw.start()
        thief = Hostile(sw.endpoint, tls_section(stolen, "agent-1"), ("sc/t/1/*",))
        t_end = time.monotonic() + 120
        while sw.hub.poll() is None:
            assert time.monotonic() < t_end, "the run never ended"
            thief.pump(0.1)
        out = sw.wait(timeout=30)
    except BaseException:
        print(sw.logs())
        raise
    finally:
        if thief is not None:
            thief.close()
        sw.close()
    assert sw.hub_rc == 0 and out["joins"] == 3 and out["steps"] == 150
    assert out["missed_telemetry"] == 0 and out["missed_actions"] == 0, {
        k: out[k] for k in ("missed_telemetry", "late_telemetry", "missed_actions")
    }
    assert out["overhead_payload_bits"] > 0
    got = set(thief.got)
    # the peer on its new certificate sends the old one nothing: no telemetry, no token
    assert not {"sc/t/1/0", "live sc/l/0"} & got, sorted(got)
    # the one on its old certificate cannot know it is revoked
    assert {"sc/t/1/2", "live sc/l/2"} <= got, sorted(got)
    assert Credentials.from_dir(creds, "agent-2").generations == {}
    assert Credentials.from_dir(creds, "agent-0").generations == {1: 2}


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q", "-n", "0"]))
