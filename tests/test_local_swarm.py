"""The in-process swarm: hub and agent state machines exchanging the codec's bytes."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from skycell.agent.runtime import AgentMachine
from skycell.protocol import keys
from skycell.protocol.codec import encode
from skycell.protocol.messages import Action, Telemetry
from skycell.tools import scenario as sc
from skycell.tools.summary import UP_SUMMARY_KEYS
from skycell.tools.swarm.local_swarm import run_local
from skycell.tools.swarm.up import run_up

SMALL = ["steps=25", "episodes=1", "users.0.count=60", "users.1.count=60"]


def small(method: str, *extra: str):
    return sc.load("paper-gmm", [*SMALL, f"method={method}", *extra])


def test_same_seed_same_run_and_other_seed_differs():
    a = run_local(small("random"), record_trajectory=True)
    b = run_local(small("random"), record_trajectory=True)
    c = run_local(small("random", "seed=5"), record_trajectory=True)
    pa = np.stack([p for _, _, p in a.trajectory])
    pb = np.stack([p for _, _, p in b.trajectory])
    pc = np.stack([p for _, _, p in c.trajectory])
    assert pa.shape == (26, 8, 3)
    assert np.array_equal(pa, pb)
    assert not np.array_equal(pa, pc)
    # random moves: the UAVs really went somewhere
    assert np.abs(pa[-1] - pa[0]).max() > 1.0


def test_telemetry_goes_only_to_neighbours_and_is_accounted_exactly(monkeypatch):
    seen: list[tuple[int, int, int, tuple[int, ...]]] = []
    sizes: list[int] = []
    original = AgentMachine.on_telemetry

    def spy(self, payload):
        from skycell.protocol.codec import decode

        tel = decode(payload, expect=Telemetry)
        assert self.obs is not None
        seen.append((tel.sender, self.agent_id, tel.step, self.obs.neighbours))
        sizes.append(len(payload))
        original(self, payload)

    monkeypatch.setattr(AgentMachine, "on_telemetry", spy)
    run = run_local(small("cmad", "comms.range_m=300", "comms.max_neighbours=2"))
    assert seen, "CMAD-DDQN sent no telemetry at all"
    for sender, receiver, _step, neighbours in seen:
        assert sender != receiver
        assert sender in neighbours, f"{receiver} got telemetry from non-neighbour {sender}"
    # every message is accounted once, with its encoded size
    tot = run.ledger.totals()
    assert tot["messages"] == len(seen)
    assert tot["payload_bits"] == 8 * sum(sizes)
    per_link = run.ledger.per_link()
    assert sum(v["messages"] for v in per_link.values()) == len(seen)
    assert all(r in {rr for (_s, rr) in per_link} for _, r, _, _ in seen)


def test_ledger_equals_bytes_that_crossed_the_bus(monkeypatch):
    from skycell.protocol import bus as busmod

    buses = []
    real = busmod.LocalBus

    class Spy(real):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            buses.append(self)

    monkeypatch.setattr("skycell.tools.swarm.local_swarm.LocalBus", Spy)
    run = run_local(small("cmad"))
    bus = buses[0]
    tele = {k: v for k, v in bus.bytes_published.items() if k.startswith("sc/t/")}
    wire = {k: v for k, v in bus.wire_bytes_published.items() if k.startswith("sc/t/")}
    tot = run.ledger.totals()
    assert tot["payload_bits"] == 8 * sum(tele.values()) > 0
    assert tot["wire_bits"] == 8 * sum(wire.values())


@pytest.mark.parametrize("method", ["random", "hover", "mad"])
def test_methods_without_messages_have_zero_overhead(method):
    out = run_up(small(method), transport="local", progress=False)
    assert out["overhead_payload_bits"] == 0 and out["overhead_wire_bits"] == 0
    assert out["steps"] == 25 and out["agents"] == 8 and out["method"] == method


def test_summary_has_the_promised_keys_and_sane_values():
    out = run_up(small("cmad"), transport="local", progress=False)
    for key in UP_SUMMARY_KEYS:
        assert key in out, key
    assert out["overhead_wire_bits"] > out["overhead_payload_bits"] > 0
    # 8 UAVs for 25 steps spend at least the hover energy of 25 steps each... minus nothing
    assert out["total_energy_j"] >= 8 * 25 * 125.0
    assert out["missed_actions"] == 0 and out["missed_telemetry"] == 0
    assert out["paper_bound_bits_per_uav_step"] >= out["overhead_bits_per_uav_step"]


def _inject(run_hook):
    """Run a small random swarm, calling run_hook(hub, bus_publish) at step 3."""
    from skycell.protocol import bus as busmod

    holder = {}
    real = busmod.LocalBus

    class Grab(real):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            holder["bus"] = self
            holder["ep"] = self.endpoint("intruder")

    def on_step(hub, info):
        if info.step == 3:
            run_hook(hub, holder["ep"].publish)

    import skycell.tools.swarm.local_swarm as ls

    old = ls.LocalBus
    ls.LocalBus = Grab
    try:
        return run_local(small("random"), on_step=on_step)
    finally:
        ls.LocalBus = old


def test_bad_messages_are_rejected_counted_and_the_run_goes_on():
    def hook(hub, publish):
        good = Action(agent=0, episode=0, step=3, index=6)
        raw = msgpack.unpackb(encode(good))
        publish(keys.action(1), b"\xc1\xc1 not msgpack")  # malformed
        publish(keys.action(1), msgpack.packb([raw[0], 99, *raw[2:]]))  # wrong version
        publish(
            keys.action(1), encode(Action(agent=1, episode=0, step=3, move=(0.0, 0.0, 0.0)))[:-1]
        )  # truncated
        unknown = list(raw)
        unknown[2] = 42  # agent id 42 in an 8-UAV swarm
        publish(keys.action(1), msgpack.packb(unknown))
        nan = msgpack.unpackb(encode(Action(agent=2, episode=0, step=3, move=(1.0, 0.0, 0.0))))
        nan[-1] = [math.nan, 0.0, 0.0]
        publish(keys.action(2), msgpack.packb(nan))
        publish(keys.obs(0), b"\x00")  # garbage to an agent
        publish(keys.telemetry(0), msgpack.packb([4, 1, "x"]))  # wrong arity/types

    run = _inject(hook)
    assert run.hub.finished and run.hub.counters.world_steps == 25
    assert run.rejects.total == 7
    reasons = {r for (_k, r) in run.rejects.counts()}
    assert {"malformed", "version", "unknown_agent", "nonfinite"} <= reasons


def test_an_action_on_another_agents_key_is_an_impostor():
    def hook(hub, publish):
        publish(keys.action(4), encode(Action(agent=3, episode=0, step=3, index=0)))

    run = _inject(hook)
    assert run.hub.counters.impostor_actions == 1
    assert run.rejects.total == 1
