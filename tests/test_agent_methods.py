"""The method registry, the random and hover baselines, and MADDPG's wiring (docs/MODEL.md: MADDPG,
Random policy)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from skycell.agent.config import AgentConfig, MADDPGConfig
from skycell.agent.maddpg import encode_action
from skycell.agent.methods import METHODS, MaddpgPolicy, make_policy
from skycell.agent.state import maddpg_obs
from skycell.protocol.messages import Observation


def obs(agent, step, pos, n_agents, episode=0, **kw) -> Observation:
    others = tuple(k for k in range(n_agents) if k != agent)
    base = dict(
        episode=episode, step=step, agent=agent, pos=pos, score=10 + agent, energy=150.0 + step,
        energy_used=0.0, energy_left=1e6, alive=True, executed=True, neighbours=others,
        audience=others, neighbourhood_score=0, score_free=20 + agent, fairness_free=0.8,
        n_users=400, done=False,
    )  # fmt: skip
    base.update(kw)
    return Observation(**base)


def test_registry_and_errors():
    assert set(METHODS) == {"cmad", "mad", "maddpg", "random", "hover", "spread"}
    sends = {m: make_policy(m, 0, 2, 0).sends for m in METHODS}
    assert sends == {"cmad": "neighbours", "mad": "none", "maddpg": "all", "random": "none",
                     "hover": "none", "spread": "none"}  # fmt: skip
    assert make_policy("cmad-ddqn", 0, 2, 0).method == "cmad"
    with pytest.raises(ValueError, match="unknown method 'dqn'; allowed: cmad, mad, maddpg"):
        make_policy("dqn", 0, 2, 0)
    with pytest.raises(ValueError, match="outside"):
        make_policy("cmad", 2, 2, 0)


def test_hover_and_random():
    o = obs(0, 0, (500.0, 500.0, 100.0), 2)
    assert make_policy("hover", 0, 2, 0).act(o, {}).index == 6
    assert make_policy("hover", 0, 2, 0).telemetry(o) is None
    a, b = make_policy("random", 0, 2, 5), make_policy("random", 0, 2, 5)
    moves = [a.act(o, {}).move for _ in range(2000)]
    assert moves[:50] == [b.act(o, {}).move for _ in range(50)]
    m = np.array(moves)
    norm = np.linalg.norm(m, axis=1)
    assert norm.max() <= 20.0 + 1e-9 and norm.min() >= 0.0
    assert 9.0 < norm.mean() < 11.0  # U[0, 20]
    assert (m[:, 2] > 0).mean() == pytest.approx(0.5, abs=0.05)  # climbs and descents
    heading = np.arctan2(m[:, 1], m[:, 0])
    assert (heading < 0).mean() == pytest.approx(0.5, abs=0.05)
    assert make_policy("random", 0, 2, 5).telemetry(o) is None


def small() -> AgentConfig:
    return AgentConfig(
        maddpg=MADDPGConfig(
            actor_hidden=(16,),
            critic_hidden=(32,),
            batch_size=4,
            learning_starts=4,
            buffer_size=64,
            episodes=3,
        )  # fmt: skip
    )


def run_maddpg(n=3, steps=6, die=None):
    """A toy world: moves are applied exactly; telemetry goes to everyone."""
    pols = [make_policy("maddpg", j, n, 11, small()) for j in range(n)]
    for p in pols:
        p.learning = True
    pos = {j: (200.0 + 200.0 * j, 500.0, 100.0) for j in range(n)}
    log = []  # per step: {j: (obs_j, own actor obs, action)}
    for t in range(steps + 1):
        obs_t = {j: obs(j, t, pos[j], n, done=(t == steps),
                        alive=not (die and j == die[0] and t >= die[1]))
                 for j in range(n)}  # fmt: skip
        tels = {j: pols[j].telemetry(obs_t[j]) for j in range(n)}
        entry = {}
        for j in range(n):
            inbox = {k: tels[k] for k in range(n) if k != j and obs_t[k].alive}
            if t == steps:
                pols[j].end_episode(obs_t[j], inbox)
                continue
            x = maddpg_obs(obs_t[j], inbox, n, pols[j].cfg.state)
            a = pols[j].act(obs_t[j], inbox)
            entry[j] = (obs_t[j], x, a, pols[j]._last_action)
        for j, (_, _, a, _) in entry.items():
            if a.move is not None:
                pos[j] = tuple(p + d for p, d in zip(pos[j], a.move, strict=True))
        log.append(entry)
    return pols, log


def test_maddpg_critic_input_holds_every_agent():
    n, steps = 3, 6
    pols, log = run_maddpg(n, steps)
    p0 = pols[0]
    rb = p0.learner.replay
    assert len(rb) == steps  # one per transition, truncation included
    d = p0.cfg.maddpg.max_distance
    for t in range(steps):
        for k in range(n):
            _, x_k, _, (heading, dist) = log[t][k]
            # agent k's own observation, rebuilt by agent 0 from telemetry
            np.testing.assert_array_equal(rb.data["obs"][t, k], x_k)
            np.testing.assert_allclose(rb.data["act"][t, k], encode_action(heading, dist, d),
                                       rtol=1e-6, atol=1e-6)  # fmt: skip
            if t + 1 < steps:  # next actions: what the others actually did next
                np.testing.assert_array_equal(rb.data["next_act"][t, k], rb.data["act"][t + 1, k])
                np.testing.assert_array_equal(rb.data["next_obs"][t, k], rb.data["obs"][t + 1, k])
    assert rb.data["terminal"][:steps].tolist() == [0.0] * steps
    lrn = p0.learner
    assert lrn.critic_in == n * (lrn.obs_size + 3)
    assert lrn.critic[0].in_features == lrn.critic_in
    o = torch.as_tensor(rb.data["obs"][:2])
    a = torch.as_tensor(rb.data["act"][:2])
    ci = lrn.critic_input(o, a)
    assert torch.equal(ci[:, : n * lrn.obs_size].reshape(2, n, -1), o)
    assert torch.equal(ci[:, n * lrn.obs_size :].reshape(2, n, 3), a)
    assert lrn.grad_steps == steps - 3  # learning from the 4th stored transition


def test_maddpg_death_terminal():
    pols, _ = run_maddpg(3, 6, die=(1, 3))
    rb = pols[1].learner.replay
    assert len(rb) == 3 and rb.data["terminal"][:3].tolist() == [0.0, 0.0, 1.0]
    # the others now see agent 1 as missing (present flag 0)
    rb0 = pols[0].learner.replay
    assert rb0.data["obs"][4, 0, 4 + 4] == 0.0 and rb0.data["obs"][1, 0, 4 + 4] == 1.0


def test_maddpg_telemetry_carries_last_action_and_score_free():
    pols, log = run_maddpg(2, 2)
    p = pols[0]
    o = obs(0, 1, (500.0, 500.0, 100.0), 2)
    p._last_action = (1.5, 7.0)
    t = p.telemetry(o)
    assert t.last_action == (1.5, 7.0) and t.score_free == o.score_free
    dead = obs(0, 1, (500.0, 500.0, 100.0), 2, alive=False)
    assert p.telemetry(dead) is None
    cmad = make_policy("cmad", 0, 2, 0)
    assert cmad.telemetry(o).last_action == () and cmad.telemetry(dead) is None


def test_maddpg_actor_in_bounds():
    p = make_policy("maddpg", 0, 2, 0, small())
    assert isinstance(p, MaddpgPolicy)
    with torch.no_grad():  # saturate the actor so the tanh ends are reached
        for layer in p.learner.actor:
            if isinstance(layer, torch.nn.Linear):
                layer.weight.mul_(50.0)
    rng = np.random.default_rng(0)
    for explore in (False, True):
        p.learning = explore
        for t in range(300):
            pos = (float(rng.uniform(0, 1000)), float(rng.uniform(0, 1000)), 100.0)
            p._reset()
            a = p.act(obs(0, t, pos, 2, score=int(rng.integers(400))), {})
            heading, dist = p._last_action
            assert 0.0 <= heading < 2 * math.pi and 0.0 <= dist <= 20.0
            assert a.move[2] == 0.0 and math.hypot(a.move[0], a.move[1]) <= 20.0 + 1e-6


def test_maddpg_noise_decays():
    lrn = make_policy("maddpg", 0, 2, 0, small()).learner
    stds = []
    for _ in range(4):
        stds.append(lrn.noise_std)
        lrn.end_episode()
    assert stds == pytest.approx([0.5, 0.26, 0.02, 0.02])
