"""Checkpoints round-trip bit-for-bit and refuse, by name, what does not fit."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from skycell.agent.checkpoint import (
    MANIFEST,
    CheckpointError,
    agent_file,
    load_checkpoint,
    save_checkpoint,
)
from skycell.agent.config import AgentConfig, DDQNConfig, MADDPGConfig
from skycell.agent.methods import make_policy


def cfg() -> AgentConfig:
    return AgentConfig(
        ddqn=DDQNConfig(hidden=(16, 8), batch_size=8, learning_starts=8, buffer_size=64),
        maddpg=MADDPGConfig(
            actor_hidden=(16,), critic_hidden=(16,), batch_size=8, learning_starts=8, buffer_size=64
        ),  # fmt: skip
    )


def trained(method: str, n: int = 3):
    pols = [make_policy(method, j, n, 100 + j, cfg()) for j in range(n)]
    rng = np.random.default_rng(0)
    for p in pols:
        p.learning = True
        s = p.state_size
        for _ in range(12):
            if method == "maddpg":
                o = rng.random((n, s)).astype(np.float32)
                a = rng.random((n, 3)).astype(np.float32)
                p.learner.observe(o, a, 0.5, o, a, False)
            else:
                x = rng.random(s).astype(np.float32)
                p.learner.observe(x, int(rng.integers(7)), 1.0, x, False)
        p.learner.end_episode()
    return pols


def _states(policy) -> dict:
    return policy.learner.learner_state()


def _assert_same(a, b):
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            _assert_same(a[k], b[k])
    elif isinstance(a, torch.Tensor):
        assert a.dtype == b.dtype and torch.equal(a, b)
    elif isinstance(a, list | tuple):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _assert_same(x, y)
    else:
        assert a == b


@pytest.mark.parametrize("method", ["cmad", "mad", "maddpg"])
def test_round_trip_bit_for_bit(tmp_path, method):
    pols = trained(method)
    save_checkpoint(tmp_path, pols, {"seed": 3, "method": method}, "skycell train --x")
    ck = load_checkpoint(tmp_path, expect_method=method, n_agents=3)
    assert ck.command == "skycell train --x" and ck.scenario["seed"] == 3
    back = ck.policies()
    rng = np.random.default_rng(1)
    for p, q in zip(pols, back, strict=True):
        _assert_same(_states(p), _states(q))
        x = rng.random((50, p.state_size)).astype(np.float32)
        if method == "maddpg":
            ua = [p.learner.act_u(v, explore=False) for v in x]
            ub = [q.learner.act_u(v, explore=False) for v in x]
            np.testing.assert_array_equal(ua, ub)
        else:
            assert [p.greedy(v) for v in x] == [q.greedy(v) for v in x]
        assert q.learner.episode == 1 and not q.learning
        # resumed learning continues identically (optimiser and RNG states came back)
        if method != "maddpg":
            p.learner.replay = q.learner.replay  # replay is not saved: share one to compare
            rb = p.learner.replay
            for name in ("state", "next_state"):
                rb.data[name][:8] = x[:8]
            rb.size = 8
            rb_state = rb.rng.bit_generator.state
            p.learner.update(rb.sample(8))
            rb.rng.bit_generator.state = rb_state
            q.learner.update(rb.sample(8))
            _assert_same(p.learner.q.state_dict(), q.learner.q.state_dict())


def test_hyperparameters_travel(tmp_path):
    save_checkpoint(tmp_path, trained("cmad", 2), {}, "cmd")
    c = load_checkpoint(tmp_path).config()
    assert c.ddqn.hidden == (16, 8) and c.ddqn.batch_size == 8


def test_mismatch_names_what_differs(tmp_path):
    save_checkpoint(tmp_path, trained("cmad", 3), {}, "cmd")
    with pytest.raises(CheckpointError, match=r"method: checkpoint has 'cmad', expected 'mad'"):
        load_checkpoint(tmp_path, expect_method="mad")
    with pytest.raises(CheckpointError, match=r"number of agents: checkpoint has 3, expected 4"):
        load_checkpoint(tmp_path, n_agents=4)
    with pytest.raises(CheckpointError, match=r"state size: checkpoint has 35, expected 5"):
        load_checkpoint(tmp_path, state_size=5)
    ck = load_checkpoint(tmp_path)
    with pytest.raises(CheckpointError, match="state size differs: checkpoint 35"):
        bad = cfg()
        bad.state.max_neighbours = 4
        ck.policy(0, bad)


def test_missing_and_inconsistent_files(tmp_path):
    save_checkpoint(tmp_path, trained("cmad", 3), {}, "cmd")
    agent_file(tmp_path, 1).unlink()
    with pytest.raises(CheckpointError, match=r"3 agents expected, files for agents \[0, 2\]"):
        load_checkpoint(tmp_path)
    assert load_checkpoint(tmp_path, agents=[2]).policy(2).agent_id == 2
    with pytest.raises(CheckpointError, match="missing agent-001.pt"):
        load_checkpoint(tmp_path, agents=[1])
    save_checkpoint(tmp_path, trained("mad", 3)[1:2], {}, "cmd")
    with pytest.raises(CheckpointError, match="files disagree on method"):
        load_checkpoint(tmp_path)
    agent_file(tmp_path, 0).write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="agent-000.pt: checksum mismatch"):
        load_checkpoint(tmp_path)
    (tmp_path / MANIFEST).unlink()  # without checksums: refused, or read and refused
    with pytest.raises(CheckpointError, match="no manifest.json.*--allow-unverified"):
        load_checkpoint(tmp_path)
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_checkpoint(tmp_path, allow_unverified=True)
    with pytest.raises(CheckpointError, match="no such checkpoint directory"):
        load_checkpoint(tmp_path / "nope")


def test_flipped_bits_are_refused_by_file_name(tmp_path):
    save_checkpoint(tmp_path, trained("cmad", 3), {}, "cmd")
    f = agent_file(tmp_path, 1)
    data = bytearray(f.read_bytes())
    for at in (len(data) // 3, len(data) // 2):  # inside the pickled weights
        data[at] ^= 0x10
    f.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"agent-001\.pt: checksum mismatch"):
        load_checkpoint(tmp_path)
    with pytest.raises(CheckpointError, match=r"agent-001\.pt: checksum mismatch"):
        load_checkpoint(tmp_path, agents=[1])  # what the agent process loads
    assert load_checkpoint(tmp_path, agents=[0, 2]).policy(2).agent_id == 2  # the others load


def test_a_file_outside_the_manifest_is_refused(tmp_path):
    save_checkpoint(tmp_path, trained("cmad", 3), {}, "cmd")
    other = tmp_path / "other"
    save_checkpoint(other, trained("mad", 3)[2:], {}, "cmd")
    agent_file(other, 2).replace(agent_file(tmp_path, 2))  # a file of another save
    with pytest.raises(CheckpointError, match=r"agent-002\.pt: checksum mismatch"):
        load_checkpoint(tmp_path)


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_non_finite_weights_are_refused_naming_the_tensor(tmp_path, value):
    pols = trained("cmad", 2)
    with torch.no_grad():
        next(pols[1].learner.q.parameters()).view(-1)[0] = value
    save_checkpoint(tmp_path, pols, {}, "cmd")  # the checksum is right: the weights are not
    with pytest.raises(CheckpointError, match=r"agent-001\.pt: learner\.q\.\S+ holds non-finite"):
        load_checkpoint(tmp_path)
    assert load_checkpoint(tmp_path, agents=[0]).policy(0).agent_id == 0


def test_a_checkpoint_without_manifest_is_refused_unless_allowed(tmp_path, caplog):
    """Issue 23, item 8: deleting manifest.json turned the check into a warning. Now it is
    refused, naming the flag; with it, it loads with a warning."""
    pols = trained("mad", 2)
    save_checkpoint(tmp_path, pols, {}, "cmd")
    (tmp_path / MANIFEST).unlink()
    with pytest.raises(CheckpointError, match="no manifest.json.*--allow-unverified"):
        load_checkpoint(tmp_path)
    with caplog.at_level("WARNING", logger="skycell.agent.checkpoint"):
        ck = load_checkpoint(tmp_path, allow_unverified=True)
    assert "not checked" in caplog.text
    _assert_same(_states(ck.policy(1)), _states(pols[1]))
