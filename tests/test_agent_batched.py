"""Stacked networks: batched inference and batched DDQN updates equal the per-agent path."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from skycell.agent.batched import BatchedActor, BatchedDDQN, BatchedGreedy
from skycell.agent.config import AgentConfig, DDQNConfig
from skycell.agent.ddqn import DDQN
from skycell.agent.maddpg import u_to_heading_distance
from skycell.agent.methods import make_policy

U = 4


def cfg(**kw) -> DDQNConfig:
    base = dict(hidden=(32, 16), batch_size=16, learning_starts=16, buffer_size=128,
                target_period=3)  # fmt: skip
    base.update(kw)
    return DDQNConfig(**base)


def learners(c=None) -> list[DDQN]:
    c = c or cfg()
    out = []
    rng = np.random.default_rng(0)
    for j in range(U):
        lr = DDQN(23, 7, c, seed=9, agent_id=j)
        for _ in range(40):
            s = rng.random(23).astype(np.float32)
            lr.replay.add(state=s, action=int(rng.integers(7)), reward=float(rng.normal()),
                          next_state=rng.random(23).astype(np.float32),
                          terminal=float(rng.random() < 0.1))  # fmt: skip
        out.append(lr)
    return out


def test_batched_greedy_equals_per_agent():
    ls = learners()
    states = np.random.default_rng(1).random((50, U, 23)).astype(np.float32)
    g = BatchedGreedy([lr.q for lr in ls])
    q = g.q_values(states)
    for j, lr in enumerate(ls):
        with torch.no_grad():
            ref = lr.q(torch.as_tensor(states[:, j])).numpy()
        np.testing.assert_allclose(q[:, j], ref, rtol=1e-5, atol=1e-6)
        # greedy choices agree wherever the top two Q-values are not within rounding
        top2 = np.sort(ref, axis=1)[:, -2:]
        clear = top2[:, 1] - top2[:, 0] > 1e-5
        assert (g(states)[clear, j] == ref.argmax(axis=1)[clear]).all()


def _compare(a: list[DDQN], b: list[DDQN]):
    for x, y in zip(a, b, strict=True):
        for (k, v), (_, w) in zip(x.q.state_dict().items(), y.q.state_dict().items(),
                                  strict=True):  # fmt: skip
            torch.testing.assert_close(v, w, rtol=1e-4, atol=1e-6, msg=k)
        for (k, v), (_, w) in zip(x.q_target.state_dict().items(),
                                  y.q_target.state_dict().items(), strict=True):  # fmt: skip
            torch.testing.assert_close(v, w, rtol=1e-4, atol=1e-6, msg=k)


def test_batched_update_equals_per_agent_loop():
    ref, bat = learners(), learners()
    b = BatchedDDQN(bat)
    for step in range(7):
        batch = b.sample()
        losses = b.update(batch)
        for j, lr in enumerate(ref):
            loss = lr.update({k: v[j] for k, v in batch.items()})
            assert losses[j] == pytest.approx(loss, rel=1e-4), (step, j)
    b.write_back()
    _compare(ref, bat)
    assert all(lr.grad_steps == 7 for lr in bat)
    # continuing per-agent after write_back (optimiser state came back) stays equal
    for lr_ref, lr_bat in zip(ref, bat, strict=True):
        batch = lr_ref.replay.sample(16)
        lr_ref.update(batch)
        lr_bat.update(batch)
    _compare(ref, bat)


def test_batched_imports_optimizer_state():
    ref, bat = learners(), learners()
    for lr_ref, lr_bat in zip(ref, bat, strict=True):  # two per-agent steps first
        for _ in range(2):
            batch = lr_ref.replay.sample(16)
            lr_ref.update(batch)
            lr_bat.update(batch)
    b = BatchedDDQN(bat)
    batch = b.sample()
    b.update(batch)
    for j, lr in enumerate(ref):
        lr.update({k: v[j] for k, v in batch.items()})
    b.write_back()
    _compare(ref, bat)
    assert b.grad_steps == 3  # target copied at 3 on both paths


def test_batched_refuses_mixed_learners():
    ls = learners()
    ls[1].grad_steps = 5
    with pytest.raises(ValueError, match="one step count"):
        BatchedDDQN(ls)


def test_batched_actor_equals_per_agent():
    pols = [make_policy("maddpg", j, 3, 4, AgentConfig()) for j in range(3)]
    obs = np.random.default_rng(2).random((20, 3, pols[0].state_size)).astype(np.float32)
    heading, distance = BatchedActor.from_policies(pols)(obs)
    for j, p in enumerate(pols):
        for r in range(20):
            h, d = u_to_heading_distance(p.learner.act_u(obs[r, j], explore=False), 20.0)
            assert heading[r, j] == pytest.approx(h, abs=1e-5)
            assert distance[r, j] == pytest.approx(d, abs=1e-5)
