"""Bounded resources over real Zenoh (docs/ZENOH.md, "Limits"): a hostile peer on loopback sends
12 MB msgpack maps on every key, replays agent 0's observations a thousand times, floods
telemetry for far-future steps and sends telemetry and observations no UAV of the run could
send. Each attack is refused and counted by cause, no agent sends a telemetry message more than
in a clean run, and the run is the clean run: the in-process swarm with the same seed (same
trajectory, same telemetry bytes link by link, same energy and coverage)."""

from __future__ import annotations

import inspect
import time

import msgpack
import numpy as np
import pytest
import zenoh

from skycell.protocol import keys as K
from skycell.protocol.codec import decode, encode
from skycell.protocol.messages import Observation, Telemetry
from skycell.protocol.zenoh_bus import ZenohBus, zenoh_config
from skycell.tools import scenario as sc
from skycell.tools.swarm.local_swarm import run_local
from skycell.tools.swarm.zenoh_swarm import Swarm

pytestmark = pytest.mark.slow

N, STEPS = 3, 100
# The limits are what stands once a peer is on the swarm: the swarm runs on plain TCP here so
# that a stranger gets that far (with credentials only a member would: tests/test_zenoh_faults)
PLAIN = {"secure": False} if "secure" in inspect.signature(Swarm).parameters else {}


class Hostile:
    """A foreign Zenoh session: records agent 0's observations as they go by."""

    def __init__(self, endpoint: str):
        self.bus = ZenohBus.open(zenoh_config("peer", [], [endpoint], lease_s=1.0))
        self.seen: list[bytes] = []
        self.pubs: dict[str, zenoh.Publisher] = {}
        self.bus.subscribe(K.obs(0), lambda _k, p: self.seen.append(p))

    def last(self) -> Observation:
        return decode(self.seen[-1])

    def wait_step(self, step: int, timeout: float = 60.0) -> None:
        t_end = time.monotonic() + timeout
        while not self.seen or self.last().step < step:
            assert time.monotonic() < t_end, f"stuck before step {step} (seen {len(self.seen)})"
            self.bus.pump(0.05)

    def put(self, key: str, payload: bytes, times: int = 1) -> None:
        """Puts that block rather than drop when the link is busy (Zenoh drops by default),
        so every attack arrives and is counted."""
        pub = self.pubs.get(key)
        if pub is None:
            pub = self.pubs[key] = self.bus.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK
            )
        for _ in range(times):
            pub.put(payload)
        self.bus.pump(0.0)


def test_a_hostile_peer_changes_nothing(tmp_path):
    s = sc.load(
        "paper-gmm",
        [
            "method=cmad", f"uavs.count={N}", f"steps={STEPS}", "seed=7", "episodes=1",
            "users.0.count=40", "users.1.count=40",
            "swarm.action_deadline_s=20.0", "swarm.telemetry_deadline_s=10.0",
        ],
    )  # fmt: skip
    traj_path = tmp_path / "traj.npy"
    huge = msgpack.packb({str(i): i for i in range(1_000_000)})  # 12 MB
    big = msgpack.packb({str(i): i for i in range(40_000)})  # 400 kB
    hub_args = ["--pace", "0.05", "--trajectory", str(traj_path)]
    with Swarm(s, workdir=tmp_path, hub_args=hub_args, **PLAIN) as sw:
        sw.start()
        bad = Hostile(sw.endpoint)
        try:
            bad.wait_step(5)
            # 1. maps on the keys hub and agents decode: of 12 MB, which Zenoh drops before
            # they are whole (transport/link/rx/max_message_size, about 1 MiB here), and of
            # 400 kB, which pass Zenoh's bound and reach the codec's
            for key in (K.join(), K.obs(1), K.telemetry(2), K.Keys().report(1)):
                bad.put(key, huge)
                bad.put(key, big)
            # 2. agent 0's observations again, many times over
            for data in bad.seen[-3:]:
                bad.put(K.obs(0), data, times=300)
            step = bad.last().step
            # 3. telemetry for far-future steps from every sender, to every agent
            flood = N * (N - 1) * 100
            for k in range(N):
                for t in range(step + 20, step + 120):
                    for j in range(N):
                        if j != k:
                            tel = Telemetry(j, 0, t, (100.0, 100.0, 100.0), 1, 1500.0)
                            bad.put(K.telemetry(k), encode(tel))
            # 4. values no UAV of this run can send
            now = bad.last().step
            for pos, energy in (((1e30, 1.0, 100.0), 10.0), ((1.0, 1.0, 100.0), 3e38)):
                bad.put(K.telemetry(1), encode(Telemetry(0, 0, now, pos, 1, energy)))
            forged = bad.last()
            fake = Observation(**{**_fields(forged), "step": now + 10, "pos": (1e30, 0.0, 100.0)})
            bad.put(K.obs(0), encode(fake))
            out = sw.wait(timeout=120)
        except BaseException:
            print(sw.logs())
            raise
        finally:
            bad.bus.close()
    ref = run_local(s, record_trajectory=True)
    hub_c, agent_c = out["rejected_by_cause"], out["agent_rejected_by_cause"]
    assert hub_c.get("message/too_big", 0) >= 1  # the Join key's map, unread
    assert out["impostor_messages"] >= 1  # the report key's: from no member, unread too
    assert agent_c.get("Observation/too_big", 0) >= 1
    assert agent_c.get("Telemetry/too_big", 0) >= 1
    assert agent_c.get("Observation/repeated", 0) >= 300
    # the flood: out of the window, or past the episode's last step (implausible); Zenoh's
    # publishers block instead of dropping, yet an agent that saw End reads no further
    window, implausible = agent_c.get("Telemetry/window", 0), agent_c["Telemetry/implausible"]
    assert window >= N * (N - 1) * 10 and window + implausible >= flood // 2
    assert agent_c.get("Observation/implausible", 0) >= 1
    # the run is the clean one
    assert out["missed_actions"] == 0 and out["missed_telemetry"] == 0
    assert np.array_equal(np.load(traj_path), [p for _e, _s, p in ref.trajectory])
    tot = ref.ledger.totals()
    assert out["overhead_messages"] == tot["messages"]  # no telemetry answered a replay
    assert out["overhead_payload_bits"] == tot["payload_bits"]
    want = {
        k: (c["messages"], c["payload_bits"], c["wire_bits"])
        for k, c in ref.ledger.per_link().items()
    }
    assert {(a, b): (m, p, w) for a, b, m, p, w in out["overhead_links"]} == want
    ep = ref.hub.counters.episode_summaries[0]
    assert out["total_energy_j"] == pytest.approx(ep["total_energy_j"], rel=1e-12)
    assert out["coverage_pct"] == pytest.approx(ep["coverage_pct"], rel=1e-12)


def _fields(o: Observation) -> dict:
    return {f: getattr(o, f) for f in o.__dataclass_fields__}
