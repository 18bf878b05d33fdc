"""The message types of one lockstep step and of membership (docs/ZENOH.md, "Membership" and
"The step and its deadlines").

Plain frozen dataclasses: no physics, no torch. `protocol/codec.py` turns them into msgpack
bytes and back, validating every field; `protocol/accounting.py` counts what goes on the wire.

Agent ids are small integers 0..N-1 assigned by the hub on join. Positions are metres
(x, y, h); energies joules; headings radians.
"""

from __future__ import annotations

from dataclasses import dataclass, field

SCHEMA_VERSION = 1


@dataclass(frozen=True, slots=True)
class Join:
    """Agent -> hub: asks for an id. `wanted` is the id it held before a restart (or -1);
    `session` is the sender's transport session id, so the hub can bind the id to it and
    reject impostors."""

    session: str
    method: str
    wanted: int = -1


@dataclass(frozen=True, slots=True)
class Welcome:
    """Hub -> agent: the id it now holds and what it needs to build its policy."""

    session: str
    agent: int
    n_agents: int
    seed: int
    method: str
    scenario: dict = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class Observation:
    """Hub -> agent j at step t: its local sensing after the world advanced to step t.

    `neighbours` are the ids whose telemetry this agent needs (CMAD: the ANR list, alive
    UAVs within range, nearest first, at most K; MADDPG: every other alive UAV).
    `audience` are the ids that need this agent's telemetry (those that list it as a
    neighbour: nearest-K is not symmetric). Telemetry then flows between agents directly.
    `neighbourhood_score` (own score plus the neighbours' scores, computed by the hub) is
    only for MAD-DDQN, whose U comes from the environment. `score_free` and
    `fairness_free` (interference-free coverage) feed MADDPG's own training signal.
    `done` marks the last step of an episode (truncation), `alive` false a dead UAV
    (terminal)."""

    episode: int
    step: int
    agent: int
    pos: tuple[float, float, float]
    score: int
    energy: float
    energy_used: float
    energy_left: float
    alive: bool
    executed: bool
    neighbours: tuple[int, ...]
    audience: tuple[int, ...]
    neighbourhood_score: int
    score_free: int
    fairness_free: float
    n_users: int
    done: bool


@dataclass(frozen=True, slots=True)
class Telemetry:
    """Agent j -> agent k (one message per link) at step t: what a UAV tells a neighbour.

    `last_action` is MADDPG's (heading, distance) and empty for the other methods;
    `score_free` is only meaningful for MADDPG (0 otherwise)."""

    sender: int
    episode: int
    step: int
    pos: tuple[float, float, float]
    score: int
    energy: float
    last_action: tuple[float, ...] = ()
    score_free: int = 0


@dataclass(frozen=True, slots=True)
class Action:
    """Agent j -> hub at step t. Exactly one of: `index` in 0..6 (the 7 discrete moves of
    docs/MODEL.md, Kinematics) or `move` = (dx, dy, dz) metres for continuous methods (MADDPG,
    random)."""

    agent: int
    episode: int
    step: int
    index: int = -1
    move: tuple[float, float, float] | None = None


@dataclass(frozen=True, slots=True)
class Leave:
    """Agent -> hub: leaving cleanly (SIGTERM, end of run)."""

    agent: int
    session: str


@dataclass(frozen=True, slots=True)
class End:
    """Hub -> all: the run is over; agents close their sessions and exit."""

    reason: str = "done"


MESSAGE_TYPES: tuple[type, ...] = (Join, Welcome, Observation, Telemetry, Action, Leave, End)
