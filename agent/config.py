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

from skycell.protocol.config import ConfigError, check


@dataclass
class StateConfig:
    """What the state builders scale by (docs/MODEL.md, State and reward). `e_ref`, the largest
    energy one move can cost in a step: 1738.08 J, a 10 m climb under zeng2019 with dt = 1 s
    (dt P(0) + m g zs). Every field is derived from the world by the scenario loader; the
    defaults here are what it derives for the paper's world, for code that builds a config
    without a scenario."""

    width: float = 1000.0
    height: float = 1000.0
    h_min: float = 50.0
    h_max: float = 300.0
    range_m: float = 500.0
    max_neighbours: int = 6
    e_ref: float = 1738.08

    def validate(self) -> None:
        check(self.width > 0, "width", self.width, "must be > 0 (metres)")
        check(self.height > 0, "height", self.height, "must be > 0 (metres)")
        check(self.h_max > self.h_min, "h_max", self.h_max, f"must be > h_min = {self.h_min}")
        check(self.range_m > 0, "range_m", self.range_m, "must be > 0 (metres)")
        check(0 <= self.max_neighbours <= 64, "max_neighbours", self.max_neighbours, "0..64")
        check(self.e_ref > 0, "e_ref", self.e_ref, "must be > 0 (joules)")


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


@dataclass
class MADDPGConfig:
    """docs/MODEL.md, MADDPG (Liu et al. 2020 as the paper uses it). Exploration noise is Gaussian
    in the actor's tanh space ([-1, 1] per action dimension), its std falling linearly from
    `noise_start` at the first training episode to `noise_end` at the last."""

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
    alone_penalty: float = 1.0
    device: str = "cpu"
    torch_threads: int = 1

    def __post_init__(self) -> None:
        self.actor_hidden = tuple(int(h) for h in self.actor_hidden)
        self.critic_hidden = tuple(int(h) for h in self.critic_hidden)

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
        _check_replay(self)
        check(math.isfinite(self.leave_penalty), "leave_penalty", self.leave_penalty, "finite")
        check(math.isfinite(self.alone_penalty), "alone_penalty", self.alone_penalty, "finite")
        check(self.device in ("cpu", "cuda") or self.device.startswith("cuda:"), "device",
              self.device, "must be 'cpu', 'cuda' or 'cuda:N'")  # fmt: skip
        check(self.torch_threads >= 1, "torch_threads", self.torch_threads, "must be >= 1")


@dataclass
class AgentConfig:
    """Everything an agent process needs besides its id, the fleet size and its seed."""

    state: StateConfig = field(default_factory=StateConfig)
    ddqn: DDQNConfig = field(default_factory=DDQNConfig)
    maddpg: MADDPGConfig = field(default_factory=MADDPGConfig)

    def validate(self) -> None:
        for name in ("state", "ddqn", "maddpg"):
            try:
                getattr(self, name).validate()
            except ConfigError as exc:
                if exc.field.startswith(name + "."):
                    raise
                raise ConfigError(f"{name}.{exc.field}", exc.value, exc.allowed) from None
