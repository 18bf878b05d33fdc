"""The secure swarm (protocol/security.py) against hostile Zenoh sessions on loopback.

Strangers (plain TCP; TLS without a client certificate; a certificate of another CA that calls
itself "hub") cannot open a link at all: they see nothing and change nothing. A session that
holds a member's credentials (agent 3's certificate) and tries to speak for another member
(agent 1's action, telemetry, reports, Leave and Join, a liveliness token, End, an
observation, a Welcome) is refused by the access control, so nothing arrives, or, where the
key is its own but the payload names another (telemetry claiming sender 1 on agent 3's key, a
Join or Leave for agent 1 on agent 3's join key), rejected by the receiver and counted. Through
all that the run's summary equals the in-process run's with the same seed.
"""

from __future__ import annotations

import dataclasses
import json
import os
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest

from skycell.protocol import keys as K
from skycell.protocol.codec import decode, encode
from skycell.protocol.messages import Action, End, Join, Leave, Observation, Telemetry, Welcome
from skycell.protocol.security import CredentialError, Credentials, check_endpoints, from_args
from skycell.protocol.zenoh_bus import ZenohBus, zenoh_config
from skycell.tools import scenario as sc
from skycell.tools.cli import build_parser, main
from skycell.tools.swarm import credentials
from skycell.tools.swarm.up import run_up
from skycell.tools.swarm.zenoh_swarm import Swarm

# what the member with agent 3's certificate subscribes to: its own keys and others'
MEMBER_READS = ("sc/**", "sc/o/3", "sc/o/0", "sc/o/1", "sc/t/3/*", "sc/t/0/*", "sc/t/1")
MEMBER_READS += ("sc/a/*", "sc/a/1", "sc/x/*", "sc/j/*", "sc/e", "sc/w/*")
WALL_CLOCK = {"steps_per_second", "wall_s", "transport", "rejected_messages"}


def scenario(n: int, steps: int) -> sc.Scenario:
    return sc.load(
        "paper-gmm",
        [
            "method=cmad",
            f"uavs.count={n}",
            f"steps={steps}",
            "episodes=1",
            "seed=11",
            "users.0.count=30",
            "users.1.count=30",
            "swarm.action_deadline_s=1.0",
            "swarm.telemetry_deadline_s=0.5",
        ],
    )


def tls_section(folder: Path | None, name: str | None) -> dict:
    t: dict = {"verify_name_on_connect": False}
    if folder is not None:
        t["root_ca_certificate"] = str(folder / "ca.pem")
    if name is not None:
        key, cert = str(folder / f"{name}.key"), str(folder / f"{name}.pem")
        t.update(connect_private_key=key, connect_certificate=cert)
        t.update(listen_private_key=key, listen_certificate=cert, enable_mtls=True)
    return t


class Hostile:
    """Two Zenoh sessions of its own on the swarm's port, no access control of their own: one
    listens (subscribes and counts what it gets), one speaks (puts, declares tokens), so that
    what the listener gets came from the swarm."""

    def __init__(self, endpoint: str, tls: dict | None, keys: tuple[str, ...] = ("sc/**",)):
        cfg = zenoh_config("peer", [], [endpoint], lease_s=1.0)
        if tls is not None:
            cfg.insert_json5("transport/link/tls", json.dumps(tls))
        self.bus = ZenohBus.open(cfg)
        self.speaker = ZenohBus.open(cfg)
        self.got: list[str] = []
        self.obs: Observation | None = None
        for key in keys:  # a wildcard declaration is refused whole where a part is not allowed
            self.bus.subscribe(key, self._on)
        self.bus.watch_liveliness("sc/**", lambda k, _alive: self.got.append(f"live {k}"))

    def _on(self, key: str, payload: bytes) -> None:
        self.got.append(key)
        if key.startswith("sc/o/"):
            self.obs = decode(payload)

    def put(self, key: str, payload: bytes, attachment: bytes | None) -> None:
        self.speaker.session.put(key, payload, attachment=attachment)

    def token(self, key: str) -> None:
        self.speaker.declare_token(key)

    def pump(self, seconds: float) -> None:
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            self.bus.pump(0.02)

    def close(self) -> None:
        self.bus.close()
        self.speaker.close()


def attacks(obs: Observation, me: str) -> list[tuple[str, bytes, bytes | None]]:
    """Every message that speaks for agent 1, the hub or the swarm, as (key, payload,
    attachment); `obs` is the current step (agent 3's observation)."""
    ep, st = obs.episode, obs.step
    att = me.encode()
    tel = Telemetry(sender=1, episode=ep, step=st + 1, pos=(0.0, 0.0, 100.0), score=0, energy=1.0)
    act = encode(Action(agent=1, episode=ep, step=st, move=(300.0, 0.0, 0.0)))
    obs0 = dataclasses.replace(obs, agent=0)
    welcome = Welcome(session=me, agent=0, n_agents=4, seed=1, method="cmad", scenario={})
    return [
        ("sc/a/1", act, att),  # agent 1's action
        ("sc/t/0/1", encode(tel), None),  # telemetry from 1 to 0
        ("sc/t/0", encode(tel), None),  # the insecure layout
        ("sc/t/0/3", encode(tel), None),  # own key, another's name: rejected by agent 0
        ("sc/x/1", b"\x80", att),  # agent 1's reports
        ("sc/j/1", encode(Leave(agent=1, session=me)), att),  # agent 1's Leave
        ("sc/j/3", encode(Leave(agent=1, session=me)), att),  # ... on its own key: counted
        ("sc/j/3", encode(Join(session=me, method="cmad", wanted=1)), att),  # counted
        ("sc/j", encode(Join(session=me, method="cmad", wanted=1)), att),
        ("sc/e", encode(End(reason="forged")), None),  # the hub's End
        ("sc/o/0", encode(obs0), None),  # an observation for agent 0
        ("sc/w/0", encode(welcome), None),  # a Welcome for agent 0
        ("sc/w/" + me, encode(welcome), None),  # ... and for the insecure layout
    ]


@pytest.mark.slow
def test_strangers_and_a_member_speaking_for_others_change_nothing(tmp_path):
    n, steps = 4, 200
    s = scenario(n, steps)
    other_ca = credentials.init(tmp_path / "other", n)  # a CA that is not the swarm's
    strangers: dict[str, Hostile] = {}
    with Swarm(s, workdir=tmp_path / "swarm", hub_args=["--pace", "0.02"]) as sw:
        creds = sw.credentials
        assert creds is not None and sw.endpoint.startswith("tls/")
        try:
            sw.start()
            plain = sw.endpoint.replace("tls/", "tcp/")
            strangers = {
                "plain tcp": Hostile(plain, None),
                "tls, no certificate": Hostile(sw.endpoint, tls_section(creds, None)),
                "another CA's hub": Hostile(sw.endpoint, tls_section(other_ca, "hub")),
            }
            member = Hostile(sw.endpoint, tls_section(creds, "agent-3"), MEMBER_READS)
            t_end = time.monotonic() + 60
            while member.obs is None or member.obs.step < 5:
                assert time.monotonic() < t_end, "agent 3's certificate never saw a step"
                member.pump(0.05)
            member_links = member.bus.peers()  # the hub and, by gossip, the agents
            for _ in range(3):  # a few rounds: a new session's first puts may race its links
                for key, payload, att in attacks(member.obs, member.speaker.zid):
                    member.put(key, payload, att)
                for h in strangers.values():
                    for key, payload, att in attacks(member.obs, h.speaker.zid):
                        h.put(key, payload, att)
                    h.token("sc/l/1")
                    h.token("sc/h")
                member.token("sc/l/1")
                member.token("sc/h")
                member.pump(0.1)
            assert member.obs.step < steps - 20, "the attacks came too late to matter"
            out = sw.wait(timeout=120)
            for h in strangers.values():
                h.pump(0.2)
            links = {w: h.bus.peers() + h.speaker.peers() for w, h in strangers.items()}
        except BaseException:
            print(sw.logs())
            raise
        finally:
            for h in [*strangers.values(), member]:
                h.close()
    for what, h in strangers.items():
        assert h.got == [], f"{what}: received {h.got[:5]}"
        assert links[what] == [], f"{what}: got a link"
    # a member reads what is addressed to it, no one else's
    own = {"sc/o/3", "sc/w/3", "sc/e", "live sc/h"} | {f"sc/t/3/{j}" for j in range(n)}
    own |= {f"live sc/l/{j}" for j in range(n)}
    assert set(member.got) <= own, sorted(set(member.got) - own)
    assert "sc/o/3" in member.got and len(member_links) >= 1
    # refused by the access control: never arrived (the hub's own checks would have counted
    # the action and the foreign Join); rejected by the receivers: counted
    assert out["impostor_actions"] == 0 and out["duplicate_actions"] == 0
    assert set(out["rejected_by_cause"]) == {"Join/impostor", "Leave/impostor"}, out[
        "rejected_by_cause"
    ]
    assert out["impostor_messages"] == out["hub_rejected"] >= 2
    assert out["agent_rejected"] >= 1  # telemetry on agent 3's key claiming agent 1
    assert out["refused_joins"] == 0 and out["joins"] == n
    assert out["absent_actions"] == 0 and out["missed_actions"] == 0
    assert [e["event"] for e in out["events"]].count("gone") == 0
    assert out["security"] == "mtls+acl"
    # and the run is the clean one
    ref = run_up(s, transport="local", progress=False, log=None)
    want = {k: v for k, v in ref.items() if k not in WALL_CLOCK}
    assert {k: out.get(k) for k in want} == want


def _allowed(acl: dict, flow: str, message: str) -> dict[str, list[str]]:
    """common name -> the key expressions `acl` allows `message` on, in `flow`."""
    rules = {r["id"]: r for r in acl["rules"]}
    names = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    out: dict[str, list[str]] = {}
    for pol in acl["policies"]:
        for rid in pol["rules"]:
            r = rules[rid]
            if flow in r["flows"] and message in r["messages"]:
                for sid in pol["subjects"]:
                    for name in names[sid]:
                        out.setdefault(name, []).extend(r["key_exprs"])
    return out


@pytest.mark.parametrize("router", [False, True], ids=["peer", "router"])
def test_every_put_and_token_a_session_may_send_is_one_its_recipient_accepts(router):
    """Egress, recipient by recipient, within the recipient's ingress: a member that runs
    no access control of its own is sent nothing that is not for it (docs/ZENOH.md,
    "Security", egress). Before, any put of the swarm's (`sc/**`) could leave to any member."""
    import zenoh

    from skycell.protocol.security import agent_acl, agent_id_of, agent_name, hub_acl

    n, keys = 4, K.Keys("sc")
    acls = {"hub": hub_acl(keys, n, router)}
    acls |= {agent_name(j): agent_acl(keys, j, n, router) for j in range(n)}
    sent = 0
    for sender, acl in acls.items():
        for message in ("put", "liveliness_token", "delete"):
            for name, kes in _allowed(acl, "egress", message).items():
                j = agent_id_of(name)  # a later generation of agent j: agent j's rules
                recipient = name if j is None else agent_name(j)
                accepted = _allowed(acls[recipient], "ingress", message).get(sender, [])
                for ke in kes:
                    ok = any(zenoh.KeyExpr(a).includes(zenoh.KeyExpr(ke)) for a in accepted)
                    assert ok, f"{sender} may send {recipient} a {message} on {ke}: not accepted"
                    sent += 1

    # and what the swarm needs leaves: the hub's observation for agent 2, agent 2's action
    # to the hub and (peer mode) its telemetry to agent 3
    def may(sender: str, recipient: str, key: str) -> bool:
        kes = _allowed(acls[sender], "egress", "put").get(recipient, [])
        return any(zenoh.KeyExpr(a).includes(zenoh.KeyExpr(key)) for a in kes)

    assert may("hub", "agent-2", "sc/o/2") and not may("hub", "agent-3", "sc/o/2")
    assert may("agent-2", "hub", "sc/a/2") and may("agent-2", "hub", "sc/j/2")
    assert not router or not may("agent-2", "agent-3", "sc/t/3/2")
    assert router or may("agent-2", "agent-3", "sc/t/3/2")
    assert not may("agent-2", "agent-3", "sc/j/2")  # the Join that once reached agent 3
    assert sent > 0


def test_credentials_init_and_what_it_refuses(tmp_path, capsys):
    d = tmp_path / "creds"
    assert main(["credentials", "init", str(d), "--agents", "3", "--host", "uav.example"]) == 0
    names = {p.name for p in d.iterdir()}
    want = {"ca.pem", "ca.key", "hub.pem", "hub.key"}
    want |= {f"agent-{j}.{x}" for j in range(3) for x in ("pem", "key")}
    assert names == want
    for p in d.glob("*.key"):
        assert stat.S_IMODE(os.stat(p).st_mode) == 0o600, p
    c = Credentials.from_dir(d, "agent-2")
    assert (c.name, c.agent_id, c.agents) == ("agent-2", 2, 3)
    assert Credentials.from_dir(d, "hub").agent_id is None
    # a second init does not overwrite the swarm's keys
    capsys.readouterr()
    assert main(["credentials", "init", str(d)]) == 2
    assert "--force" in capsys.readouterr().err
    # a key that is not the certificate's, a certificate of another CA
    with pytest.raises(CredentialError, match="--key"):
        Credentials.load(d / "ca.pem", d / "hub.pem", d / "agent-0.key")
    other = credentials.init(tmp_path / "other", 3)
    with pytest.raises(CredentialError, match="not issued by --ca"):
        Credentials.load(d / "ca.pem", other / "hub.pem", other / "hub.key")
    with pytest.raises(CredentialError, match="cannot read"):
        Credentials.load(d / "nope.pem", d / "hub.pem", d / "hub.key")


def test_secure_is_the_default_and_flags_say_what_to_do(tmp_path):
    d = credentials.init(tmp_path / "c", 2)
    parser = build_parser()
    args = parser.parse_args(["agent"])
    with pytest.raises(CredentialError, match="--insecure"):
        from_args(args)
    assert from_args(parser.parse_args(["agent", "--insecure"])) is None
    with pytest.raises(CredentialError, match="conflicts with --insecure"):
        from_args(parser.parse_args(["agent", "--insecure", "--ca", str(d / "ca.pem")]))
    full = ["--ca", str(d / "ca.pem"), "--cert", str(d / "agent-1.pem")]
    full += ["--key", str(d / "agent-1.key")]
    assert from_args(parser.parse_args(["agent", *full])).agent_id == 1
    with pytest.raises(CredentialError, match="--connect"):
        check_endpoints(["tcp/10.0.0.1:7447"], True, "--connect")
    with pytest.raises(CredentialError, match="--listen"):
        check_endpoints(["tls/0.0.0.0:7447"], False, "--listen")
    # the command line turns it into one line and exit status 2, not a traceback
    res = subprocess.run(
        [sys.executable, "-m", "skycell.tools.cli", "hub", "--agents", "2", "--steps", "3"],
        capture_output=True, text=True, timeout=120, cwd=tmp_path,
    )  # fmt: skip
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr and "--insecure" in res.stderr


def test_telemetry_keys_name_receiver_then_sender():
    k = K.Keys()
    assert k.telemetry_from(5, 3) == "sc/t/5/3"
    assert k.sender_of("sc/t/5/3", 5) == 3
    assert k.sender_of("sc/t/5/03", 5) is None and k.sender_of("sc/t/4/3", 5) is None
    assert k.telemetry_for(5) == "sc/t/5/*"
    assert k.join_as(2) == "sc/j/2" and k.agent_of("sc/j/2", "j") == 2


@pytest.mark.slow
def test_security_bytes_from_the_recording_equal_the_summarys(tmp_path):
    """`skycell overhead RUN.mcap` counts the security bytes apart too, from the recording
    alone (the hub writes "security" into its identity), and gets the summary's figure."""
    from skycell.tools.recording.overhead import format_report, report

    s = scenario(3, 20)
    log = tmp_path / "run.mcap"
    with Swarm(s, workdir=tmp_path / "swarm", log=str(log)) as sw:
        sw.start()
        out = sw.wait(timeout=120)
    r = report(log)
    assert r["security"] == out["security"] == "mtls+acl"
    assert r["overhead_security_bits"] == out["overhead_security_bits"] > 0
    assert r["overhead_wire_bits"] == out["overhead_wire_bits"]
    assert r["security_bytes_per_message"] == 25.0  # TLS record 22, "/j" 2, framing 1
    assert "security (mtls+acl)" in format_report(r)


def _events(out: dict, kind: str, agent: int) -> list[dict]:
    return [e for e in out["events"] if e["event"] == kind and e.get("agent") == agent]


@pytest.mark.slow
def test_a_member_cannot_keep_a_dead_agent_alive_or_take_its_id(tmp_path):
    """Agent 1 is SIGKILLed while a session with agent 3's certificate squats agent 1's
    liveliness token and asks for id 1: the hub still sees 1 gone within a lease, gives id 1
    to no one but the restarted agent 1 (its certificate), and the run completes."""
    # 900 paced steps (18 s or more): room for a killed agent's restart on a loaded machine
    # (300 were too few there once: the run ended before agent 1 was back)
    n, steps, lease = 4, 900, 1.0
    s = scenario(n, steps)
    with Swarm(s, workdir=tmp_path / "swarm", hub_args=["--pace", "0.02"]) as sw:
        try:
            sw.start()
            member = Hostile(sw.endpoint, tls_section(sw.credentials, "agent-3"), ("sc/o/3",))
            t_end = time.monotonic() + 60
            while member.obs is None or member.obs.step < 5:
                assert time.monotonic() < t_end, "agent 3's certificate never saw a step"
                member.pump(0.05)
            member.token("sc/l/1")
            member.pump(0.3)
            t_kill = time.time()
            sw.agents[1].kill()  # the Swarm's agent 1 holds agent-1's certificate
            me = member.speaker.zid
            for _ in range(10):  # while 1 is away: take its id, on its key and on its own
                member.put("sc/j/1", encode(Join(session=me, method="cmad", wanted=1)), me.encode())
                member.put("sc/j/3", encode(Join(session=me, method="cmad", wanted=1)), me.encode())
                member.pump(0.1)
            sw.spawn_agent(["--want-id", "1"], name="agent-1-again")
            again = sw.dir / "agent-1-again.id"
            t_end = time.monotonic() + 60
            while not (again.is_file() and again.read_text().strip()):
                assert time.monotonic() < t_end, "the restarted agent 1 never became ready"
                member.pump(0.05)
            assert again.read_text().strip() == "1"
            out = sw.wait(timeout=120)
            member.close()
        except BaseException:
            print(sw.logs())
            raise
    assert out["steps"] == steps
    gone = _events(out, "gone", 1)
    assert gone and gone[0]["t"] - t_kill < lease, "a squatted token kept agent 1 alive"
    joins = _events(out, "join", 1)
    assert len(joins) == 2 and joins[1]["rejoin"], joins  # agent 1, then agent 1 again
    assert me not in {e["session"] for e in out["events"] if e["event"] == "join"}
    assert out["rejected_by_cause"].get("Join/impostor", 0) >= 1
    assert out["absent_actions"] >= 1 and out["impostor_actions"] == 0


@pytest.mark.slow
def test_a_squatted_hub_token_keeps_no_agent_once_the_hub_is_killed(tmp_path):
    s = scenario(3, 100000)
    with Swarm(s, workdir=tmp_path / "swarm", hub_args=["--pace", "0.01"]) as sw:
        sw.start()
        member = Hostile(sw.endpoint, tls_section(sw.credentials, "agent-2"), ("sc/o/2",))
        try:
            t_end = time.monotonic() + 60
            while member.obs is None:
                assert time.monotonic() < t_end, "no step seen"
                member.pump(0.05)
            member.token("sc/h")
            member.pump(0.5)
            t0 = time.monotonic()
            sw.hub.kill()
            sw.hub.wait()
            for a in sw.agents:
                a.wait(timeout=10.0)
            took = time.monotonic() - t0
        finally:
            member.close()
    assert took < 6.0, f"agents took {took:.1f} s to leave"


def test_the_egress_rules_hold_back_a_put_zenoh_would_route_to_a_member_it_is_not_for(tmp_path):
    """Real sessions: agent 2's session, its access control widened on ingress only so that
    agent 3's holder may declare a subscription to agent 2's Join key (the route Zenoh would
    have on a link whose declarations race: docs/ZENOH.md, "Security", egress). With the egress
    rules agent 3's holder receives nothing of it, while the telemetry for agent 3 arrives; the
    same sessions with the egress of before (any put of the swarm's to any member) deliver it.
    """
    from skycell.protocol.security import ALL_MESSAGES, NON_DATA, session_security
    from skycell.tools.swarm.zenoh_swarm import free_port

    d = credentials.init(tmp_path / "creds", 4, days=1)
    c2 = Credentials.from_dir(d, "agent-2")
    c3 = Credentials.from_dir(d, "agent-3")

    def run(old_egress: bool) -> set[str]:
        sec = session_security(c2, K.Keys("sc"), 4, router=False)
        acl = sec["access_control"]
        if old_egress:  # what every session had before: any message, data too, to members
            data = {r["id"] for r in acl["rules"] if r["flows"] == ["egress"]
                    and r["messages"] != NON_DATA}  # fmt: skip
            acl["rules"] = [r for r in acl["rules"] if r["id"] not in data]
            for r in acl["rules"]:
                if r["flows"] == ["egress"]:
                    r["messages"] = list(ALL_MESSAGES)
            acl["policies"] = [p for p in acl["policies"] if not set(p["rules"]) & data]
        acl["rules"].append({"id": "race", "messages": ["declare_subscriber"],
                             "flows": ["ingress"], "permission": "allow",
                             "key_exprs": ["sc/j/2"]})  # fmt: skip
        acl["policies"].append({"rules": ["race"], "subjects": ["cn-agent-3"]})
        port = free_port()
        cfg = zenoh_config("peer", [f"tls/127.0.0.1:{port}"], [], lease_s=1.0, security=sec)
        honest = ZenohBus.open(cfg)
        hcfg = zenoh_config("peer", [], [f"tls/127.0.0.1:{port}"], lease_s=1.0)
        hcfg.insert_json5("transport/link/tls", json.dumps(c3.tls()))
        hostile = ZenohBus.open(hcfg)
        got: list[str] = []
        for key in ("sc/j/2", "sc/t/3/2"):
            hostile.subscribe(key, lambda k, _p: got.append(k))
        try:
            t_end = time.monotonic() + 10
            while time.monotonic() < t_end and "sc/t/3/2" not in got:
                honest.publish("sc/j/2", b"join")
                honest.publish("sc/t/3/2", b"telemetry")
                hostile.pump(0.05)
            for _ in range(20):  # the Join's last chances
                honest.publish("sc/j/2", b"join")
                hostile.pump(0.02)
        finally:
            hostile.close()
            honest.close()
        return set(got)

    assert run(old_egress=False) == {"sc/t/3/2"}
    assert run(old_egress=True) == {"sc/t/3/2", "sc/j/2"}  # the check can see a leak
