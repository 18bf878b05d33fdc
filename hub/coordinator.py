"""The hub's side of the lockstep step for one live world, as a state machine.

Phases 1 and 4 of the step (docs/ZENOH.md, "The step and its deadlines"): publish each agent's
observation, collect one action per agent (until all have answered or the transport calls
`on_deadline`: a missing action hovers and is counted), advance the world, repeat. Telemetry
never passes through here. Like the agent machine it never blocks, so the in-process bus and
the Zenoh hub drive the same code.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from time import perf_counter
from typing import Literal

import numpy as np

from skycell.hub.world import StepInfo, World
from skycell.protocol import keys
from skycell.protocol.bounds import Bounds
from skycell.protocol.codec import encode
from skycell.protocol.errors import ProtocolError
from skycell.protocol.messages import Action, End, Observation
from skycell.protocol.rejects import RejectLog

Send = Callable[[str, bytes], None]
Topology = Literal["anr", "global"]
HOVER = 6


@dataclass
class HubCounters:
    missed_actions: int = 0
    stale_actions: int = 0
    impostor_actions: int = 0
    duplicate_actions: int = 0
    absent_actions: int = 0  # steps an absent (gone) agent's UAV hovered without being waited for
    world_steps: int = 0
    episodes_done: int = 0
    episode_summaries: list[dict] = field(default_factory=list)


class Coordinator:
    """Clock and world of one live swarm (a World with R = 1).

    `topology` says what each agent's observation lists as neighbours and audience: "anr" (the
    nearest-K within range: docs/MODEL.md, Neighbours and telemetry) or "global" (every other alive
    UAV: MADDPG's global telemetry). It is the only thing the hub knows of the method.
    """

    def __init__(
        self,
        world: World,
        episodes: int,
        send: Send,
        topology: Topology = "anr",
        prefix: str = "sc",
        rejects: RejectLog | None = None,
        on_step: Callable[[Coordinator, StepInfo], None] | None = None,
        bounds: Bounds | None = None,
    ):
        if world.R != 1:
            raise ValueError(f"a live swarm runs one world, got R = {world.R}")
        self.world = world
        self.episodes = episodes
        self.steps = world.cfg.steps
        self.send = send
        self.topology = topology
        self.prefix = prefix
        self.rejects = rejects if rejects is not None else RejectLog()
        self.on_step = on_step
        self.bounds = bounds  # actions outside them are refused (protocol/bounds.py)
        self.counters = HubCounters()
        self.episode = -1
        self.info: StepInfo | None = None
        self.actions: dict[int, Action] = {}
        self.pending: set[int] = set()
        self.finished = False
        self.known = range(world.U)
        # Agents the transport reports gone (liveliness token lost): their UAVs hover without
        # being waited for and drop out of the others' neighbour lists until they rejoin. The
        # in-process swarm never marks anyone absent.
        self.absent: set[int] = set()
        # Every message the hub sends or receives, as (key, bytes) in order, while a recorder
        # wants them (None: not kept). The recorder takes them a step at a time, which costs
        # a list append per message instead of a call chain.
        self.log: list[tuple[str, bytes]] | None = None
        self._obs_cache: tuple | None = None  # (info, absent, observations) of this step
        # Seconds in `_publish` (observations built, encoded, sent, and the step callback) and
        # in its sends alone, summed over every publish: the hub's benchmark splits a step's
        # time with them (hub/process.py), as `World.profile` splits the world's.
        self.publish_s = 0.0
        self.send_s = 0.0

    # -- publishing -------------------------------------------------------------------------
    def start_episode(self) -> None:
        self.episode += 1
        self.info = self.world.reset()
        self._publish()

    def observation(self, j: int) -> Observation:
        """Agent `j`'s observation of the current step."""
        return self.observations()[j]

    def observations(self) -> list[Observation]:
        """Every agent's observation of the current step, built when the step is published
        (and again if the absent set changed since) from the step's arrays turned into Python
        values in one go: the same values as reading them element by element, at a fraction
        of the cost."""
        info = self.info
        assert info is not None
        cached = self._obs_cache
        if cached is not None and cached[0] is info and cached[1] == self.absent:
            return cached[2]
        u = self.world.U
        alive = info.alive[0].tolist()
        if self.topology == "global":
            alive_ids = [k for k in range(u) if alive[k]]
            neighbours = [
                tuple(k for k in alive_ids if k != j) if alive[j] else () for j in range(u)
            ]
            audience = neighbours
        else:
            rows = info.neighbours[0].tolist()
            neighbours = [tuple(int(k) for k in row if k >= 0) for row in rows]
            # j's audience: every other i whose row lists j, in increasing i
            aud: list[list[int]] = [[] for _ in range(u)]
            for i, row in enumerate(rows):
                for k in row:
                    if k >= 0 and k != i and k < u and k == int(k):
                        a = aud[int(k)]
                        if not a or a[-1] != i:
                            a.append(i)
            audience = [tuple(a) for a in aud]
        if self.absent:
            gone = self.absent
            neighbours = [tuple(k for k in nb if k not in gone) for nb in neighbours]
            audience = [tuple(k for k in au if k not in gone) for au in audience]
        pos = info.pos[0].tolist()
        score = info.score[0].tolist()
        energy = info.energy[0].tolist()
        energy_used = info.energy_used[0].tolist()
        energy_left = info.energy_left[0].tolist()
        executed = info.executed[0].tolist()
        nscore = info.neighbourhood_score[0].tolist()
        score_free = info.score_free[0].tolist()
        episode = self.episode
        step = int(info.step)
        fairness = float(info.fairness_free[0])
        n_users = int(self.world.N)
        done = bool(info.step >= self.steps)
        out = [
            Observation(
                episode=episode,
                step=step,
                agent=j,
                pos=tuple(float(v) for v in pos[j]),
                score=int(score[j]),
                energy=float(energy[j]),
                energy_used=float(energy_used[j]),
                energy_left=float(energy_left[j]),
                alive=bool(alive[j]),
                executed=bool(executed[j]),
                neighbours=neighbours[j],
                audience=audience[j],
                neighbourhood_score=int(nscore[j]),
                score_free=int(score_free[j]),
                fairness_free=fairness,
                n_users=n_users,
                done=done,
            )
            for j in range(u)
        ]
        self._obs_cache = (info, set(self.absent), out)
        return out

    def _publish(self) -> None:
        t0 = perf_counter()
        self.actions = {}
        self.pending = set(self.known) - self.absent
        self.counters.absent_actions += len(self.absent)
        send, prefix, log = self.send, self.prefix, self.log
        self._obs_cache = None  # always from the step's arrays as they are now
        sent = 0.0
        for j, obs in zip(self.known, self.observations(), strict=True):
            key, data = keys.obs(j, prefix), encode(obs)
            ts = perf_counter()
            send(key, data)
            sent += perf_counter() - ts
            if log is not None:
                log.append((key, data))
        if self.on_step is not None and self.info is not None:
            self.on_step(self, self.info)
        self.send_s += sent
        self.publish_s += perf_counter() - t0

    # -- collecting -------------------------------------------------------------------------
    def on_action(self, key: str, payload: bytes) -> None:
        if self.log is not None:
            self.log.append((key, payload))
        act = self.rejects.safe_decode(payload, expect=Action, known_agents=self.known)
        if act is None:
            return
        if keys.action(act.agent, self.prefix) != key:
            self.counters.impostor_actions += 1
            self.rejects.reject(
                ProtocolError(
                    "Action",
                    "agent",
                    f"id {act.agent} arrived on key {key}",
                    reason="unexpected",
                    value=act.agent,
                )
            )
            return
        if (act.episode, act.step) != (self.episode, int(self.info.step)):
            self.counters.stale_actions += 1
            return
        if act.agent not in self.pending:
            self.counters.duplicate_actions += 1
            return
        if self.bounds is not None:
            try:
                self.bounds.check_action(act)
            except ProtocolError as err:  # still pending: a corrected one, or the deadline
                self.rejects.reject(err, source=key)
                return
        self.actions[act.agent] = act
        self.pending.discard(act.agent)

    def mark_absent(self, j: int) -> None:
        """Agent `j` is gone (transport): stop waiting for it; its UAV hovers."""
        if j in self.known and j not in self.absent:
            self.absent.add(j)
            if j in self.pending:
                self.pending.discard(j)
                self.counters.missed_actions += 1

    def mark_present(self, j: int) -> None:
        """Agent `j` is back (rejoined): from the next step on it is waited for again."""
        self.absent.discard(j)

    @property
    def ready(self) -> bool:
        return not self.pending

    def on_deadline(self) -> None:
        """The step's clock ran out: agents that did not answer hover this step."""
        self.counters.missed_actions += len(self.pending)
        self.pending = set()

    # -- advancing --------------------------------------------------------------------------
    def advance(self) -> None:
        """Apply the collected actions, step the world, publish; or close the episode/run."""
        info = self.info
        assert info is not None and self.ready
        if info.step >= self.steps:
            self.counters.episodes_done += 1
            self.counters.episode_summaries.append(
                {k: float(v[0]) for k, v in self.world.episode_summary().items()}
            )
            if self.episode + 1 >= self.episodes:
                self.finished = True
                key, data = keys.end(self.prefix), encode(End(reason="done"))
                self.send(key, data)
                if self.log is not None:
                    self.log.append((key, data))
                return
            self.start_episode()
            return
        index, cont = self._actions()
        if cont:
            self.info = self.world.step(self._moves(index, cont))
        else:
            self.info = self.world.step_discrete(index)
        self.counters.world_steps += 1
        self._publish()

    def _actions(self) -> tuple[np.ndarray, dict[int, tuple[float, float, float]]]:
        """(1, U) discrete action indices (missing: hover) and the continuous moves."""
        index = np.full((1, self.world.U), HOVER, dtype=np.int64)
        cont: dict[int, tuple[float, float, float]] = {}
        for j, act in self.actions.items():
            if act.move is not None:
                cont[j] = act.move
            else:
                index[0, j] = act.index
        return index, cont

    def _moves(self, index: np.ndarray, cont: dict[int, tuple[float, float, float]]) -> np.ndarray:
        """Desired displacements (1, U, 3): the discrete actions', then the continuous ones."""
        moves = np.asarray(World.discrete_moves(index, self.world.cfg), dtype=np.float64)
        for j, mv in cont.items():
            moves[0, j] = mv
        return moves
