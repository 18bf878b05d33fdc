"""Bounded resources, in-process (docs/ZENOH.md, "Limits"): a payload is measured before msgpack
reads it, early telemetry is kept for a small window of steps and one message per sender, an
observation is answered once, and values no UAV of the run could send are refused; every
refusal is counted by cause in the RejectLog. The same attacks over real Zenoh:
tests/test_zenoh_limits.py."""

from __future__ import annotations

import time

import msgpack
import pytest

from skycell.agent.config import AgentConfig
from skycell.agent.methods import make_policy
from skycell.agent.runtime import EARLY_STEPS, AgentMachine
from skycell.hub.bounds import bounds_of, largest_step_energy
from skycell.hub.coordinator import Coordinator
from skycell.hub.energy import StepEnergy
from skycell.hub.world import World
from skycell.protocol import keys as K
from skycell.protocol.bounds import Bounds
from skycell.protocol.codec import MAX_AGENTS, TAGS, decode, encode, max_size
from skycell.protocol.errors import ProtocolError
from skycell.protocol.messages import Action, Join, Observation, Telemetry
from skycell.protocol.rejects import RejectLog
from skycell.protocol.reports import decode_report, encode_report, report_max_bytes
from skycell.tools import scenario as sc

N = 4
BOUNDS = Bounds(
    width=1000.0, height=1000.0, h_min=50.0, h_max=300.0, battery_j=1278720.0,
    step_energy_max=3340.0, reach=20.0, steps=100, episodes=2, n_users=400,
)  # fmt: skip


def big_map(n: int = 1_000_000) -> bytes:
    """A 12 MB msgpack map: what a hostile peer sent the hub (0.6 s to decode)."""
    return msgpack.packb({str(i): i for i in range(n)})


def obs(step: int, episode: int = 0, agent: int = 0, **kw) -> Observation:
    f = dict(
        episode=episode, step=step, agent=agent, pos=(100.0, 200.0, 100.0), score=3,
        energy=1500.0, energy_used=1500.0 * step, energy_left=1e6, alive=True, executed=True,
        neighbours=(1, 2), audience=(1, 2), neighbourhood_score=7, score_free=3,
        fairness_free=0.5, n_users=400, done=False,
    )  # fmt: skip
    f.update(kw)
    return Observation(**f)


def tel(sender: int, step: int, episode: int = 0, **kw) -> Telemetry:
    f = dict(sender=sender, episode=episode, step=step, pos=(300.0, 300.0, 120.0), score=2,
             energy=1500.0)  # fmt: skip
    f.update(kw)
    return Telemetry(**f)


def machine(bounds: Bounds | None = BOUNDS) -> tuple[AgentMachine, list[tuple[str, bytes]]]:
    sent: list[tuple[str, bytes]] = []
    pol = make_policy("cmad", 0, N, 11, AgentConfig())
    m = AgentMachine(pol, lambda k, p: sent.append((k, p)), N, rejects=RejectLog(), bounds=bounds)
    return m, sent


def causes(rejects: RejectLog) -> dict[str, int]:
    return {f"{k}/{r}": n for (k, r), n in rejects.counts().items()}


# ---- sizes before decoding ----------------------------------------------------------------


def test_an_oversized_payload_is_refused_unread():
    data = big_map()
    assert len(data) > 10_000_000
    for expect in (Telemetry, Observation, (Join,), None):
        t0 = time.perf_counter()
        with pytest.raises(ProtocolError) as ei:
            decode(data, expect=expect, known_agents=range(N))
        took = time.perf_counter() - t0
        assert ei.value.reason == "too_big" and ei.value.field == "bytes"
        assert took < 0.005, f"{took * 1e3:.1f} ms: the payload was read"
    rejects = RejectLog()
    assert rejects.safe_decode(data, expect=Telemetry, known_agents=range(N)) is None
    assert causes(rejects) == {"Telemetry/too_big": 1}


def _widest(cls: type, n: int) -> list:
    """The largest legal message of `cls` as msgpack values: every int at 2**63, floats as
    float64, id lists full, strings at their longest."""
    big = 2**63
    widest = {
        Telemetry: [4, 1, n - 1, big, big, [999.0] * 3, big, 1.0, [1.0] * 3, big],
        Observation: [3, 1, big, big, n - 1, [999.0] * 3, big, 1.0, 1.0, 1.0, True, True,
                      list(range(n - 1)), list(range(n - 1)), big, big, 1.0, 2**64 - 1, False],
        Action: [5, 1, n - 1, big, big, -1, [999.0] * 3],
    }  # fmt: skip
    return widest[cls]


@pytest.mark.parametrize("cls", [Telemetry, Observation, Action])
@pytest.mark.parametrize("n", [2, 8, 300])
def test_the_bound_holds_the_largest_legal_message(cls, n):
    arr = _widest(cls, n)
    data = msgpack.packb(arr, use_single_float=False)
    assert len(data) <= max_size(cls, n)
    if cls is not Observation:  # (its widest ints break a cross-field rule, not the size)
        decode(data, expect=cls, known_agents=range(n))
    # a message that only the id lists make long is bounded by the swarm's size
    assert max_size(Observation, n) < max_size(Observation, MAX_AGENTS)
    assert max_size(Telemetry, n) < 200


def test_msgpack_limits_are_a_second_fence():
    # under the size bound, but a map where no message has one: refused by msgpack's limit
    data = msgpack.packb({"a": 1, "b": 2})
    with pytest.raises(ProtocolError) as ei:
        decode(data, expect=Telemetry, known_agents=range(N))
    assert ei.value.reason == "malformed"
    assert {max_size(c) for c in TAGS}  # every type has a bound


def test_reports_are_bounded_by_the_run():
    cap = report_max_bytes(N, episodes=2, steps=100)
    with pytest.raises(ProtocolError) as ei:
        decode_report(big_map(), 1, N, cap)
    assert ei.value.reason == "too_big"
    rows = [(0, t, 1, k, 33, 90) for t in range(20) for k in (0, 2, 3)]
    ok = encode_report("telemetry", 1, "s1", 0, (0, 19), rows)
    assert len(decode_report(ok, 1, N, cap)["rows"]) == len(rows)


# ---- the agent's buffers ------------------------------------------------------------------


def test_early_telemetry_is_bounded_per_sender_and_step_window():
    m, _sent = machine()
    m.on_observation(encode(obs(5)))
    assert m.busy
    flood = 0
    for step in range(6, 3000):  # every future step, from every other agent, twice
        for s in (1, 2, 3):
            for _ in range(2):
                m.on_telemetry(encode(tel(s, step)))
                flood += 1
    kept = sum(len(v) for v in m._early.values())
    assert sorted(m._early) == [(0, 6), (0, 7)]  # the next EARLY_STEPS steps only
    assert len(m._early) == EARLY_STEPS and kept == EARLY_STEPS * 3
    c = causes(m.rejects)
    assert c["Telemetry/repeated"] == EARLY_STEPS * 3  # the second copy of each kept one
    # past the episode's last step (100) the run's bounds refuse them first
    assert c["Telemetry/implausible"] == (3000 - 101) * 3 * 2
    assert c["Telemetry/window"] == flood - 2 * EARLY_STEPS * 3 - c["Telemetry/implausible"]
    m.on_telemetry(encode(tel(0, 6)))  # its own id: nobody else's telemetry says that
    assert causes(m.rejects)["Telemetry/unexpected"] == 1
    # what was kept is used when that step comes: step 6 needs no wait for 1 and 2
    m.on_telemetry(encode(tel(1, 5)))
    m.on_telemetry(encode(tel(2, 5)))
    assert not m.busy
    m.on_observation(encode(obs(6)))
    assert not m.busy and set(m.inbox) == {1, 2}


def test_the_window_spans_an_episode_boundary():
    m, _ = machine()
    m.on_observation(encode(obs(100, done=True)))
    m.on_telemetry(encode(tel(1, 0, episode=1)))  # a neighbour already in the next episode
    m.on_telemetry(encode(tel(1, 5, episode=1)))
    assert list(m._early) == [(1, 0)]
    assert causes(m.rejects) == {"Telemetry/window": 1}


def test_each_observation_is_answered_once():
    m, sent = machine()
    data = encode(obs(3))
    for _ in range(1000):
        m.on_observation(data)
    for s in (1, 2):
        m.on_telemetry(encode(tel(s, 3)))
    m.on_observation(encode(obs(2)))  # an older step
    tel_key = {K.telemetry(1), K.telemetry(2)}
    assert sum(k in tel_key for k, _ in sent) == 2  # one telemetry per audience member
    assert sum(k == K.action(0) for k, _ in sent) == 1
    assert causes(m.rejects) == {"Observation/repeated": 1000}
    assert m.counters.steps == 1


# ---- plausibility ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "bad,field",
    [
        (dict(pos=(1e30, 300.0, 120.0)), "pos[0]"),
        (dict(pos=(300.0, -5.0, 120.0)), "pos[1]"),
        (dict(pos=(300.0, 300.0, 301.0)), "pos[2]"),
        (dict(energy=3e38), "energy"),
        (dict(score=401), "score"),
        (dict(episode=2), "episode"),
    ],
)
def test_implausible_telemetry_is_refused_and_counted(bad, field):
    m, _ = machine()
    m.on_observation(encode(obs(5)))
    step = bad.pop("step", 5)
    m.on_telemetry(encode(tel(1, step, **bad)))
    assert causes(m.rejects) == {"Telemetry/implausible": 1}
    assert 1 in m.waiting  # not taken for agent 1's telemetry
    m.rejects = RejectLog()
    with pytest.raises(ProtocolError, match=field.replace("[", r"\[").replace("]", r"\]")):
        BOUNDS.check_telemetry(tel(1, step, **bad))


def test_values_at_the_bounds_pass_after_float32_rounding():
    m, _ = machine()
    m.on_observation(encode(obs(5, pos=(1000.0, 0.0, 300.0), energy_left=BOUNDS.battery_j)))
    m.on_telemetry(encode(tel(1, 5, pos=(0.0, 1000.0, 50.0), energy=BOUNDS.step_energy_max)))
    assert m.rejects.total == 0 and m.waiting == {2}


@pytest.mark.parametrize(
    "bad",
    [dict(pos=(1e30, 1.0, 100.0)), dict(energy_left=3e38), dict(n_users=5), dict(step=101)],
)
def test_implausible_observations_are_refused(bad):
    m, sent = machine()
    m.on_observation(encode(obs(5, **bad) if "step" not in bad else obs(**bad)))
    assert causes(m.rejects) == {"Observation/implausible": 1}
    assert sent == [] and m.obs is None
    m.on_observation(encode(obs(5)))  # the genuine one is still answered
    assert m.obs is not None and m.obs.step == 5


def test_the_hub_refuses_implausible_actions():
    s = sc.load("paper-gmm", ["uavs.count=3", "steps=5", "episodes=1", "users.0.count=20",
                              "users.1.count=20"])  # fmt: skip
    sent: list = []
    hub = Coordinator(World(s.world, seeds=[1]), 1, lambda k, p: sent.append(k),
                      bounds=bounds_of(s.world, 1))  # fmt: skip
    hub.start_episode()
    far = Action(agent=1, episode=0, step=0, move=(1e30, 0.0, 0.0))
    hub.on_action(K.action(1), encode(far))
    assert causes(hub.rejects) == {"Action/implausible": 1}
    assert 1 in hub.pending  # waited for still: a corrected action, or the deadline
    hub.on_action(K.action(1), encode(Action(agent=1, episode=0, step=0, move=(20.0, 0, 0))))
    assert 1 not in hub.pending


def test_the_hub_derives_the_bounds_from_its_world():
    s = sc.load("paper-gmm", [])
    b = bounds_of(s.world, s.episodes)
    assert (b.width, b.height, b.h_min, b.h_max) == (1000.0, 1000.0, 50.0, 300.0)
    assert b.battery_j == pytest.approx(16 * 22.2 * 3600)
    assert b.steps == 1500 and b.episodes == 250 and b.n_users == 400
    # no executable step costs more than the bound: the 7 moves and random 3D ones
    import numpy as np

    rng = np.random.default_rng(0)
    d = rng.normal(size=(20000, 3))
    d *= (rng.random((20000, 1)) * b.reach) / np.linalg.norm(d, axis=1, keepdims=True)
    e = StepEnergy(s.world.dt, s.world.energy).largest(d)
    assert e <= b.step_energy_max == largest_step_energy(s.world)
    assert s.agent.state.e_ref <= b.step_energy_max
    assert Bounds.from_welcome({"bounds": b.to_dict()}) == b
    assert Bounds.from_welcome({}) is None  # an older hub: no bounds, no checks
