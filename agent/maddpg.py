"""MADDPG for one UAV, decentralised execution *and* decentralised training (docs/MODEL.md, MADDPG).

Liu et al. 2020 as the CMAD-DDQN paper uses it: fixed altitude, 2D continuous action
(heading in [0, 2 pi), distance in [0, max_distance]), an actor per agent on its own
observation, a centralised critic per agent on every agent's observation and action.

Each agent is its own process, so "centralised" here means "built from global telemetry":
- every agent's observation is rebuilt from the telemetry table (state.maddpg_joint_obs);
- every other agent's action is the (heading, distance) it reported in `Telemetry.last_action`.

The critic target needs the other agents' *next* actions, a'_k = mu'_k(o'_k), but a
decentralised agent does not hold their (target) actors. Our choice: use the actions they
actually took at the next step (reported in the telemetry one step later), so a transition is
stored one step late; the agent's own next action is its own target actor on its own next
observation, as in MADDPG. The others' taken actions carry their exploration noise: this is a
sampled, on-behaviour estimate of their policies rather than the target policies (Lowe et al.
2017 Sec. 4.2 infer others' policies; we use the samples directly). The episode's last
(truncated) transition has no next action from anyone: there we hold the others' last actions.

The action space is Liu's (a heading and a distance up to max_distance: the disc of moves), and
(heading, distance) is what goes over the wire; the actor parametrises that disc in Cartesian
form. Its tanh output u in [-1, 1]^2 is the move over max_distance, pulled onto the unit disc
when it lies outside: move = max_distance u / max(1, |u|). Actions enter the critic the same
way, (dx, dy, distance) / max_distance, computed from a reported (heading, distance) for the
others. Why not the polar form (heading = pi (u0 + 1), distance = max_distance (u1 + 1) / 2,
critic features cos and sin of the heading), as before: there the heading's gradient is
proportional to the distance, so an actor whose first moves point the wrong way learns to
shorten them, and at distance 0 it can no longer learn where to go: every trained MADDPG
collapsed onto hovering (87 % of its steps under 1 m) although its reward pays a spread
placement 30 % more per step than hovering where it starts (docs/MODEL.md, MADDPG). In
Cartesian form the hover point is an ordinary interior point whose gradient points at the
better direction. `agent.maddpg.action_form = "polar"` keeps the old form, for the record
and for checkpoints trained in it (every one saved before the choice; the shipped `paper`
set's). Exploration adds Gaussian noise in u space (clipped to [-1, 1]), its std linear in
the episode index. A learner's state records its form (`action_form`, "polar" where absent);
a checkpoint's policies are built in that form (agent/checkpoint.py), and a state of another
form than the learner's is refused, never flown with a mapping it was not trained for.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from skycell.agent.config import MADDPGConfig
from skycell.agent.ddqn import linear_schedule, mlp, seed_streams, torch_device
from skycell.agent.policy import MOVE_SLACK
from skycell.agent.replay_buffer import ReplayBuffer
from skycell.agent.stacked import SOLO, Seat

ACTION_FEATURES = 3  # cartesian: dx, dy, distance over max_distance; polar: cos, sin, distance
ACTION_FORM = "cartesian"  # the default form (agent/config.py MADDPG_ACTION_FORMS)
OLD_FORM = "polar"  # a learner state that names none was trained before the choice
TWO_PI = 2.0 * math.pi
NETS = ("actor", "actor_target", "critic", "critic_target")
_NORM_EPS = 1e-12  # keeps the gradient of |u| finite at u = 0


def u_to_heading_distance(
    u: np.ndarray, max_distance: float, form: str = ACTION_FORM
) -> tuple[float, float]:
    """The actor's u in [-1, 1]^2 -> heading in [0, 2 pi), distance in [0, max_distance]
    (cartesian: the move max_distance u / max(1, |u|); polar: heading pi (u0 + 1), distance
    max_distance (u1 + 1) / 2), the distance kept MOVE_SLACK below the step limit
    (agent/policy.py) so that its float32 move is never refused."""
    x, y = float(u[0]), float(u[1])
    if form == "polar":
        heading = math.fmod(math.pi * (x + 1.0), TWO_PI)
        distance = max_distance * (y + 1.0) / 2.0
    else:
        r = math.hypot(x, y)
        heading = math.atan2(y, x) % TWO_PI if r > 0.0 else 0.0
        if heading >= TWO_PI:  # -tiny % 2 pi rounds to 2 pi
            heading = 0.0
        distance = max_distance * min(r, 1.0)
    return heading, min(max(distance, 0.0), max_distance * (1.0 - MOVE_SLACK))


def encode_action(heading, distance, max_distance: float, form: str = ACTION_FORM) -> np.ndarray:
    """(heading, distance) -> critic features (..., 3), numpy: (dx, dy, distance) over
    max_distance (cartesian) or (cos heading, sin heading, distance over max_distance)."""
    heading = np.asarray(heading, dtype=np.float64)
    d = np.asarray(distance, dtype=np.float64) / max_distance
    if form == "polar":
        return np.stack([np.cos(heading), np.sin(heading), d], axis=-1)
    return np.stack([d * np.cos(heading), d * np.sin(heading), d], axis=-1)


def encode_u(u: torch.Tensor, form: str = ACTION_FORM) -> torch.Tensor:
    """The actor's tanh output (..., 2) -> critic features (..., 3), differentiably
    (cartesian: u pulled onto the unit disc, and its length)."""
    if form == "polar":
        heading = math.pi * (u[..., 0] + 1.0)
        return torch.stack([torch.cos(heading), torch.sin(heading), (u[..., 1] + 1.0) / 2.0], -1)
    r = torch.sqrt((u * u).sum(dim=-1, keepdim=True) + _NORM_EPS)
    v = u / torch.clamp(r, min=1.0)
    return torch.cat([v, torch.clamp(r, max=1.0)], dim=-1)


def state_form(st: dict) -> str:
    """The action form a saved learner state was trained in."""
    return str(st.get("action_form", OLD_FORM))


class ActionFormError(ValueError):
    """A learner state of another action form than the learner's."""


def check_action_form(st: dict, form: str) -> None:
    """Refuse a learner state saved with another actor parametrisation than `form`."""
    if state_form(st) != form:
        raise ActionFormError(
            f"MADDPG state with action_form {state_form(st)!r}; this learner flies {form!r} "
            "(agent.maddpg.action_form, agent/maddpg.py): set it to the state's form, or retrain"
        )


def soft_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    with torch.no_grad():
        for t, o in zip(target.parameters(), online.parameters(), strict=True):
            t.mul_(1.0 - tau).add_(o, alpha=tau)


class MADDPG:
    """Agent `agent_id`'s actor, centralised critic, their targets, optimisers and replay."""

    def __init__(self, obs_size: int, n_agents: int, agent_id: int, cfg: MADDPGConfig, seed: int):
        cfg.validate()
        self.cfg = cfg
        self.obs_size = obs_size
        self.n_agents = n_agents
        self.agent_id = agent_id
        torch.set_num_threads(cfg.torch_threads)
        self.device = torch_device(cfg.device, "maddpg.device")
        s_torch, s_replay, s_noise = seed_streams(seed, agent_id, 3)
        self.torch_gen = torch.Generator().manual_seed(s_torch)
        self.critic_in = n_agents * (obs_size + ACTION_FEATURES)
        a_sizes = [obs_size, *cfg.actor_hidden, 2]
        c_sizes = [self.critic_in, *cfg.critic_hidden, 1]
        g = self.torch_gen
        self.actor = mlp(a_sizes, g, nn.Tanh()).to(self.device)
        self.actor_target = mlp(a_sizes, g, nn.Tanh()).to(self.device)
        self.critic = mlp(c_sizes, g).to(self.device)
        self.critic_target = mlp(c_sizes, g).to(self.device)
        self.actor_target.load_state_dict(self.actor.state_dict())
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr)
        u, d = n_agents, obs_size
        self.replay = ReplayBuffer(
            cfg.buffer_size,
            {
                "obs": ((u, d), np.float32),
                "act": ((u, ACTION_FEATURES), np.float32),
                "reward": ((), np.float32),
                "next_obs": ((u, d), np.float32),
                "next_act": ((u, ACTION_FEATURES), np.float32),  # own slot: recomputed
                "terminal": ((), np.float32),
            },
            np.random.default_rng(s_replay),
        )
        self.noise_rng = np.random.default_rng(s_noise)
        self.env_steps = 0
        self.grad_steps = 0
        self.episode = 0
        self.last_losses = (float("nan"), float("nan"))
        self.seat: Seat = SOLO  # in a MaddpgGroup (agent/maddpg_group.py) its steps run there

    @property
    def noise_std(self) -> float:
        c = self.cfg
        return linear_schedule(c.noise_start, c.noise_end, c.episodes, self.episode)

    def act_u(self, obs: np.ndarray, explore: bool) -> np.ndarray:
        """The actor's output in [-1, 1]^2, with exploration noise when `explore`."""
        self.seat.flush()  # in a group: act with the weights of this step's update
        with torch.no_grad():
            x = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
            u = self.actor(x[None])[0].cpu().numpy().astype(np.float64)
        if explore:
            u = np.clip(u + self.noise_rng.normal(0.0, self.noise_std, size=2), -1.0, 1.0)
        return u

    def critic_input(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """(B, U, D) observations and (B, U, 3) actions -> (B, U (D + 3)): every agent's."""
        b = obs.shape[0]
        return torch.cat([obs.reshape(b, -1), act.reshape(b, -1)], dim=1)

    def observe(self, obs, act, reward, next_obs, next_act, terminal: bool) -> bool:
        self.replay.add(
            obs=obs,
            act=act,
            reward=reward,
            next_obs=next_obs,
            next_act=next_act,
            terminal=float(terminal),
        )
        self.env_steps += 1
        if len(self.replay) >= self.cfg.learning_starts and (
            self.env_steps % self.cfg.train_every == 0
        ):
            if self.seat.grouped:
                self.seat.queue()
            else:
                self.update(self.replay.sample(self.cfg.batch_size))
            return True
        return False

    def update(self, batch: dict[str, np.ndarray]) -> tuple[float, float]:
        if self.seat.grouped:
            raise RuntimeError(
                "this learner trains in a MaddpgGroup (agent/maddpg_group.py): its steps run "
                "in the group's flush(); call group.release() to train it on its own"
            )
        dev, i, c = self.device, self.agent_id, self.cfg
        obs = torch.as_tensor(batch["obs"], device=dev)
        act = torch.as_tensor(batch["act"], device=dev)
        r = torch.as_tensor(batch["reward"], device=dev)
        obs2 = torch.as_tensor(batch["next_obs"], device=dev)
        act2 = torch.as_tensor(batch["next_act"], device=dev).clone()
        term = torch.as_tensor(batch["terminal"], device=dev)

        with torch.no_grad():
            act2[:, i] = encode_u(self.actor_target(obs2[:, i]), c.action_form)
            q_next = self.critic_target(self.critic_input(obs2, act2)).squeeze(1)
            y = r + c.gamma * (1.0 - term) * q_next
        q = self.critic(self.critic_input(obs, act)).squeeze(1)
        critic_loss = nn.functional.mse_loss(q, y)
        self.critic_opt.zero_grad()
        critic_loss.backward()
        self.critic_opt.step()

        act_pi = act.clone()
        pre = self.actor[:-1](obs[:, i])  # before the final tanh
        act_pi[:, i] = encode_u(torch.tanh(pre), c.action_form)
        actor_loss = -self.critic(self.critic_input(obs, act_pi)).mean()
        if c.actor_reg:  # keeps the tanh out of saturation (docs/MODEL.md, MADDPG)
            actor_loss = actor_loss + c.actor_reg * (pre * pre).mean()
        self.actor_opt.zero_grad()
        actor_loss.backward()
        self.actor_opt.step()

        soft_update(self.actor_target, self.actor, c.tau)
        soft_update(self.critic_target, self.critic, c.tau)
        self.grad_steps += 1
        self.last_losses = (float(critic_loss.detach()), float(actor_loss.detach()))
        return self.last_losses

    def end_episode(self) -> None:
        self.episode += 1

    def learner_state(self) -> dict:
        # a queued step runs first
        nets = dict(zip(NETS, self.seat.export(*(getattr(self, n) for n in NETS)), strict=True))
        return {
            **nets,
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "env_steps": self.env_steps,
            "grad_steps": self.grad_steps,
            "episode": self.episode,
            "noise_std": self.noise_std,
            "torch_rng": self.torch_gen.get_state(),
            "replay_rng": self.replay.rng.bit_generator.state,
            "noise_rng": self.noise_rng.bit_generator.state,
            "action_form": self.cfg.action_form,
        }

    def flight_state(self) -> dict:
        """What flies and nothing more (a shipped checkpoint): the actor, counters and RNG
        states; no critics, targets or optimiser state. Such a learner cannot go on
        learning (its critic would start from scratch)."""
        keep = ("actor", "env_steps", "grad_steps", "episode", "noise_std", "torch_rng",
                "replay_rng", "noise_rng", "action_form")  # fmt: skip
        st = self.learner_state()
        return {"flight": True, **{k: st[k] for k in keep}}

    def load_learner_state(self, st: dict) -> None:
        check_action_form(st, self.cfg.action_form)
        if st.get("flight"):
            self.actor.load_state_dict(st["actor"])
            self.actor_target.load_state_dict(st["actor"])
        else:
            for name in NETS:
                getattr(self, name).load_state_dict(st[name])
            self.actor_opt.load_state_dict(st["actor_opt"])
            self.critic_opt.load_state_dict(st["critic_opt"])
        self.env_steps = int(st["env_steps"])
        self.grad_steps = int(st["grad_steps"])
        self.episode = int(st["episode"])
        self.torch_gen.set_state(st["torch_rng"])
        self.replay.rng.bit_generator.state = st["replay_rng"]
        self.noise_rng.bit_generator.state = st["noise_rng"]
        self.seat.reload()

    def join(self, seat: Seat) -> None:
        """Take a seat in a group (SOLO: leave it); agent/stacked.py, `Seat`."""
        self.seat = seat
