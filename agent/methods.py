"""The five methods as Policy objects, and the registry the runtime builds them from.

A learning policy turns the message stream into transitions: at each observation it builds
the new state, scores the previous action (reward.py), stores (s, a, r, s', terminal), learns,
and acts. Episode boundaries and death follow the runtime contract:
- the first observation of an episode only opens a transition (nothing to score yet);
- the first observation with alive False closes the open transition as terminal; from then on
  the UAV only hovers and stores nothing until the episode ends;
- `end_episode` (obs.done) closes the open transition as a truncation (bootstrapped) and
  advances the exploration schedule, only while `learning`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import ClassVar

import numpy as np

from skycell.agent.config import AgentConfig
from skycell.agent.ddqn import DDQN, seed_streams
from skycell.agent.maddpg import MADDPG, encode_action, u_to_heading_distance
from skycell.agent.policy import Policy
from skycell.agent.reference import SpreadPolicy
from skycell.agent.reward import (
    EeTerms,
    RewardTerms,
    Snapshot,
    ddqn_reward,
    ee_reward,
    ee_scale,
    maddpg_reward,
    neighbourhood_energy_cmad,
    neighbourhood_score_cmad,
    snapshot,
)
from skycell.agent.state import (
    MAD_STATE_SIZE,
    cmad_state,
    cmad_state_size,
    is_fresh,
    maddpg_joint_obs,
    maddpg_obs_size,
    own_state,
)
from skycell.protocol.messages import Action, Observation, Telemetry
from skycell.protocol.methods import ALIASES, SENDS

HOVER = 6
N_ACTIONS = 7
LEARNERS = ("cmad", "mad", "maddpg")  # the methods with networks to train, save and ship


def hover(obs: Observation) -> Action:
    return Action(agent=obs.agent, episode=obs.episode, step=obs.step, index=HOVER)


class DdqnPolicy(Policy):
    """Shared by CMAD-DDQN and MAD-DDQN: they differ only in state and in where C_o comes from."""

    method: ClassVar[str] = "ddqn"

    def __init__(self, agent_id: int, n_agents: int, seed: int, cfg: AgentConfig):
        super().__init__(agent_id, n_agents, seed)
        self.cfg = cfg
        self.state_size = self._state_size()
        self.learner = DDQN(self.state_size, N_ACTIONS, cfg.ddqn, seed, agent_id)
        self.reward = cfg.reward
        self.last_reward: RewardTerms | EeTerms | None = None
        self._state: tuple[Observation, np.ndarray] | None = None  # prepare -> act_prepared
        self._reset()

    def _state_size(self) -> int:
        raise NotImplementedError

    def telemetry(self, obs: Observation) -> Telemetry | None:
        """A dead UAV transmits nothing (docs/MODEL.md, Channel)."""
        return super().telemetry(obs) if obs.alive else None

    def build_state(self, obs: Observation, inbox: Mapping[int, Telemetry]) -> np.ndarray:
        raise NotImplementedError

    def c_o(self, obs: Observation, inbox: Mapping[int, Telemetry]) -> int:
        raise NotImplementedError

    def e_o(self, obs: Observation, inbox: Mapping[int, Telemetry]) -> float:
        """The energies of the members C_o counts (the EE reward)."""
        raise NotImplementedError

    def _score(self, prev: Snapshot, cur: Snapshot, obs: Observation) -> RewardTerms | EeTerms:
        if self.reward == "paper":
            return ddqn_reward(prev, cur)
        return ee_reward(cur, ee_scale(self.cfg.state.e_hover, self.n_agents, obs.n_users))

    def _reset(self) -> None:
        self._episode: int | None = None
        self._prev: tuple[np.ndarray, int, Snapshot] | None = None
        self._dead = False

    def _close(self, obs: Observation, inbox: Mapping[int, Telemetry]) -> np.ndarray:
        """Score and store the open transition (if any); return the new state."""
        if self._episode != obs.episode:
            self._reset()
            self._episode = obs.episode
        state = self.build_state(obs, inbox)
        e_o = self.e_o(obs, inbox) if self.reward == "ee" else 0.0
        snap = snapshot(obs, self.c_o(obs, inbox), e_o)
        if self._prev is not None and not self._dead:
            prev_state, prev_action, prev_snap = self._prev
            self.last_reward = self._score(prev_snap, snap, obs)
            if self.learning:
                self.learner.observe(
                    prev_state, prev_action, self.last_reward.total, state, not obs.alive
                )
        self._prev = (state, -1, snap)
        if not obs.alive:
            self._dead = True
        return state

    def act(self, obs: Observation, inbox: Mapping[int, Telemetry]) -> Action:
        self.prepare(obs, inbox)
        return self.act_prepared(obs)

    def prepare(self, obs: Observation, inbox: Mapping[int, Telemetry]) -> None:
        """Score and store the open transition (the learner may queue its update)."""
        self._state = (obs, self._close(obs, inbox))

    def act_prepared(self, obs: Observation) -> Action:
        """Choose the action from the state `prepare` built (after the update it queued)."""
        prepared, self._state = self._state, None
        if prepared is None or prepared[0] is not obs:
            raise RuntimeError(f"agent {self.agent_id}: act_prepared without prepare")
        state = prepared[1]
        if self._dead:
            self._prev = None
            return hover(obs)
        a = self.learner.act(state, explore=self.learning)
        self._prev = (state, a, self._prev[2])
        return Action(agent=obs.agent, episode=obs.episode, step=obs.step, index=a)

    def end_episode(self, obs: Observation, inbox: Mapping[int, Telemetry]) -> None:
        self._close(obs, inbox)
        if self.learning:
            self.learner.end_episode()
        self._reset()

    def greedy(self, state: np.ndarray) -> int:
        return self.learner.greedy(state)


class CmadPolicy(DdqnPolicy):
    """CMAD-DDQN: a state from own sensing and the neighbours' telemetry (23 numbers in the
    paper's distance form, 35 with bearings: agent/state.py)."""

    method: ClassVar[str] = "cmad"
    sends = SENDS["cmad"]

    def _state_size(self) -> int:
        return cmad_state_size(self.cfg.state.max_neighbours, self.cfg.state.bearing)

    def build_state(self, obs, inbox):
        return cmad_state(obs, inbox, self.cfg.state)

    def c_o(self, obs, inbox):
        return neighbourhood_score_cmad(obs, inbox)

    def e_o(self, obs, inbox):
        return neighbourhood_energy_cmad(obs, inbox)


class MadPolicy(DdqnPolicy):
    """MAD-DDQN: own 5 numbers, no messages; C_o from the hub's neighbourhood_score."""

    method: ClassVar[str] = "mad"
    sends = SENDS["mad"]

    def _state_size(self) -> int:
        return MAD_STATE_SIZE

    def build_state(self, obs, inbox):
        return own_state(obs, self.cfg.state)

    def c_o(self, obs, inbox):
        return int(obs.neighbourhood_score)

    def e_o(self, obs, inbox):
        """No messages, so no neighbour's energy: its own, once for every member the hub's
        C_o counts (itself and its listed neighbours)."""
        return float(obs.energy) * (1 + len(obs.neighbours))


class MaddpgPolicy(Policy):
    """MADDPG (docs/MODEL.md, MADDPG): telemetry to every other UAV, transitions stored one step
    late because the critic's target needs the others' next actions (see maddpg.py)."""

    method: ClassVar[str] = "maddpg"
    sends = SENDS["maddpg"]

    def __init__(self, agent_id: int, n_agents: int, seed: int, cfg: AgentConfig):
        super().__init__(agent_id, n_agents, seed)
        self.cfg = cfg
        self.state_size = maddpg_obs_size(n_agents)
        self.learner = MADDPG(self.state_size, n_agents, agent_id, cfg.maddpg, seed)
        self.last_reward = None
        self._joint: tuple[Observation, np.ndarray] | None = None  # prepare -> act_prepared
        self._reset()

    def _reset(self) -> None:
        self._episode: int | None = None
        self._dead = False
        self._last_action: tuple[float, float] | None = None  # (heading, distance), float32
        self._last_pos: tuple[float, float, float] | None = None
        self._last_move: tuple[float, float, float] | None = None
        self._open: tuple[np.ndarray, float] | None = None  # O_{t-1}, awaiting A_{t-1} and r_t
        self._pending: tuple | None = None  # (O, A, r, O', terminal), awaiting A'

    def telemetry(self, obs: Observation) -> Telemetry | None:
        if not obs.alive:
            return None  # a dead UAV transmits nothing
        return self.own_telemetry(
            obs,
            last_action=self._last_action if self._last_action is not None else (),
            score_free=obs.score_free,
        )

    def _joint_actions(self, obs: Observation, inbox: Mapping[int, Telemetry]) -> np.ndarray:
        """A_{t-1} as the critic sees it, (U, 3): own from memory, others from `last_action`
        in this step's telemetry; zeros where unknown."""
        dmax = self.cfg.maddpg.max_distance
        out = np.zeros((self.n_agents, 3), dtype=np.float32)
        for k in range(self.n_agents):
            if k == self.agent_id:
                la = self._last_action
            else:
                tel = inbox.get(k)
                la = tel.last_action if is_fresh(obs, tel) else None
            if la is not None and len(la) == 2:
                out[k] = encode_action(la[0], la[1], dmax, self.cfg.maddpg.action_form)
        return out

    def _store(self, o, a, r, o2, a2, terminal) -> None:
        if self.learning:
            self.learner.observe(o, a, r, o2, a2, terminal)

    def _close(self, obs: Observation, inbox: Mapping[int, Telemetry], final: bool) -> np.ndarray:
        if self._episode != obs.episode:
            self._reset()
            self._episode = obs.episode
        joint = maddpg_joint_obs(obs, inbox, self.n_agents, self.cfg.state)
        if self._dead:
            return joint
        acts = self._joint_actions(obs, inbox)
        if self._pending is not None:  # its next actions are this step's A_{t-1}
            o, a, r, o2, terminal = self._pending
            self._store(o, a, r, o2, acts, terminal)
            self._pending = None
        if self._open is not None:
            m = self.cfg.maddpg
            scale = (
                ee_scale(self.cfg.state.e_hover, self.n_agents, obs.n_users)
                if m.reward == "coverage-range"
                else 1.0
            )
            self.last_reward = maddpg_reward(
                obs, inbox, self._last_pos, self._last_move, self.cfg.state,
                m.leave_penalty, m.alone_penalty, scale,
            )  # fmt: skip
            r = self.last_reward.total
            if not obs.alive:  # terminal: no bootstrap, next actions unused
                self._store(self._open, acts, r, joint, np.zeros_like(acts), True)
            elif final:  # truncation: nobody acts again; hold the others' last actions
                self._store(self._open, acts, r, joint, acts, False)
            else:
                self._pending = (self._open, acts, r, joint, False)
        self._open = joint
        if not obs.alive:
            self._dead = True
            self._open = None
        return joint

    def act(self, obs: Observation, inbox: Mapping[int, Telemetry]) -> Action:
        self.prepare(obs, inbox)
        return self.act_prepared(obs)

    def prepare(self, obs: Observation, inbox: Mapping[int, Telemetry]) -> None:
        """Close and store the transition this step completes (in a MaddpgGroup: queue its
        update), so that every agent's update can run stacked before any acts."""
        self._joint = (obs, self._close(obs, inbox, final=False))

    def act_prepared(self, obs: Observation) -> Action:
        prepared, self._joint = self._joint, None
        if prepared is None or prepared[0] is not obs:
            raise RuntimeError(f"agent {self.agent_id}: act_prepared without prepare")
        joint = prepared[1]
        if self._dead:
            self._last_action = None
            return hover(obs)
        m = self.cfg.maddpg
        u = self.learner.act_u(joint[self.agent_id], explore=self.learning)
        heading, distance = u_to_heading_distance(u, m.max_distance, m.action_form)
        heading, distance = float(np.float32(heading)), float(np.float32(distance))
        if heading >= 2 * math.pi:  # float32 rounding may land on 2 pi
            heading = 0.0
        dz = min(max(m.altitude - obs.pos[2], -m.max_distance), m.max_distance)
        move = (distance * math.cos(heading), distance * math.sin(heading), dz)
        self._last_action = (heading, distance)
        self._last_pos = obs.pos
        self._last_move = move
        return Action(agent=obs.agent, episode=obs.episode, step=obs.step, move=move)

    def end_episode(self, obs: Observation, inbox: Mapping[int, Telemetry]) -> None:
        self._close(obs, inbox, final=True)
        if self.learning:
            self.learner.end_episode()
        self._reset()


def random_moves(u: np.ndarray, max_distance: float) -> np.ndarray:
    """docs/MODEL.md, Random policy, from uniforms u (..., 3) in [0, 1): heading 2 pi u0, climb
    angle pi (u1 - 1/2), distance max_distance u2 -> 3D moves (..., 3). The one formula for the
    random policy, whether one agent draws its 3 numbers or the evaluator draws a batch."""
    heading = (2 * math.pi) * u[..., 0]
    climb = -math.pi / 2 + math.pi * u[..., 1]
    d = max_distance * u[..., 2]
    c = np.cos(climb)
    return np.stack([d * c * np.cos(heading), d * c * np.sin(heading), d * np.sin(climb)], -1)


class RandomPolicy(Policy):
    """docs/MODEL.md, Random policy: uniform heading in [0, 2 pi), climb angle uniform in [-pi/2,
    pi/2], distance U[0, 20] m, as a 3D move; no learning, no messages."""

    method: ClassVar[str] = "random"
    sends = SENDS["random"]
    max_distance = 20.0

    def __init__(self, agent_id: int, n_agents: int, seed: int, cfg: AgentConfig | None = None):
        super().__init__(agent_id, n_agents, seed)
        if cfg is not None:
            self.max_distance = cfg.maddpg.max_distance
        self.rng = np.random.default_rng(seed_streams(seed, agent_id, 1)[0])
        self.state_size = 0

    def act(self, obs: Observation, inbox: Mapping[int, Telemetry]) -> Action:
        if not obs.alive:
            return hover(obs)
        move = random_moves(self.rng.random(3), self.max_distance)
        return Action(
            agent=obs.agent, episode=obs.episode, step=obs.step, move=tuple(map(float, move))
        )


class HoverPolicy(Policy):
    """Always hovers (action 6): the energy floor and a smoke-test method."""

    method: ClassVar[str] = "hover"
    sends = SENDS["hover"]

    def __init__(self, agent_id: int, n_agents: int, seed: int, cfg: AgentConfig | None = None):
        super().__init__(agent_id, n_agents, seed)
        self.state_size = 0

    def act(self, obs: Observation, inbox: Mapping[int, Telemetry]) -> Action:
        return hover(obs)


METHODS: dict[str, type[Policy]] = {
    "cmad": CmadPolicy,
    "mad": MadPolicy,
    "maddpg": MaddpgPolicy,
    "random": RandomPolicy,
    "hover": HoverPolicy,
    "spread": SpreadPolicy,  # agent/reference.py
}


def make_policy(
    method: str, agent_id: int, n_agents: int, seed: int, cfg: AgentConfig | None = None
) -> Policy:
    """Build agent `agent_id`'s policy; `method` is one of METHODS (or an alias)."""
    name = ALIASES.get(method, method)
    if name not in METHODS:
        allowed = ", ".join(list(METHODS) + list(ALIASES))
        raise ValueError(f"unknown method {method!r}; allowed: {allowed}")
    if not 0 <= agent_id < n_agents:
        raise ValueError(f"agent_id {agent_id} outside 0..{n_agents - 1}")
    return METHODS[name](agent_id, n_agents, seed, cfg if cfg is not None else AgentConfig())
