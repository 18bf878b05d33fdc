"""The learners' configuration: every default of docs/MODEL.md's Learners, in one place.

Plain dataclasses, filled strictly from a scenario file by `skycell.protocol.config.from_mapping`
(unknown keys and out-of-range values are errors naming the field). The agent knows no physics:
the few world quantities its state needs (area, altitude band, range, e_ref) are copied here by
the scenario loader from the world configuration, so `agent/` never imports `skycell.hub`. Those
copies, the learners' episode counts and MADDPG's altitude and step are derived
(`tools/scenario.py`, `DERIVED`): a scenario file or `--set` that sets one is refused.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from skycell.protocol.config import ConfigError, check

DDQN_REWARDS = ("ee", "paper")  # agent.reward (agent/reward.py)
# agent.state.neighbours, CMAD-DDQN's view of a neighbour (agent/state.py): "bearing" adds
# where it is (x and y offsets) to the paper's distance, score and energy; "distance" is the
# paper's. A mapping or checkpoint saved before the choice existed had the paper's.
NEIGHBOUR_FORMS = ("bearing", "distance")
OLD_NEIGHBOURS = "distance"
# where each learner's reward is named in the agent config, and what a mapping or checkpoint
# saved before rewards were a choice learnt (the paper's)
REWARD_FIELD: dict[str, tuple[tuple[str, ...], str]] = {
    "cmad": (("reward",), "paper"),
    "mad": (("reward",), "paper"),
    "maddpg": (("maddpg", "reward"), "interference-free"),
}


def reward_of(method: str, agent: dict[str, Any]) -> str:
    """`method`'s reward in an agent-config mapping (a scenario's `agent` section, a
    checkpoint's hyperparameters): "" for a method without one, the paper's where a mapping
    written before rewards were a choice names none."""
    field, old = REWARD_FIELD.get(method, (None, ""))
    if field is None:
        return ""
    node: Any = agent
    for part in field:
        node = node.get(part) if isinstance(node, dict) else None
    return str(node) if node is not None else old


@dataclass
class StateConfig:
    """What the state builders scale by (docs/MODEL.md, State and reward). `e_ref`, the largest
    energy one move can cost in a step: 1738.08 J, a 10 m climb under zeng2019 with dt = 1 s
    (dt P(0) + m g zs). Every field but `neighbours` is derived from the world by the scenario
    loader; the defaults here are what it derives for the paper's world, for code that builds
    a config without a scenario. `neighbours` is CMAD-DDQN's view of a neighbour
    (NEIGHBOUR_FORMS, agent/state.py)."""

    width: float = 1000.0
    height: float = 1000.0
    h_min: float = 50.0
    h_max: float = 300.0
    range_m: float = 500.0
    max_neighbours: int = 6
    e_ref: float = 1738.08
    e_hover: float = 168.48  # dt P(0): the EE reward's unit of energy (agent/reward.py)
    z_step: float = 10.0  # world.uavs.z_step: the spread policy's largest climb
    neighbours: str = "bearing"  # NEIGHBOUR_FORMS: the one field a scenario sets

    @property
    def bearing(self) -> bool:
        return self.neighbours == "bearing"

    def validate(self) -> None:
        allowed = ", ".join(repr(f) for f in NEIGHBOUR_FORMS)
        check(
            self.neighbours in NEIGHBOUR_FORMS, "neighbours", self.neighbours, f"one of {allowed}"
        )
        check(self.width > 0, "width", self.width, "must be > 0 (metres)")
        check(self.height > 0, "height", self.height, "must be > 0 (metres)")
        check(self.h_max > self.h_min, "h_max", self.h_max, f"must be > h_min = {self.h_min}")
        check(self.range_m > 0, "range_m", self.range_m, "must be > 0 (metres)")
        check(0 <= self.max_neighbours <= 64, "max_neighbours", self.max_neighbours, "0..64")
        check(self.e_ref > 0, "e_ref", self.e_ref, "must be > 0 (joules)")
        check(self.e_hover > 0, "e_hover", self.e_hover, "must be > 0 (joules)")
        check(self.z_step > 0, "z_step", self.z_step, "must be > 0 (metres)")


def _check_replay(cfg: DDQNConfig | MADDPGConfig) -> None:
    """The replay and minibatch fields both learners share."""
    check(cfg.batch_size >= 1, "batch_size", cfg.batch_size, "must be >= 1")
    check(
        cfg.buffer_size >= cfg.batch_size,
        "buffer_size",
        cfg.buffer_size,
        f"must be >= batch_size = {cfg.batch_size}",
    )
    check(
        cfg.batch_size <= cfg.learning_starts <= cfg.buffer_size,
        "learning_starts",
        cfg.learning_starts,
        f"must be in [batch_size = {cfg.batch_size}, buffer_size = {cfg.buffer_size}]",
    )
    check(cfg.train_every >= 1, "train_every", cfg.train_every, "must be >= 1 (steps)")


def _check_hidden(name: str, hidden: tuple[int, ...]) -> None:
    check(
        len(hidden) >= 1 and all(int(h) >= 1 for h in hidden),
        name,
        hidden,
        "must be a non-empty list of layer widths >= 1",
    )


@dataclass
class DDQNConfig:
    """Paper Table 3 (docs/MODEL.md, DDQN). `learning_starts` must hold at least one minibatch: the
    paper learns "once the buffer holds one minibatch", never on a partial one."""

    hidden: tuple[int, ...] = (128, 64)
    lr: float = 1e-4
    rms_alpha: float = 0.99
    rms_eps: float = 1e-8
    gamma: float = 0.95
    buffer_size: int = 10_000
    batch_size: int = 1024
    learning_starts: int = 1024
    train_every: int = 1
    target_period: int = 100
    eps_start: float = 1.0
    eps_end: float = 0.01
    episodes: int = 250
    device: str = "cpu"
    torch_threads: int = 1

    def __post_init__(self) -> None:
        self.hidden = tuple(int(h) for h in self.hidden)

    def validate(self) -> None:
        _check_hidden("hidden", self.hidden)
        check(self.lr > 0, "lr", self.lr, "must be > 0")
        check(0 < self.rms_alpha < 1, "rms_alpha", self.rms_alpha, "must be in (0, 1)")
        check(self.rms_eps > 0, "rms_eps", self.rms_eps, "must be > 0")
        check(0 <= self.gamma <= 1, "gamma", self.gamma, "must be in [0, 1]")
        _check_replay(self)
        check(self.target_period >= 1, "target_period", self.target_period, "must be >= 1")
        check(0 <= self.eps_end <= 1, "eps_end", self.eps_end, "must be in [0, 1]")
        check(0 <= self.eps_start <= 1, "eps_start", self.eps_start, "must be in [0, 1]")
        check(self.episodes >= 1, "episodes", self.episodes, "must be >= 1")
        check(self.device in ("cpu", "cuda") or self.device.startswith("cuda:"), "device",
              self.device, "must be 'cpu', 'cuda' or 'cuda:N'")  # fmt: skip
        check(self.torch_threads >= 1, "torch_threads", self.torch_threads, "must be >= 1")


# agent.maddpg.reward: which interference-free connectivity c_free Liu's reward counts
# (docs/MODEL.md, MADDPG); the first is the default
MADDPG_REWARDS = ("coverage-range", "interference-free")
COVERAGE_RANGE_M = 250.0  # agent.maddpg.coverage_range_m's default (MADDPGConfig says why)
# agent.maddpg.action_form: how the actor's tanh output maps onto the disc of moves
# (agent/maddpg.py); the first is the default, "polar" is Liu's and every checkpoint's before it
MADDPG_ACTION_FORMS = ("cartesian", "polar")


@dataclass
class MADDPGConfig:
    """docs/MODEL.md, MADDPG (Liu et al. 2020 as the paper uses it). Exploration noise is Gaussian
    in the actor's tanh space ([-1, 1] per action dimension), its std falling linearly from
    `noise_start` at the first training episode to `noise_end` at the last.

    `reward` picks what Liu's reward f_t sum c_free / sum e counts as a covered user. Under the
    a2g channel the strongest UAV's interference-free SNR clears the threshold everywhere in the
    paper's area, so "interference-free" (the reward before coverage ranges, kept by name so
    that runs trained with it can say so) counts every user from anywhere and cannot tell a
    spread swarm from a bunched one: it pays for hovering. "coverage-range" (the default)
    counts a user only when its strongest UAV is also within `coverage_range_m` (3D), as Liu
    et al. score coverage within each UAV's range. The scenario loader turns it into the hub's
    world.channel.free_range_m (tools/scenario.py). 250 m: from 100 m altitude to the edge of
    one eighth of the 1 km^2 area (a 200 m radius), sqrt(200^2 + 100^2) = 224 m, rounded up,
    so eight UAVs can cover the area only by spreading out.

    `action_form` (agent/maddpg.py says why): "cartesian", the default, or "polar" (Liu's
    heading and distance outputs, in which every trained actor collapsed onto hovering). A
    checkpoint flies and learns with the form it was trained in, whatever the run sets."""

    altitude: float = 100.0
    max_distance: float = 20.0
    actor_hidden: tuple[int, ...] = (128, 64)
    critic_hidden: tuple[int, ...] = (128, 64)
    actor_lr: float = 1e-4
    critic_lr: float = 1e-3
    tau: float = 0.01
    gamma: float = 0.95
    noise_start: float = 0.5
    noise_end: float = 0.02
    episodes: int = 250
    buffer_size: int = 10_000
    batch_size: int = 1024
    learning_starts: int = 1024
    train_every: int = 1
    leave_penalty: float = 10.0
    # actor loss + actor_reg * mean(pre-tanh output^2), as Lowe et al.'s MADDPG code does
    # (1e-3): without it the distance output saturated at tanh = -1 (0 m) and the greedy
    # actor hovered whatever the reward preferred (docs/MODEL.md, MADDPG)
    actor_reg: float = 1e-3
    alone_penalty: float = 1.0
    device: str = "cpu"
    torch_threads: int = 1
    reward: str = MADDPG_REWARDS[0]
    coverage_range_m: float = COVERAGE_RANGE_M
    action_form: str = MADDPG_ACTION_FORMS[0]

    def __post_init__(self) -> None:
        self.actor_hidden = tuple(int(h) for h in self.actor_hidden)
        self.critic_hidden = tuple(int(h) for h in self.critic_hidden)

    @property
    def free_range_m(self) -> float:
        """The hub's world.channel.free_range_m this reward needs (0: none)."""
        return self.coverage_range_m if self.reward == "coverage-range" else 0.0

    def validate(self) -> None:
        check(self.altitude > 0, "altitude", self.altitude, "must be > 0 (metres)")
        check(self.max_distance > 0, "max_distance", self.max_distance, "must be > 0 (metres)")
        _check_hidden("actor_hidden", self.actor_hidden)
        _check_hidden("critic_hidden", self.critic_hidden)
        check(self.actor_lr > 0, "actor_lr", self.actor_lr, "must be > 0")
        check(self.critic_lr > 0, "critic_lr", self.critic_lr, "must be > 0")
        check(0 < self.tau <= 1, "tau", self.tau, "must be in (0, 1]")
        check(0 <= self.gamma <= 1, "gamma", self.gamma, "must be in [0, 1]")
        check(self.noise_start >= 0, "noise_start", self.noise_start, "must be >= 0")
        check(self.noise_end >= 0, "noise_end", self.noise_end, "must be >= 0")
        check(self.episodes >= 1, "episodes", self.episodes, "must be >= 1")
        check(
            self.action_form in MADDPG_ACTION_FORMS,
            "action_form",
            self.action_form,
            "allowed: " + ", ".join(MADDPG_ACTION_FORMS),
        )
        _check_replay(self)
        check(math.isfinite(self.leave_penalty), "leave_penalty", self.leave_penalty, "finite")
        check(
            math.isfinite(self.actor_reg) and self.actor_reg >= 0,
            "actor_reg",
            self.actor_reg,
            "must be finite and >= 0",
        )
        check(math.isfinite(self.alone_penalty), "alone_penalty", self.alone_penalty, "finite")
        check(self.device in ("cpu", "cuda") or self.device.startswith("cuda:"), "device",
              self.device, "must be 'cpu', 'cuda' or 'cuda:N'")  # fmt: skip
        check(self.torch_threads >= 1, "torch_threads", self.torch_threads, "must be >= 1")
        allowed = ", ".join(repr(r) for r in MADDPG_REWARDS)
        check(self.reward in MADDPG_REWARDS, "reward", self.reward, f"one of {allowed}")
        check(
            math.isfinite(self.coverage_range_m) and self.coverage_range_m > 0,
            "coverage_range_m",
            self.coverage_range_m,
            "must be finite and > 0 (metres)",
        )
        check(
            self.reward == "coverage-range" or self.coverage_range_m == COVERAGE_RANGE_M,
            "coverage_range_m",
            self.coverage_range_m,
            f"is a reward option on a method that does not use it: reward {self.reward!r} "
            "counts users at any distance; set reward = 'coverage-range' or drop it",
        )


@dataclass
class SpreadConfig:
    """The `spread` reference policy (docs/MODEL.md, Reference policies; agent/reference.py).

    `altitude` (metres) is where the UAVs hover; unset, the world's start altitude
    (world.uavs.initial_altitude), which the loader copies into `flight_altitude`, the value
    the policy flies (derived: a scenario sets `altitude`, never `flight_altitude`). `grid`:
    [rows, cols], or empty for the automatic choice (agent/reference.py spread_grid). Whether
    the altitude lies in the world's band and the grid has a place for every UAV needs the
    world: the loader checks it (tools/scenario.py derive)."""

    altitude: float | None = None
    grid: tuple[int, ...] = ()
    flight_altitude: float = 100.0

    def __post_init__(self) -> None:
        self.grid = tuple(int(v) for v in self.grid)

    def validate(self) -> None:
        check(self.altitude is None or self.altitude > 0, "altitude", self.altitude,
              "must be > 0 (metres), or unset for world.uavs.initial_altitude")  # fmt: skip
        check(
            len(self.grid) in (0, 2) and all(v >= 1 for v in self.grid),
            "grid",
            list(self.grid),
            "must be [rows, cols], both >= 1, or [] (automatic)",
        )
        check(self.flight_altitude > 0, "flight_altitude", self.flight_altitude, "must be > 0")


@dataclass
class AgentConfig:
    """Everything an agent process needs besides its id, the fleet size and its seed.

    `reward` is the DDQN learners' reward (CMAD-DDQN and MAD-DDQN alike; agent/reward.py):
    "ee", the neighbourhood's served users per joule, or "paper", Eq. 9-10 as printed. MADDPG
    keeps its own (`maddpg.reward`)."""

    reward: str = "ee"
    state: StateConfig = field(default_factory=StateConfig)
    ddqn: DDQNConfig = field(default_factory=DDQNConfig)
    maddpg: MADDPGConfig = field(default_factory=MADDPGConfig)
    spread: SpreadConfig = field(default_factory=SpreadConfig)

    def validate(self) -> None:
        allowed = ", ".join(repr(r) for r in DDQN_REWARDS)
        check(self.reward in DDQN_REWARDS, "reward", self.reward, f"one of {allowed}")
        for name in ("state", "ddqn", "maddpg", "spread"):
            try:
                getattr(self, name).validate()
            except ConfigError as exc:
                if exc.field.startswith(name + "."):
                    raise
                raise ConfigError(f"{name}.{exc.field}", exc.value, exc.allowed) from None
