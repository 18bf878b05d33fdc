"""DDQN learner (docs/MODEL.md, DDQN): the target, the schedules, the waiting, determinism,
learning."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from torch import nn

from skycell.agent.config import DDQNConfig
from skycell.agent.ddqn import DDQN, double_dqn_target, linear_schedule
from skycell.protocol.config import ConfigError


def small(**kw) -> DDQNConfig:
    base = dict(hidden=(16, 8), batch_size=8, learning_starts=8, buffer_size=64, target_period=3)
    base.update(kw)
    return DDQNConfig(**base)


class Table(nn.Module):
    """Q as a lookup: one-hot state @ table."""

    def __init__(self, table):
        super().__init__()
        self.table = torch.tensor(table, dtype=torch.float32)

    def forward(self, x):
        return x @ self.table


def test_double_dqn_target_by_hand():
    online = Table([[1.0, 3.0, 2.0], [5.0, 0.0, 4.0]])  # argmax: 1 for s0, 0 for s1
    target = Table([[10.0, 20.0, 30.0], [7.0, 8.0, 9.0]])
    s2 = torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0]])
    r = torch.tensor([0.5, -1.0, 2.0])
    term = torch.tensor([0.0, 0.0, 1.0])
    y = double_dqn_target(online, target, r, s2, term, gamma=0.95)
    # s0: Q_target(s0, argmax online = 1) = 20 (vanilla DQN's max would be 30)
    # s1: Q_target(s1, 0) = 7; third row terminal: no bootstrap
    expected = [0.5 + 0.95 * 20.0, -1.0 + 0.95 * 7.0, 2.0]
    assert y.tolist() == pytest.approx(expected, rel=1e-6)


def test_update_loss_uses_double_target_and_taken_action():
    agent = DDQN(2, 3, small(gamma=0.9), seed=1)
    rng = np.random.default_rng(0)
    batch = {
        "state": rng.normal(size=(8, 2)).astype(np.float32),
        "action": rng.integers(0, 3, 8),
        "reward": rng.normal(size=8).astype(np.float32),
        "next_state": rng.normal(size=(8, 2)).astype(np.float32),
        "terminal": (rng.random(8) < 0.3).astype(np.float32),
    }
    with torch.no_grad():
        q_s = agent.q(torch.as_tensor(batch["state"])).numpy().astype(np.float64)
        qo = agent.q(torch.as_tensor(batch["next_state"])).numpy().astype(np.float64)
        qt = agent.q_target(torch.as_tensor(batch["next_state"])).numpy().astype(np.float64)
    a_max = qo.argmax(axis=1)
    y = batch["reward"] + 0.9 * (1 - batch["terminal"]) * qt[np.arange(8), a_max]
    expected = np.mean((q_s[np.arange(8), batch["action"]] - y) ** 2)
    assert agent.update(batch) == pytest.approx(expected, rel=1e-5)


def _params(m: nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in m.parameters()]


def _same(a, b) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


def test_target_copied_exactly_every_period():
    agent = DDQN(4, 7, small(target_period=3), seed=2)
    rng = np.random.default_rng(1)
    assert _same(_params(agent.q), _params(agent.q_target))
    last_copy = _params(agent.q_target)
    for step in range(1, 11):
        agent.update(
            {
                "state": rng.normal(size=(8, 4)).astype(np.float32),
                "action": rng.integers(0, 7, 8),
                "reward": rng.normal(size=8).astype(np.float32),
                "next_state": rng.normal(size=(8, 4)).astype(np.float32),
                "terminal": np.zeros(8, np.float32),
            }
        )
        target = _params(agent.q_target)
        if step % 3 == 0:
            assert _same(target, _params(agent.q)), step
            assert not _same(target, last_copy), step
            last_copy = target
        else:
            assert _same(target, last_copy), step
            assert not _same(target, _params(agent.q)), step


def test_epsilon_linear_over_episodes():
    agent = DDQN(2, 7, small(episodes=5, eps_start=1.0, eps_end=0.01), seed=0)
    seen = []
    for _ in range(7):
        seen.append(agent.epsilon)
        agent.end_episode()
    step = 0.99 / 4
    assert seen == pytest.approx([1.0, 1 - step, 1 - 2 * step, 1 - 3 * step, 0.01, 0.01, 0.01])
    assert linear_schedule(1.0, 0.01, 1, 0) == 0.01


def test_learning_waits_for_full_minibatch():
    agent = DDQN(2, 7, small(batch_size=8, learning_starts=8), seed=0)
    s = np.zeros(2, np.float32)
    for _ in range(7):
        assert not agent.observe(s, 0, 0.0, s, False)
    assert agent.grad_steps == 0
    assert agent.observe(s, 0, 0.0, s, False)
    assert agent.grad_steps == 1
    agent.observe(s, 0, 0.0, s, False)
    assert agent.grad_steps == 2  # one gradient step per environment step from then on
    with pytest.raises(ConfigError, match="learning_starts"):
        small(batch_size=8, learning_starts=4).validate()


def test_train_every():
    agent = DDQN(2, 7, small(train_every=2), seed=0)
    s = np.zeros(2, np.float32)
    for _ in range(12):
        agent.observe(s, 0, 0.0, s, False)
    assert agent.grad_steps == 3  # learning from the 8th transition, on steps 8, 10, 12


def _train(seed: int, n: int = 30) -> DDQN:
    agent = DDQN(3, 7, small(), seed=seed)
    rng = np.random.default_rng(5)
    for _ in range(n):
        s = rng.normal(size=3).astype(np.float32)
        agent.observe(s, agent.act(s, explore=True), float(rng.normal()), s * 0.5, False)
    return agent


def test_same_seed_same_updates_bit_for_bit():
    a, b, c = _train(7), _train(7), _train(8)
    assert a.grad_steps == 23
    for (ka, va), (kb, vb) in zip(a.q.state_dict().items(), b.q.state_dict().items(), strict=True):
        assert ka == kb and torch.equal(va, vb)
    assert a.last_loss == b.last_loss
    assert not torch.equal(a.q.state_dict()["net.0.weight"], c.q.state_dict()["net.0.weight"])


def test_agents_with_same_run_seed_differ_by_id():
    a = DDQN(3, 7, small(), seed=7, agent_id=0)
    b = DDQN(3, 7, small(), seed=7, agent_id=1)
    assert not torch.equal(a.q.state_dict()["net.0.weight"], b.q.state_dict()["net.0.weight"])


def test_learns_chain_mdp():
    """Chain 0..5, start 1; left/right. Reaching 0 pays 0.1, reaching 5 pays 1 (both terminal).
    Optimal with gamma 0.95: always right (0.95^3 > 0.1). Episodes truncate after 12 steps."""
    n, start = 6, 1
    cfg = small(
        hidden=(32,), batch_size=32, learning_starts=32, buffer_size=2000, lr=3e-3,
        target_period=25, episodes=60, gamma=0.95,
    )  # fmt: skip
    agent = DDQN(n, 2, cfg, seed=3)
    eye = np.eye(n, dtype=np.float32)
    for _ in range(80):
        pos = start
        for _ in range(12):
            a = agent.act(eye[pos], explore=True)
            nxt = pos - 1 if a == 0 else pos + 1
            reward = 0.1 if nxt == 0 else 1.0 if nxt == n - 1 else 0.0
            terminal = nxt in (0, n - 1)
            agent.observe(eye[pos], a, reward, eye[nxt], terminal)
            pos = nxt
            if terminal:
                break
        agent.end_episode()
    assert [agent.greedy(eye[s]) for s in range(1, n - 1)] == [1, 1, 1, 1]
    with torch.no_grad():
        q = agent.q(torch.as_tensor(eye)).numpy()
    # Q*(s, right) = 0.95^(4 - s) for s = 1..4
    assert q[1:5, 1] == pytest.approx([0.95**3, 0.95**2, 0.95, 1.0], abs=0.1)


def test_config_dataclass_fields_cover_table3():
    names = {f.name for f in dataclasses.fields(DDQNConfig)}
    assert {"hidden", "lr", "gamma", "buffer_size", "batch_size", "target_period"} <= names
    d = DDQNConfig()
    assert (d.hidden, d.lr, d.gamma, d.buffer_size, d.batch_size, d.target_period) == (
        (128, 64), 1e-4, 0.95, 10_000, 1024, 100,
    )  # fmt: skip
    assert d.learning_starts == d.batch_size and d.eps_start == 1.0 and d.eps_end == 0.01


def _module_greedy(agent: DDQN, state: np.ndarray) -> tuple[int, torch.Tensor]:
    with torch.no_grad():
        q = agent.q(torch.as_tensor(state, dtype=torch.float32)[None])
    return int(q.argmax(dim=1).item()), q


@pytest.mark.parametrize("hidden", [(128, 64), (16,), (8, 8, 8)])
def test_greedy_fast_path_matches_module_forward_bit_for_bit(hidden):
    from skycell.agent.ddqn import _FastForward

    agent = DDQN(23, 7, small(hidden=hidden), seed=5)
    rng = np.random.default_rng(1)
    states = (rng.random((300, 23)) * 3 - 1).astype(np.float32)
    states[:20] = 0.0  # all-equal Q rows: ties break on the first index, as argmax does
    for s in states:
        assert agent.greedy(s) == _module_greedy(agent, s)[0]
    fast = agent._fast[1]
    assert isinstance(fast, _FastForward)
    # the very Q values, not only the argmax
    for s in states[:50]:
        fast(s)
        assert torch.equal(fast._layers[-1][2], _module_greedy(agent, s)[1])
    # in-place weight updates (gradient steps, load_state_dict) are seen without a rebuild
    for i in range(40):
        agent.observe(states[i], i % 7, float(i % 3), states[i + 1], False)
    assert agent.grad_steps > 0
    other = DDQN(23, 7, small(hidden=hidden), seed=9)
    for _ in range(2):
        for s in states[100:160]:
            assert agent.greedy(s) == _module_greedy(agent, s)[0]
        agent.load_learner_state(other.learner_state())
    # other inputs (float64, a batch row view of another shape) take the module path
    s64 = states[0].astype(np.float64)
    assert agent.greedy(s64) == _module_greedy(agent, s64)[0]
    assert agent.greedy(list(states[1])) == _module_greedy(agent, states[1])[0]
