"""Faults of the Zenoh swarm, with real processes on loopback: an agent SIGKILLed (seen gone
within one lease, its UAV hovers, the run completes) and restarted (it gets its id back), an
agent frozen with SIGSTOP (missed deadlines, not a stuck run), bytes that do not decode
(counted and dropped), a session claiming another agent's id (rejected and counted), and a
dead hub (the agents leave on their own). The first runs without credentials, so that a
foreign session can reach it; the second with (the default)."""

from __future__ import annotations

import os
import signal
import time

import pytest

from skycell.protocol import keys as K
from skycell.protocol.codec import decode, encode
from skycell.protocol.messages import Action, Observation
from skycell.protocol.zenoh_bus import ZenohBus, zenoh_config
from skycell.tools import scenario as sc
from skycell.tools.swarm.zenoh_swarm import Swarm

pytestmark = pytest.mark.slow


def scenario(method: str, n: int, steps: int, extra=()) -> sc.Scenario:
    return sc.load(
        "paper-gmm",
        [
            f"method={method}",
            f"uavs.count={n}",
            f"steps={steps}",
            "episodes=1",
            "users.0.count=30",
            "users.1.count=30",
            "swarm.lease_s=1.0",
            "swarm.action_deadline_s=0.5",
            "swarm.telemetry_deadline_s=0.25",
            *extra,
        ],
    )


class Spy:
    """A foreign Zenoh session on the swarm: watches agent 0's observations (the step)."""

    def __init__(self, endpoint: str):
        self.bus = ZenohBus.open(zenoh_config("peer", [], [endpoint], lease_s=1.0))
        self.step = -1
        self.last: Observation | None = None
        self.bus.subscribe(K.obs(0), self._on_obs)

    def _on_obs(self, _k: str, payload: bytes) -> None:
        self.last = decode(payload)
        self.step = self.last.step

    def wait_step(self, step: int, timeout: float = 60.0) -> None:
        t_end = time.monotonic() + timeout
        while self.step < step:
            assert time.monotonic() < t_end, f"stuck before step {step} (at {self.step})"
            self.bus.pump(0.05)

    def close(self) -> None:
        self.bus.close()


def _events(out: dict, kind: str, agent: int | None = None) -> list[dict]:
    return [
        e
        for e in out["events"]
        if e["event"] == kind and (agent is None or e.get("agent") == agent)
    ]


def test_kill_restart_freeze_garbage_impostor(tmp_path):
    n, steps, lease = 4, 260, 1.0
    s = scenario("cmad", n, steps)
    # without credentials (--insecure): the foreign session must get in for the garbage and
    # impostor parts, which test the checks that hold even then; what credentials add is
    # tests/test_zenoh_security.py
    with Swarm(s, workdir=tmp_path, hub_args=["--pace", "0.02"], secure=False) as sw:
        sw.start()
        spy = Spy(sw.endpoint)
        try:
            spy.wait_step(5)
            ids = {i: sw.agent_id(i) for i in range(n)}
            # 1. SIGKILL the agent with id 1; restart it a little later
            victim = next(i for i, j in ids.items() if j == 1)
            t_kill = time.time()
            sw.agents[victim].kill()
            spy.wait_step(spy.step + 40)
            sw.spawn_agent(["--want-id", "1"], name="agent-1-again")
            # 2. garbage on every key the hub and the agents listen to
            for _ in range(3):  # a few times: a foreign session's first puts may race
                for key in (K.action(0), K.join(), K.telemetry(2), K.obs(3), "sc/x/2"):
                    spy.bus.publish(key, b"\xc1 not msgpack")
                spy.bus.pump(0.05)
            # 3. an impostor: a valid action for agent 0 from another session
            spy.bus.pump(0.05)
            obs = spy.last
            spy.bus.publish(
                K.action(0),
                encode(Action(agent=0, episode=obs.episode, step=obs.step, index=0)),
                attachment=spy.bus.zid.encode(),
            )
            spy.bus.publish(
                K.action(0), encode(Action(agent=0, episode=obs.episode, step=obs.step, index=0))
            )
            spy.wait_step(spy.step + 20)
            # 4. freeze agent 2 for 2.5 s: missed deadlines, the steps go on
            frozen = next(i for i, j in ids.items() if j == 2)
            step0 = spy.step
            sw.agents[frozen].send_signal(signal.SIGSTOP)
            t_end = time.monotonic() + 2.5
            while time.monotonic() < t_end:
                spy.bus.pump(0.05)
            sw.agents[frozen].send_signal(signal.SIGCONT)
            assert spy.step > step0 + 2, "the run stalled while an agent was frozen"
            out = sw.wait(timeout=90)
        except BaseException:
            print(sw.logs())
            raise
        finally:
            spy.close()
    assert out["steps"] == steps, "the run did not complete"
    gone = _events(out, "gone", 1)
    assert gone and gone[0]["t"] - t_kill < lease, "SIGKILL not seen within one lease"
    rejoin = [e for e in _events(out, "join", 1) if e["rejoin"]]
    assert rejoin, "the restarted agent did not get its id back"
    assert out["absent_actions"] >= 10  # its UAV hovered while it was away
    assert out["missed_actions"] >= 1  # the frozen agent
    assert _events(out, "gone", 2), "the frozen agent outlived its lease"
    # the session check comes before decoding: garbage on an action key from a foreign
    # session is an impostor too
    assert out["impostor_actions"] >= 3
    assert out["rejected_by_cause"].get("message/malformed", 0) >= 1  # the Join garbage
    assert out["agent_rejected"] >= 2  # the telemetry and observation garbage
    # garbage on a report key from no member: refused before a byte of it is read
    assert out["rejected_by_cause"].get("Report/impostor", 0) >= 1


def test_agents_leave_when_the_hub_dies(tmp_path):
    s = scenario("cmad", 3, 100000)
    with Swarm(s, workdir=tmp_path, hub_args=["--pace", "0.01"]) as sw:
        sw.start()
        for i in range(3):
            sw.agent_id(i)
        time.sleep(0.5)
        t0 = time.monotonic()
        os.kill(sw.hub.pid, signal.SIGKILL)
        sw.hub.wait()
        for a in sw.agents:
            a.wait(timeout=8.0)
        took = time.monotonic() - t0
    assert took < 6.0, f"agents took {took:.1f} s to leave"


@pytest.mark.parametrize("secure", [True, False])
def test_agents_end_cleanly_when_the_hub_is_stopped_mid_step(tmp_path, secure):
    """`docker compose down`: SIGTERM to the hub mid-run. It sends End; every agent sends its
    final report and exits 0, even when a neighbour's telemetry for the step in progress
    arrives after End (it used to complete the step and crash on the spent ledger)."""
    s = scenario("cmad", 3, 100000)
    with Swarm(s, workdir=tmp_path, hub_args=["--pace", "0.002"], secure=secure) as sw:
        sw.start()
        for i in range(3):
            sw.agent_id(i)
        time.sleep(1.0)
        sw.hub.send_signal(signal.SIGTERM)
        assert sw.hub.wait(timeout=30) == 128 + signal.SIGTERM
        codes = [a.wait(timeout=30) for a in sw.agents]
        logs = sw.logs()
    assert codes == [0, 0, 0], logs
    assert "Traceback" not in logs
