"""The interface every method (CMAD-DDQN, MAD-DDQN, MADDPG, random, hover, spread) implements.

The agent runtime (agent/runtime.py) is a state machine driven by messages; at each step it
hands the policy the agent's own observation and the telemetry its neighbours sent, and
sends what the policy returns. A policy never sees the world except through these messages,
so the same object runs in the in-process swarm and as an OS process over Zenoh.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from typing import ClassVar, Literal

from skycell.protocol.messages import Action, Observation, Telemetry

Sends = Literal["none", "neighbours", "all"]
# Continuous moves keep this relative slack below the world's largest step, max(xy_step,
# z_step) (+1e-9 m): the float32 rounding of Action.move could otherwise lift a full step over
# it and have it refused (a hover). Measured before it was kept: 49.9 % of MADDPG's moves.
MOVE_SLACK = 1e-6


class Policy(ABC):
    """One UAV's decision maker.

    `sends` declares who gets this agent's telemetry, so the overhead accounting follows
    from what actually goes over the bus: "neighbours" (CMAD-DDQN: the observation's
    audience), "all" (MADDPG: every other alive UAV, which the hub also puts in the
    audience), "none" (MAD-DDQN, random, hover, spread: no messages at all).
    """

    method: ClassVar[str]
    sends: ClassVar[Sends] = "none"

    def __init__(self, agent_id: int, n_agents: int, seed: int):
        self.agent_id = agent_id
        self.n_agents = n_agents
        self.seed = seed
        self.learning = False
        self._prepared: tuple[Observation, Mapping[int, Telemetry]] | None = None

    def telemetry(self, obs: Observation) -> Telemetry | None:
        """What this agent tells its audience this step (None: nothing is sent). A dead UAV
        transmits nothing (docs/MODEL.md, Channel)."""
        if self.sends == "none" or not obs.alive:
            return None
        return self.own_telemetry(obs)

    def own_telemetry(self, obs: Observation, **extra) -> Telemetry:
        """The telemetry (docs/MODEL.md, Neighbours and telemetry) from this agent's own
        observation; `extra` adds a method's own fields (MADDPG: last_action, score_free)."""
        return Telemetry(
            sender=self.agent_id,
            episode=obs.episode,
            step=obs.step,
            pos=obs.pos,
            score=obs.score,
            energy=obs.energy,
            **extra,
        )

    @abstractmethod
    def act(self, obs: Observation, inbox: Mapping[int, Telemetry]) -> Action:
        """Build the state from `obs` and the telemetry received this step (`inbox`, by
        sender id; a neighbour whose message missed the deadline is simply absent), score
        the previous transition, store and learn when `self.learning`, and choose an action
        for step obs.step."""

    def prepare(self, obs: Observation, inbox: Mapping[int, Telemetry]) -> None:
        """The first half of `act`, for a runtime that acts in two phases (in-process grouped
        training, tools/swarm/local_swarm.py): every agent prepares, the learners' stacked update
        runs, then every agent calls `act_prepared(obs)`. The pair must mean exactly `act`.
        Default: remember the arguments; a learner overrides it to store its transition."""
        self._prepared = (obs, inbox)

    def act_prepared(self, obs: Observation) -> Action:
        """The second half of `act` for the `obs` last given to `prepare`."""
        prepared, self._prepared = self._prepared, None
        if prepared is None or prepared[0] is not obs:
            raise RuntimeError(f"agent {self.agent_id}: act_prepared without prepare")
        return self.act(*prepared)

    def end_episode(self, obs: Observation, inbox: Mapping[int, Telemetry]) -> None:
        """The episode ended at `obs` (obs.done): close the last transition (truncation),
        advance schedules such as epsilon. Default: nothing to do."""
        return None
