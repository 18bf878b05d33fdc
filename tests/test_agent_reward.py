"""Rewards (docs/MODEL.md: State and reward, MADDPG) and how the DDQN policies turn messages into
transitions."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from skycell.agent.config import AgentConfig, DDQNConfig, StateConfig
from skycell.agent.methods import CmadPolicy, MadPolicy
from skycell.agent.reward import (
    Snapshot,
    ddqn_reward,
    maddpg_reward,
    neighbourhood_score_cmad,
)
from skycell.protocol.messages import Observation, Telemetry


def obs(step=1, score=10, energy=150.0, neighbours=(), agent=0, pos=(500.0, 500.0, 100.0),
        **kw) -> Observation:  # fmt: skip
    base = dict(
        episode=0, step=step, agent=agent, pos=pos, score=score, energy=energy,
        energy_used=0.0, energy_left=1e6, alive=True, executed=True, neighbours=tuple(neighbours),
        audience=tuple(neighbours), neighbourhood_score=0, score_free=0, fairness_free=0.0,
        n_users=400, done=False,
    )  # fmt: skip
    base.update(kw)
    return Observation(**base)


def tel(sender, step=1, score=5, energy=150.0, pos=(600.0, 500.0, 100.0), **kw) -> Telemetry:
    return Telemetry(sender=sender, episode=0, step=step, pos=pos, score=score, energy=energy, **kw)


def test_three_terms_on_a_sequence():
    seq = [Snapshot(10, 168.48, 30), Snapshot(12, 125.78, 31), Snapshot(12, 125.78, 31),
           Snapshot(9, 176.35, 40)]  # fmt: skip
    terms = [ddqn_reward(a, b) for a, b in zip(seq, seq[1:], strict=False)]
    assert [t.s for t in terms] == [1.0, 0.0, -1.0]
    assert [t.u for t in terms] == [1.0, -1.0, 1.0]  # C_o rose, equal (not a rise), rose
    assert terms[0].w == pytest.approx((168.48 - 125.78) / (168.48 + 125.78))
    assert terms[1].w == 0.0
    assert terms[2].w == pytest.approx((125.78 - 176.35) / (125.78 + 176.35))
    assert terms[0].total == pytest.approx(2.0 + terms[0].w)


def test_first_step_rule_and_zero_energy_guard():
    t = ddqn_reward(None, Snapshot(50, 168.48, 99))
    assert (t.u, t.w, t.s) == (-1.0, 0.0, 0.0)
    assert ddqn_reward(Snapshot(0, 0.0, 0), Snapshot(0, 0.0, 0)).w == 0.0


def test_cmad_c_o_from_telemetry_mad_from_hub():
    o = obs(score=10, neighbours=(1, 2, 3), neighbourhood_score=77)
    inbox = {1: tel(1, score=5), 2: tel(2, score=7, step=0), 4: tel(4, score=100)}
    assert neighbourhood_score_cmad(o, inbox) == 15  # 2 stale, 3 missing, 4 not listed
    cfg = AgentConfig()
    assert CmadPolicy(0, 5, 0, cfg).c_o(o, inbox) == 15
    assert MadPolicy(0, 5, 0, cfg).c_o(o, inbox) == 77


def _cfg() -> AgentConfig:
    """Eq. 9-10 (agent.reward = "paper"): these tests spell out its transitions."""
    ddqn = DDQNConfig(hidden=(8,), batch_size=4, learning_starts=4, buffer_size=64)
    return AgentConfig(reward="paper", ddqn=ddqn)


def _stored(policy):
    rb = policy.learner.replay
    return {k: v[: len(rb)] for k, v in rb.data.items()}


def test_policy_transitions_rewards_truncation():
    p = MadPolicy(0, 2, 0, _cfg())
    p.learning = True
    scores, energies, c_o = [10, 12, 12, 11], [168.48, 125.78, 125.78, 170.0], [20, 25, 25, 30]
    for t in range(4):
        o = obs(step=t, score=scores[t], energy=energies[t], neighbourhood_score=c_o[t],
                done=(t == 3))  # fmt: skip
        if o.done:
            p.end_episode(o, {})
        else:
            a = p.act(o, {})
            assert 0 <= a.index < 7 and a.step == t
    d = _stored(p)
    assert len(d["reward"]) == 3  # 0->1, 1->2, 2->3 (the last closed by end_episode)
    w = [(energies[t] - energies[t + 1]) / (energies[t] + energies[t + 1]) for t in range(3)]
    expected = [1 + w[0] + 1, -1 + w[1] + 0, 1 + w[2] - 1]
    np.testing.assert_allclose(d["reward"], expected, rtol=1e-6)
    assert d["terminal"].tolist() == [0.0, 0.0, 0.0]  # truncation bootstraps
    np.testing.assert_array_equal(d["next_state"][:-1], d["state"][1:])
    assert p.learner.episode == 1


def test_death_is_terminal_then_nothing_is_stored():
    p = CmadPolicy(0, 2, 0, _cfg())
    p.learning = True
    p.act(obs(step=0), {})
    p.act(obs(step=1), {})
    a = p.act(obs(step=2, alive=False), {})
    assert a.index == 6
    for t in (3, 4):
        assert p.act(obs(step=t, alive=False), {}).index == 6
    p.end_episode(obs(step=5, alive=False, done=True), {})
    d = _stored(p)
    assert d["terminal"].tolist() == [0.0, 1.0]
    # the next episode starts afresh and learns again
    p.act(dataclasses.replace(obs(step=0), episode=1), {})
    p.act(dataclasses.replace(obs(step=1), episode=1), {})
    assert len(p.learner.replay) == 3


def test_evaluation_stores_nothing_and_keeps_epsilon():
    p = CmadPolicy(0, 2, 0, _cfg())
    for t in range(3):
        p.act(obs(step=t), {})
    p.end_episode(obs(step=3, done=True), {})
    assert len(p.learner.replay) == 0 and p.learner.episode == 0


# ------------------------------------------------------------------ MADDPG reward


def test_maddpg_reward_uses_interference_free_coverage():
    o = obs(score=1, score_free=30, fairness_free=0.5, energy=150.0, neighbours=(1, 2))
    inbox = {1: tel(1, score=0, score_free=50, energy=130.0), 2: tel(2, score_free=20, step=0)}
    r = maddpg_reward(o, inbox, (500.0, 500.0, 100.0), (10.0, 0.0, 0.0), StateConfig())
    assert r.efficiency == pytest.approx(0.5 * (30 + 50) / (150.0 + 130.0))
    assert not r.left and not r.alone
    assert r.total == pytest.approx(r.efficiency)
    # the interfered scores do not matter
    o2 = dataclasses.replace(o, score=300)
    assert maddpg_reward(o2, inbox, None, None, StateConfig()).efficiency == r.efficiency


def test_maddpg_penalties():
    cfg = StateConfig()
    far = {1: tel(1, pos=(0.0, 0.0, 100.0))}  # 707 m away: out of range
    o = obs(pos=(995.0, 500.0, 100.0), executed=False, fairness_free=0.0)
    r = maddpg_reward(o, far, (995.0, 500.0, 100.0), (10.0, 0.0, 0.0), cfg)
    assert r.left and r.alone and r.total == pytest.approx(-11.0)
    # refused for another reason (inside the area): no leave penalty
    r = maddpg_reward(o, far, (995.0, 500.0, 100.0), (-10.0, 0.0, 0.0), cfg)
    assert not r.left and r.total == pytest.approx(-1.0)
    assert maddpg_reward(obs(energy=0.0), {}, None, None, cfg).efficiency == 0.0
