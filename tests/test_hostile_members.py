"""Members who lie in their reports, and an outsider's End in an insecure swarm (docs/ZENOH.md,
"Security"), on loopback with a real hub process and real Zenoh sessions.

Each member is a Zenoh session of the test holding that member's own certificate (made by the
Swarm for the run): it joins as its agent, declares its token, answers every observation with a
hover, as an agent process does, and at End sends the final report the test gives it. One of
them reports honestly; the others send what issue 23 found crashing or falsifying the summary.
The hub must write its summary, count only what fits what it saw itself, flag every other
figure by field and mark the accounting incomplete; the recording says the same to
`skycell overhead`.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import pytest

from skycell.protocol import keys as K
from skycell.protocol.accounting import Ledger
from skycell.protocol.codec import decode, encode
from skycell.protocol.messages import Action, End, Join, Observation
from skycell.protocol.reports import pack_rows
from skycell.protocol.zenoh_bus import ZenohBus, zenoh_config
from skycell.tools import scenario as sc
from skycell.tools.recording.overhead import format_report, report
from skycell.tools.swarm.zenoh_swarm import Swarm, skycell_cmd

KEYS = K.Keys()
INT32_MAX = 2**31 - 1


def scenario(n: int, steps: int, method: str = "cmad") -> sc.Scenario:
    return sc.load(
        "paper-gmm",
        [
            f"method={method}", f"uavs.count={n}", f"steps={steps}", "episodes=1", "seed=3",
            "users.0.count=20", "users.1.count=20", "swarm.action_deadline_s=2.0",
            "swarm.telemetry_deadline_s=0.5", "swarm.join_timeout_s=60",
        ],
    )  # fmt: skip


class Member:
    """A session with agent j's certificate that takes part in the run as agent j."""

    def __init__(self, endpoint: str, creds: Path, j: int):
        cfg = zenoh_config("peer", [], [endpoint], lease_s=1.0)
        tls = {"verify_name_on_connect": False, "root_ca_certificate": str(creds / "ca.pem"),
               "enable_mtls": True}  # fmt: skip
        key, cert = str(creds / f"agent-{j}.key"), str(creds / f"agent-{j}.pem")
        tls.update(connect_private_key=key, connect_certificate=cert)
        tls.update(listen_private_key=key, listen_certificate=cert)
        cfg.insert_json5("transport/link/tls", json.dumps(tls))
        self.bus = ZenohBus.open(cfg)
        self.j = j
        self.zid = self.bus.zid
        self.att = self.zid.encode()
        self.obs: list[Observation] = []
        self.welcomed = False
        self.ended = False
        self.seq = 0
        self.bus.subscribe(KEYS.welcome(str(j)), self._on_welcome)
        self.bus.subscribe(KEYS.obs(j), self._on_obs)
        self.bus.subscribe(KEYS.end(), self._on_end)
        self.on_first_obs = None  # a report to put when the first observation comes
        self.final: dict | None = None  # the final report it sent
        self.ledger: Ledger | None = None  # and the ledger of its rows

    def _on_welcome(self, _key: str, payload: bytes) -> None:
        self.welcomed = decode(payload).agent == self.j

    def _on_obs(self, _key: str, payload: bytes) -> None:
        o = decode(payload)
        self.obs.append(o)
        if len(self.obs) == 1 and self.on_first_obs is not None:
            self.put_report(self.on_first_obs)
        act = Action(agent=self.j, episode=o.episode, step=o.step, index=6)
        self.bus.publish(KEYS.action(self.j), encode(act), attachment=self.att)

    def _on_end(self, _key: str, payload: bytes) -> None:
        self.ended = True

    def join(self) -> None:
        join = encode(Join(session=self.zid, method="any", wanted=self.j))
        t_end = time.monotonic() + 30
        while not self.welcomed:
            assert time.monotonic() < t_end, f"agent {self.j} never welcomed"
            self.bus.publish(KEYS.join_as(self.j), join, attachment=self.att)
            self.pump(0.2)
        self.bus.declare_token(KEYS.live(self.j))

    def pump(self, seconds: float) -> None:
        t_end = time.monotonic() + seconds
        while True:
            self.bus.pump(0.0)
            if time.monotonic() >= t_end:
                return
            time.sleep(0.005)

    def put_report(self, fields: dict) -> None:
        rep = {"agent": self.j, "session": self.zid, "seq": self.seq, **fields}
        self.seq += 1
        self.bus.publish(KEYS.report(self.j), msgpack.packb(rep, use_bin_type=True), self.att)

    def honest(self) -> tuple[dict, Ledger]:
        """A true final report of what this member did: telemetry of 40 bytes to every
        member its observations listed in their audience, counters that fit them."""
        led = Ledger()
        led.rows = []
        for o in self.obs:
            for k in o.audience:
                led.record(o.episode, o.step, self.j, k, 40, KEYS.telemetry(k))
        waits = sum(len(o.neighbours) for o in self.obs)
        last = (self.obs[-1].episode, self.obs[-1].step)
        rep = {
            "kind": "final", "through": list(last), "rows": pack_rows(led.rows),
            "ledger": led.to_dict(),
            "counters": {"missed_telemetry": waits // 2, "late_telemetry": waits // 4,
                         "unexpected_telemetry": 0, "steps": len(self.obs)},
            "rejected": 2, "rejected_by_cause": {"Telemetry/range": 2},
            "timing": {"compute_s": 0.05, "telemetry_wait_s": 0.01, "steps": len(self.obs)},
        }  # fmt: skip
        return rep, led

    def close(self) -> None:
        self.bus.close()


def until_hub_ends(sw: Swarm, members, reporting=None, timeout: float = 90.0) -> None:
    """Pump every member until the hub exits; each of `reporting` (default: every member)
    sends its honest final report once the run has ended."""
    reporting = list(members) if reporting is None else list(reporting)
    t_end = time.monotonic() + timeout
    while sw.hub.poll() is None:
        assert time.monotonic() < t_end, sw.logs()
        for m in members:
            m.bus.pump(0.0)
        for m in reporting:
            if m.ended and m.final is None:
                m.final, m.ledger = m.honest()
                m.put_report(m.final)
        time.sleep(0.002)


def fly(sw: Swarm, finals: dict[int, object], early: dict[int, dict] | None = None):
    """The hub of `sw` with one Member per agent; at End member j sends its honest final
    report with finals[j]'s fields in place of the true ones ("honest": none; _DROP: the field
    left out); early[j] goes when its first observation comes. Returns the hub's summary and
    the members (each with the `final` it sent and the `ledger` of its rows)."""
    sw.start_hub()
    members = []
    try:
        members = [Member(sw.endpoint, sw.credentials, j) for j in range(sw.n)]
        for m in members:
            m.on_first_obs = (early or {}).get(m.j)
            m.join()
        sent = set()
        t_end = time.monotonic() + 90
        while sw.hub.poll() is None:
            assert time.monotonic() < t_end, sw.logs()
            for m in members:
                m.bus.pump(0.0)
                if m.ended and m.j not in sent:
                    sent.add(m.j)
                    base, m.ledger = m.honest()
                    fields = base if finals[m.j] == "honest" else {**base, **finals[m.j]}
                    m.final = {k: v for k, v in fields.items() if v is not _DROP}
                    m.put_report(m.final)
            time.sleep(0.002)
        try:
            return sw.wait(timeout=30), members
        except BaseException:
            print(sw.logs())
            raise
    finally:
        for m in members:
            m.close()


_DROP = object()  # a field left out of the report


def flagged(out: dict) -> dict[int, set[str]]:
    got: dict[int, set[str]] = {}
    for e in out["reports_flagged"]:
        got.setdefault(e["agent"], set()).add(e["field"])
    return got


@pytest.mark.slow
def test_a_members_mistyped_report_neither_crashes_the_summary_nor_counts(tmp_path):
    """Issue 23, item 1: `counters` a string or missing, a `timing` value a string or a list,
    `rejected` a string, `missed_telemetry` a string. The old hub raised in run_summary and
    wrote no summary.json; now each report is refused (or its figure flagged) by field."""
    finals = {
        0: "honest",
        1: {"counters": "lots"},
        2: {"counters": _DROP},
        3: {"timing": {"compute_s": "fast"}},
        4: {"timing": {"compute_s": [1.0, 2.0]}},
        5: {"rejected": "many"},
        6: {"counters": {"missed_telemetry": "lots", "late_telemetry": 0}},
    }
    log = tmp_path / "run.mcap"
    with Swarm(scenario(7, 12), workdir=tmp_path / "sw", log=str(log)) as sw:
        out, members = fly(sw, finals)
    assert sw.hub_rc == 0 and out["steps"] == 12
    assert flagged(out) == {
        1: {"counters"}, 2: {"counters"}, 3: {"timing.compute_s"}, 4: {"timing.compute_s"},
        5: {"rejected"}, 6: {"counters.missed_telemetry"},
    }  # fmt: skip
    by = {e["agent"]: e for e in out["reports_flagged"]}
    assert by[1]["reason"] == "type" and by[1]["left_out"] == "the whole report"
    assert by[2]["reason"] == "implausible" and by[2]["left_out"] == "this figure"  # missing
    assert "must be a finite number" in by[4]["detail"] and "list" in by[4]["detail"]
    assert out["accounting_complete"] is False
    # only what passed is summed: the honest member's figures, and member 2's (counters
    # missing, the rest fine); a refused report is lost, its session said so
    assert out["missed_telemetry"] == members[0].final["counters"]["missed_telemetry"]
    assert out["agent_rejected"] == 2 + 2
    assert out["agent_timing_s"]["compute_s"] == pytest.approx(0.05 * 2)
    assert {e["agent"] for e in out["reports_lost"]} == {1, 3, 4, 5, 6}
    assert out["rejected_by_cause"].get("Report/type", 0) >= 5
    # the recording holds the same events; the overhead of it is not complete
    oh = report(log)
    assert not oh["complete"]
    text = format_report(oh)
    assert "INCOMPLETE: agent 1" in text and "counters" in text


@pytest.mark.slow
def test_a_members_falsified_figures_are_flagged_and_left_out(tmp_path):
    """Issue 23, item 2: missed_telemetry 1e12, rejected -1e9, compute_s 1e300, rows of 2**31
    payload bytes (the summary showed 3.76e13 overhead bits), rows for a step the hub has not
    run, rows claiming more wire bytes than the accounting gives. The old hub summed them
    all; now each is held against what the hub saw, flagged by field and left out, and the
    overhead is exactly the honest member's own accounting."""
    n = 7

    def rows(j: int, step: int, payload: int, wire_extra: int = 0, count: int = 1) -> bytes:
        k = (j + 1) % n
        wire = min(payload + len(KEYS.telemetry(k)) + 7 + wire_extra, INT32_MAX)
        return pack_rows([(0, step, j, k, payload, wire)] * count)

    early = {  # batches put at the first observation (step 0)
        4: {"kind": "telemetry", "through": [0, 0], "rows": rows(4, 0, INT32_MAX, count=20)},
        5: {"kind": "telemetry", "through": [0, 9], "rows": rows(5, 9, 40)},  # not run yet
        6: {"kind": "telemetry", "through": [0, 0], "rows": rows(6, 0, 40, wire_extra=10**6)},
    }
    finals = {
        0: "honest",
        1: {"counters": {"missed_telemetry": 10**12, "late_telemetry": 0}},
        2: {"rejected": -(10**9), "rejected_by_cause": {}},
        3: {"timing": {"compute_s": 1e300, "steps": 3}},
        4: "honest",
        5: "honest",
        6: "honest",
    }
    log = tmp_path / "run.mcap"
    with Swarm(scenario(n, 12), workdir=tmp_path / "sw", log=str(log)) as sw:
        out, members = fly(sw, finals, early)
    assert sw.hub_rc == 0 and out["steps"] == 12
    # none of the claims is in the totals; the true figures are
    finals_sent = [m.final for m in members]
    missed = [f["counters"]["missed_telemetry"] for f in finals_sent]
    assert out["missed_telemetry"] == sum(missed) - missed[1] < 10**6
    assert out["agent_rejected"] == 2 * (n - 1)  # all but member 2's
    assert out["rejected_messages"] >= 0
    assert out["agent_timing_s"]["compute_s"] == pytest.approx(0.05 * (n - 1))
    assert out["agent_timing_s"]["steps"] == sum(f["timing"]["steps"] for f in finals_sent)
    # the overhead: every member's own true rows (their final reports), none of the batches
    # the hub refused, so exactly what the members' ledgers hold
    tot = Ledger.merged(m.ledger for m in members).totals()
    assert out["overhead_payload_bits"] == tot["payload_bits"] < 10**7
    assert out["overhead_messages"] == tot["messages"] > 0
    got = flagged(out)
    assert got == {
        1: {"counters.missed_telemetry"}, 2: {"rejected"}, 3: {"timing.compute_s"},
        4: {"rows.payload_bytes"}, 5: {"through"}, 6: {"rows.wire_bytes"},
    }, out["reports_flagged"]  # fmt: skip
    assert out["accounting_complete"] is False
    oh = report(log)
    assert oh["overhead_payload_bits"] == out["overhead_payload_bits"]
    assert not oh["complete"]
    problems = {p["agent"] for p in oh["report_problems"] if p["kind"] == "report_invalid"}
    assert problems == {4, 5, 6}  # rows refused; a bad counter leaves the overhead whole
    text = format_report(oh)
    assert "INCOMPLETE: agent 4" in text and "rows.payload_bytes" in text


@pytest.mark.slow
def test_a_forged_end_in_an_insecure_swarm_stops_the_run_marked(tmp_path):
    """Issue 23, item 5: `skycell up --insecure` warns at start; an End from an outsider (a
    plain Zenoh session on the hub's port) made every agent leave, the rest of the run hovered
    and `up` exited 0. Now the hub sees an End it did not send, stops the run with the summary
    marked, and `up` exits 5 with a loud line."""
    out_json = tmp_path / "summary.json"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    cmd = skycell_cmd() + [
        "up", "--insecure", "--agents", "2", "--method", "random", "--steps", "100000",
        "--set", "users.0.count=10", "--set", "users.1.count=10", "--set", "swarm.lease_s=1.0",
        "--no-log", "--summary-json", str(out_json), "--quiet",
    ]  # fmt: skip
    up = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                          cwd=tmp_path, env=env, start_new_session=True)  # fmt: skip
    attacker = None
    try:
        port = _hub_port(up.pid)
        cfg = zenoh_config("peer", [], [f"tcp/127.0.0.1:{port}"], lease_s=1.0)
        attacker = ZenohBus.open(cfg)
        seen: list[str] = []
        attacker.subscribe("sc/o/*", lambda k, _p: seen.append(k))
        t_end = time.monotonic() + 120
        while len(seen) < 20:  # the run is under way
            assert time.monotonic() < t_end and up.poll() is None, "no steps seen"
            attacker.pump(0.05)
        for _ in range(3):
            attacker.session.put("sc/e", encode(End(reason="forged")))
            attacker.pump(0.1)
        stdout, stderr = up.communicate(timeout=60)
    finally:
        if attacker is not None:
            attacker.close()
        if up.poll() is None:
            os.killpg(up.pid, 9)
            up.wait()
    assert up.returncode == 5, stderr  # it was 0: a run stopped by an outsider, unmarked
    out = json.loads(out_json.read_text())
    assert out["interrupted"] == "forged End" and out["security"] == "off"
    assert out["forged_ends"] >= 1 and 0 < out["steps"] < 100000
    assert any(e["event"] == "forged_end" for e in out["events"])
    assert "an End its hub did not send stopped the run" in stderr and "Traceback" not in stderr
    assert "INTERRUPTED: forged End" in stdout and "OFF (--insecure" in stdout
    assert "WARNING: --insecure" in stderr


@pytest.mark.slow
def test_hub_and_agent_warn_when_insecure(tmp_path):
    """`skycell hub --insecure` and `skycell agent --insecure` say so first, on stderr."""
    with socket.socket() as busy:  # a port taken: each process stops at once after its start
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        for argv in (
            ["hub", "--insecure", "--agents", "1", "--steps", "1", "--listen",
             f"tcp/127.0.0.1:{port}"],
            ["agent", "--insecure", "--connect", f"tcp/127.0.0.1:{port}", "--listen",
             f"tcp/127.0.0.1:{port}", "--join-timeout", "1"],
        ):  # fmt: skip
            res = subprocess.run(skycell_cmd() + argv, capture_output=True, text=True,
                                 timeout=120, cwd=tmp_path)  # fmt: skip
            assert res.returncode != 0
            assert res.stderr.startswith(f"skycell {argv[0]}: WARNING: --insecure"), res.stderr


def _hub_port(up_pid: int, timeout: float = 60.0) -> int:
    """The port of the hub `skycell up` started (its --listen), from /proc."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        for d in Path("/proc").iterdir():
            if not d.name.isdigit():
                continue
            try:
                argv = (d / "cmdline").read_bytes().split(b"\0")
                stat = (d / "stat").read_text()
            except OSError:
                continue
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            if ppid == up_pid and b"hub" in argv and b"--listen" in argv:
                return int(argv[argv.index(b"--listen") + 1].decode().rsplit(":", 1)[1])
        time.sleep(0.1)
    raise AssertionError("no hub started")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q", "-n", "0"]))
