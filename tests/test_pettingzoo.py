"""The world as a PettingZoo ParallelEnv: the API test, terminations, truncation, and the
same observations the swarm's CMAD-DDQN agents build from messages."""

from __future__ import annotations

import numpy as np
from pettingzoo.test import parallel_api_test

from skycell.agent.methods import CmadPolicy
from skycell.tools import scenario as sc
from skycell.tools.learn.pettingzoo_env import SkycellParallelEnv
from skycell.tools.swarm.local_swarm import run_local

SMALL = ["uavs.count=4", "steps=30", "users.0.count=50", "users.1.count=50"]


def test_passes_pettingzoo_parallel_api_test():
    env = SkycellParallelEnv("paper-gmm", overrides=SMALL)
    parallel_api_test(env, num_cycles=60)


def test_spaces_are_the_cmad_ddqn_ones():
    env = SkycellParallelEnv("paper-gmm", overrides=SMALL)
    obs, _ = env.reset(seed=1)
    assert set(obs) == {"uav_0", "uav_1", "uav_2", "uav_3"}
    assert env.observation_space("uav_0").shape == (35,)  # the bearing form, the default
    paper = SkycellParallelEnv("paper-gmm", overrides=[*SMALL, "state.neighbours=distance"])
    assert paper.observation_space("uav_0").shape == (23,)
    assert paper.reset(seed=1)[0]["uav_0"].shape == (23,)
    assert env.action_space("uav_0").n == 7
    for v in obs.values():
        assert v.dtype == np.float32 and env.observation_space("uav_0").contains(v)


def test_truncation_ends_everyone_at_the_step_limit():
    env = SkycellParallelEnv("paper-gmm", overrides=SMALL)
    env.reset(seed=0)
    for t in range(30):
        _, _, terms, truncs, _ = env.step({a: 6 for a in env.agents})
        if t < 29:
            assert not any(truncs.values())
    assert all(truncs.values()) and not any(terms.values())
    assert env.agents == []


def test_a_uav_that_runs_out_of_battery_is_terminated_and_leaves():
    # 1 mAh at 22.2 V is 79.9 J: less than one hover step (168.48 J)
    env = SkycellParallelEnv("paper-gmm", overrides=[*SMALL, "uavs.battery_mah=1"])
    env.reset(seed=0)
    _, rewards, terms, truncs, infos = env.step({a: 6 for a in env.agents})
    assert all(terms.values()) and not any(truncs.values())
    assert all(not i["alive"] for i in infos.values())
    assert env.agents == []


def test_observations_equal_the_states_swarm_agents_build_from_messages(monkeypatch):
    """Same seed, same actions: the env's observation of every agent at every step is the
    23-number state a CMAD-DDQN agent of the in-process swarm built from its observation
    message and its neighbours' telemetry."""
    built: dict[tuple[int, int], np.ndarray] = {}
    chosen: dict[tuple[int, int], int] = {}
    real_state = CmadPolicy.build_state
    real_act = CmadPolicy.act

    def spy_state(self, obs, inbox):
        s = real_state(self, obs, inbox)
        built[(obs.step, self.agent_id)] = s.copy()
        return s

    def spy_act(self, obs, inbox):
        a = real_act(self, obs, inbox)
        chosen[(obs.step, self.agent_id)] = a.index
        return a

    monkeypatch.setattr(CmadPolicy, "build_state", spy_state)
    monkeypatch.setattr(CmadPolicy, "act", spy_act)
    scenario = sc.load("paper-gmm", [*SMALL, "episodes=1", "method=cmad", "seed=3"])
    run_local(scenario)
    env = SkycellParallelEnv(scenario)
    obs, _ = env.reset(seed=3)
    for t in range(30):
        for j in range(4):
            np.testing.assert_array_equal(obs[f"uav_{j}"], built[(t, j)])
        obs, *_ = env.step({f"uav_{j}": chosen[(t, j)] for j in range(4)})
    assert len({a for a in chosen.values()}) > 1  # not a trivially constant policy


def test_rewards_are_the_ones_swarm_agents_score_for_either_reward(monkeypatch):
    """Same seed, same actions: the env's reward of every agent at every step is the reward a
    CMAD-DDQN agent of the in-process swarm scored from its messages, for agent.reward = ee
    (the default) and paper."""
    scored: dict[tuple[int, int], float] = {}
    chosen: dict[tuple[int, int], int] = {}
    real_close, real_act = CmadPolicy._close, CmadPolicy.act

    def spy_close(self, obs, inbox):
        before = self.last_reward
        state = real_close(self, obs, inbox)
        if self.last_reward is not before:
            scored[(obs.step, self.agent_id)] = float(self.last_reward.total)
        return state

    def spy_act(self, obs, inbox):
        a = real_act(self, obs, inbox)
        chosen[(obs.step, self.agent_id)] = a.index
        return a

    monkeypatch.setattr(CmadPolicy, "_close", spy_close)
    monkeypatch.setattr(CmadPolicy, "act", spy_act)
    for reward in ("ee", "paper"):
        scored.clear()
        chosen.clear()
        scenario = sc.load(
            "paper-gmm", [*SMALL, "episodes=1", "method=cmad", "seed=5", f"reward={reward}"]
        )
        run_local(scenario)
        env = SkycellParallelEnv(scenario)
        env.reset(seed=5)
        for t in range(29):  # the swarm scores step t + 1's transition at step t + 1
            _, rewards, *_ = env.step({f"uav_{j}": chosen[(t, j)] for j in range(4)})
            for j in range(4):
                assert rewards[f"uav_{j}"] == scored[(t + 1, j)], (reward, t, j)
        assert len({round(r, 9) for r in scored.values()}) > 4  # the reward varies


def test_the_adapter_still_imports_from_where_it_was():
    """README promises `skycell.tools.pettingzoo_env` kept working when tools/ got its
    sub-packages: the same class and factory, not a copy."""
    from skycell.tools import pettingzoo_env as old
    from skycell.tools.learn import pettingzoo_env as new

    assert old.SkycellParallelEnv is SkycellParallelEnv is new.SkycellParallelEnv
    assert old.parallel_env is new.parallel_env
