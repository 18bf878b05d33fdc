"""Learner configuration: the defaults of docs/MODEL.md's Learners, strict loading from a scenario
mapping."""

from __future__ import annotations

import pytest

from skycell.agent.config import AgentConfig, DDQNConfig, MADDPGConfig, StateConfig
from skycell.protocol.config import ConfigError, from_mapping, to_mapping


def test_defaults():
    c = AgentConfig()
    c.validate()
    assert (c.state.max_neighbours, c.state.range_m, c.state.e_ref) == (6, 500.0, 1738.08)
    m = c.maddpg
    assert (m.altitude, m.max_distance, m.actor_lr, m.critic_lr, m.tau) == (
        100.0, 20.0, 1e-4, 1e-3, 0.01,
    )  # fmt: skip
    assert (m.buffer_size, m.batch_size, m.gamma) == (10_000, 1024, 0.95)


def test_strict_loading_and_round_trip():
    c = from_mapping(
        AgentConfig, {"ddqn": {"hidden": [64, 32], "lr": 3e-4}, "state": {"e_ref": 200}}
    )
    assert c.ddqn.hidden == (64, 32) and c.ddqn.lr == 3e-4 and c.state.e_ref == 200.0
    assert from_mapping(AgentConfig, to_mapping(c)) == c
    with pytest.raises(ConfigError, match="ddqn.lrate"):
        from_mapping(AgentConfig, {"ddqn": {"lrate": 1.0}})
    with pytest.raises(ConfigError, match=r"ddqn.learning_starts = 10"):
        from_mapping(AgentConfig, {"ddqn": {"learning_starts": 10}})
    with pytest.raises(ConfigError, match="maddpg.tau"):
        from_mapping(AgentConfig, {"maddpg": {"tau": 0.0}})


@pytest.mark.parametrize(
    "bad, field",
    [
        (lambda: StateConfig(h_max=10.0), "h_max"),
        (lambda: StateConfig(e_ref=0.0), "e_ref"),
        (lambda: DDQNConfig(hidden=()), "hidden"),
        (lambda: DDQNConfig(gamma=1.5), "gamma"),
        (lambda: DDQNConfig(buffer_size=10), "buffer_size"),
        (lambda: DDQNConfig(device="tpu"), "device"),
        (lambda: MADDPGConfig(max_distance=0.0), "max_distance"),
    ],
)
def test_validate_names_the_field(bad, field):
    with pytest.raises(ConfigError) as e:
        bad().validate()
    assert e.value.field == field


def test_bundle_validate_prefixes_field():
    c = AgentConfig()
    c.ddqn.gamma = 2.0
    with pytest.raises(ConfigError) as e:
        c.validate()
    assert e.value.field == "ddqn.gamma"
