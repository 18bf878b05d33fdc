"""The world as a PettingZoo `ParallelEnv`, so other MARL libraries can train on it.

Agents are the UAVs (`uav_0` ... `uav_{U-1}`), observations the CMAD-DDQN state (35
numbers in the default bearing form, the paper's 23 with `agent.state.neighbours =
"distance"`; docs/MODEL.md, State and reward) and actions the 7 discrete moves
(Kinematics); the reward is the scenario's `agent.reward` (the EE-aligned `ee` by default,
or Eq. 9-10 as `paper`) with the neighbourhood's scores and energies taken from the
environment (as if all telemetry arrived). A UAV whose battery runs out is *terminated*
and leaves `env.agents`; the end of the episode by step count is a *truncation* for all.

It is the same world and the same state/reward code the swarm's agents use (observations are
rounded to float32 exactly as the message codec rounds them), minus the messages: an
environment for training elsewhere, not a replacement for the swarm's measurement of overhead.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from skycell.agent.reward import Snapshot, ddqn_reward, ee_reward, ee_scale
from skycell.agent.state import cmad_state_batch, cmad_state_size
from skycell.hub.world import StepInfo, World
from skycell.tools import scenario as sc


class SkycellParallelEnv(ParallelEnv):
    """`SkycellParallelEnv("paper-gmm", overrides=["uavs.count=4"], seed=0)`."""

    metadata = {"name": "skycell_v0", "render_modes": []}

    def __init__(
        self,
        scenario: sc.Scenario | str = "paper-gmm",
        overrides: list[str] | tuple[str, ...] = (),
        seed: int | None = None,
    ):
        if isinstance(scenario, str):
            scenario = sc.load(scenario, overrides)
        self.scenario = scenario
        self.cfg = scenario.world
        self.state_cfg = scenario.agent.state
        self._seed = scenario.seed if seed is None else int(seed)
        self.possible_agents = [f"uav_{j}" for j in range(self.cfg.uavs.count)]
        self.agents: list[str] = []
        n = cmad_state_size(self.state_cfg.max_neighbours, self.state_cfg.bearing)
        # every term is scaled to [0, 1] (docs/MODEL.md, State and reward), the bearing form's
        # offsets to [-1, 1] (listed neighbours are within R_c); a little headroom for rounding
        low = np.zeros(n, dtype=np.float32)
        low[cmad_state_size(self.state_cfg.max_neighbours) :] = -1.01
        self._obs_space = spaces.Box(low=low, high=1.01, shape=(n,), dtype=np.float32)
        self._act_space = spaces.Discrete(7)
        self.world: World | None = None
        self.info: StepInfo | None = None
        self._prev: list[Snapshot] = []
        self._ee_scale = ee_scale(self.state_cfg.e_hover, self.cfg.uavs.count, self.cfg.n_users)

    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Discrete:
        return self._act_space

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._seed = int(seed)
        self.world = World(self.cfg, seeds=[self._seed])
        self.info = self.world.reset()
        self.agents = list(self.possible_agents)
        self._prev = self._snapshots(self.info)
        obs = self._observations(self.info)
        return obs, {a: self._agent_info(self.info, i) for i, a in enumerate(self.agents)}

    def step(self, actions: dict[str, Any]):
        assert self.world is not None, "call reset() first"
        index = np.full((1, self.world.U), 6, dtype=np.int64)
        for name, a in actions.items():
            j = self.possible_agents.index(name)
            index[0, j] = int(a)
        info = self.world.step_discrete(index)
        self.info = info
        cur = self._snapshots(info)
        obs_all = self._observations(info)
        truncated = info.step >= self.cfg.steps
        live = list(self.agents)
        rewards, terms, truncs, infos, obs = {}, {}, {}, {}, {}
        for name in live:
            j = self.possible_agents.index(name)
            if self.scenario.agent.reward == "paper":
                rewards[name] = float(ddqn_reward(self._prev[j], cur[j]).total)
            else:
                rewards[name] = float(ee_reward(cur[j], self._ee_scale).total)
            terms[name] = not bool(info.alive[0, j])
            truncs[name] = bool(truncated) and not terms[name]
            infos[name] = self._agent_info(info, j)
            obs[name] = obs_all[name]
        self._prev = cur
        self.agents = [a for a in live if not (terms[a] or truncs[a])]
        return obs, rewards, terms, truncs, infos

    # -- helpers ----------------------------------------------------------------------------
    def _snapshots(self, info: StepInfo) -> list[Snapshot]:
        """Float32 energies, as the wire carries them; E_o over the ANR members as C_o."""
        energy = info.energy[0].astype(np.float32).astype(np.float64).tolist()
        nb = info.neighbours[0]
        return [
            Snapshot(
                int(info.score[0, j]),
                energy[j],
                int(info.neighbourhood_score[0, j]),
                energy[j] + sum(energy[k] for k in nb[j] if k >= 0),
            )
            for j in range(info.score.shape[1])
        ]

    def _observations(self, info: StepInfo) -> dict[str, np.ndarray]:
        state = cmad_state_batch(
            info.pos.astype(np.float32),
            info.score,
            info.energy.astype(np.float32),
            info.neighbours,
            self.cfg.n_users,
            self.state_cfg,
        )[0]
        return {a: state[self.possible_agents.index(a)] for a in self.agents}

    @staticmethod
    def _agent_info(info: StepInfo, j: int) -> dict[str, Any]:
        return {
            "executed": bool(info.executed[0, j]),
            "score": int(info.score[0, j]),
            "energy_j": float(info.energy[0, j]),
            "alive": bool(info.alive[0, j]),
        }

    def render(self) -> None:
        """Rendering is the Rerun replay's job (`skycell replay`); nothing here."""
        return None

    def close(self) -> None:
        self.world = None


def parallel_env(**kwargs: Any) -> SkycellParallelEnv:
    """PettingZoo's conventional constructor name."""
    return SkycellParallelEnv(**kwargs)
