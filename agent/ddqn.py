"""Double DQN for one UAV (paper Sec. IV-C, Alg. 1, Table 3; docs/MODEL.md, DDQN), top to bottom.

The learner is observation-agnostic: it takes state vectors and scalar rewards; building them
from messages is `state.py` and `reward.py`, wiring them per method is `methods.py`.

Decisions the paper leaves open, settled here:
- A transition is stored with `terminal` True only when the UAV died (no bootstrap). The end
  of an episode by step count is a truncation: stored with terminal False, so the target
  bootstraps from s' like any other step.
- Learning waits until the buffer holds `learning_starts` (>= one minibatch) transitions; then
  one gradient step every `train_every` stored transitions.
- The target network is copied from the online one after exactly every `target_period`
  gradient steps (the paper's "every 100th time-step"; counting gradient steps rather than
  environment steps keeps the copy aligned with learning even before learning starts).
- Epsilon is linear in the episode index: eps_start in episode 0, eps_end in episode
  `episodes - 1` and after, constant within an episode.
- Network weights use PyTorch's default Linear init, drawn from a torch.Generator seeded from
  the agent's seed, so two agents with the same seed start bit-identical; replay sampling and
  epsilon draws use numpy Generators derived from the same seed. torch runs on fixed threads
  (`torch_threads`): a different thread count may change reduction order, hence the bits.
- In-process training (`skycell train`) runs the gradient steps of all agents of a run stacked
  in one `DdqnGroup` (agent/grouped.py); a learner in a group holds a seat there
  (agent/stacked.py, `Seat`), queues its step through it and reads the stacked weights
  through views. `update` below is the per-agent path (agent processes, `skycell up --learn`,
  `train --per-agent-updates`); both compute the same step.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from skycell.agent.config import DDQNConfig
from skycell.agent.replay_buffer import ReplayBuffer
from skycell.agent.stacked import SOLO, Seat
from skycell.protocol.config import ConfigError


def seed_streams(seed: int, agent_id: int, n: int) -> list[int]:
    """`n` independent 63-bit seeds for one agent. The runtime may hand every agent the run's
    seed, so the agent id is mixed in: agents of one run never share a stream."""
    ss = np.random.SeedSequence([int(seed) & 0xFFFFFFFFFFFFFFFF, int(agent_id)])
    return [int(s) for s in ss.generate_state(n, dtype=np.uint64) >> np.uint64(1)]


def torch_device(name: str, field: str) -> torch.device:
    """The learners' torch device; a CUDA one only where this torch has a GPU to run it on
    (else a ConfigError naming the field, not torch's assertion deep in `.to()`)."""
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(
            field, name, f"no CUDA device here (torch {torch.__version__}); allowed: 'cpu'"
        )
    return dev


def init_linear_(layer: nn.Linear, gen: torch.Generator) -> None:
    """PyTorch's default Linear init (kaiming_uniform with a = sqrt(5), i.e. U(+-1/sqrt(fan_in))
    for weights and bias), drawn from `gen` instead of the global RNG."""
    bound = 1.0 / math.sqrt(layer.in_features)
    with torch.no_grad():
        nn.init.uniform_(layer.weight, -bound, bound, generator=gen)
        nn.init.uniform_(layer.bias, -bound, bound, generator=gen)


def mlp(sizes: list[int], gen: torch.Generator, out_act: nn.Module | None = None) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        lin = nn.Linear(sizes[i], sizes[i + 1])
        init_linear_(lin, gen)
        layers.append(lin)
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    if out_act is not None:
        layers.append(out_act)
    return nn.Sequential(*layers)


class QNetwork(nn.Module):
    def __init__(self, state_size: int, n_actions: int, hidden: tuple[int, ...], gen):
        super().__init__()
        self.net = mlp([state_size, *hidden, n_actions], gen)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def linear_schedule(start: float, end: float, episodes: int, episode: int) -> float:
    if episodes <= 1:
        return end
    frac = min(1.0, max(0, episode) / (episodes - 1))
    return start + frac * (end - start)


def double_dqn_target(
    q_online: nn.Module,
    q_target: nn.Module,
    reward: torch.Tensor,
    next_state: torch.Tensor,
    terminal: torch.Tensor,
    gamma: float,
) -> torch.Tensor:
    """y = r + gamma (1 - terminal) Q_target(s', argmax_a Q_online(s', a))."""
    with torch.no_grad():
        a_max = q_online(next_state).argmax(dim=1, keepdim=True)
        q_next = q_target(next_state).gather(1, a_max).squeeze(1)
        return reward + gamma * (1.0 - terminal) * q_next


FLIGHT_DROPS = ("q_target", "optimizer")  # what flight_state() leaves out


class DDQN:
    """One agent's Double-DQN learner: networks, optimiser, replay and schedules."""

    def __init__(
        self, state_size: int, n_actions: int, cfg: DDQNConfig, seed: int, agent_id: int = 0
    ):
        cfg.validate()
        self.cfg = cfg
        self.state_size = state_size
        self.n_actions = n_actions
        torch.set_num_threads(cfg.torch_threads)
        self.device = torch_device(cfg.device, "ddqn.device")
        s_torch, s_replay, s_explore = seed_streams(seed, agent_id, 3)
        self.torch_gen = torch.Generator().manual_seed(s_torch)
        self.q = QNetwork(state_size, n_actions, cfg.hidden, self.torch_gen).to(self.device)
        self.q_target = QNetwork(state_size, n_actions, cfg.hidden, self.torch_gen).to(self.device)
        self.q_target.load_state_dict(self.q.state_dict())
        self.optimizer = torch.optim.RMSprop(
            self.q.parameters(), lr=cfg.lr, alpha=cfg.rms_alpha, eps=cfg.rms_eps
        )
        self.replay = ReplayBuffer(
            cfg.buffer_size,
            {
                "state": ((state_size,), np.float32),
                "action": ((), np.int64),
                "reward": ((), np.float32),
                "next_state": ((state_size,), np.float32),
                "terminal": ((), np.float32),
            },
            np.random.default_rng(s_replay),
        )
        self.explore_rng = np.random.default_rng(s_explore)
        self.env_steps = 0  # transitions stored
        self.grad_steps = 0
        self.episode = 0  # completed training episodes: drives epsilon
        self.last_loss = float("nan")
        self.seat: Seat = SOLO  # in a DdqnGroup (agent/grouped.py) its steps run there
        self._fast: tuple[nn.Module, _FastForward | None] | None = None

    # ------------------------------------------------------------ acting
    @property
    def epsilon(self) -> float:
        c = self.cfg
        return linear_schedule(c.eps_start, c.eps_end, c.episodes, self.episode)

    def greedy(self, state: np.ndarray) -> int:
        self.seat.flush()  # act with the weights of this step's update, as the paper does
        fast = self._fast
        if fast is None or fast[0] is not self.q:
            fast = self._fast = _FastForward.build(self.q, self.state_size, self.device)
        if (
            fast[1] is not None
            and type(state) is np.ndarray
            and state.dtype == np.float32
            and state.shape == fast[1].shape
        ):
            return fast[1](state)
        with torch.no_grad():
            x = torch.as_tensor(state, dtype=torch.float32, device=self.device)
            return int(self.q(x[None]).argmax(dim=1).item())

    def act(self, state: np.ndarray, explore: bool) -> int:
        """Epsilon-greedy when `explore`, greedy from the online net otherwise. The uniform
        draw is made every exploring step, so the random stream does not depend on Q."""
        if explore and self.explore_rng.random() < self.epsilon:
            return int(self.explore_rng.integers(self.n_actions))
        return self.greedy(state)

    # ------------------------------------------------------------ learning
    def observe(self, state, action: int, reward: float, next_state, terminal: bool) -> bool:
        """Store one transition, then take a gradient step when due. True if it learned
        (in a group: queued its step, which runs before this learner's next greedy action)."""
        self.replay.add(
            state=state,
            action=action,
            reward=reward,
            next_state=next_state,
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

    def update(self, batch: dict[str, np.ndarray]) -> float:
        """One gradient step on a minibatch (numpy arrays, as `ReplayBuffer.sample` gives)."""
        if self.seat.grouped:
            raise RuntimeError(
                "this learner trains in a DdqnGroup (agent/grouped.py): its steps run in "
                "the group's flush(); call group.release() to train it on its own"
            )
        dev = self.device
        s = torch.as_tensor(batch["state"], device=dev)
        a = torch.as_tensor(batch["action"], device=dev)
        r = torch.as_tensor(batch["reward"], device=dev)
        s2 = torch.as_tensor(batch["next_state"], device=dev)
        term = torch.as_tensor(batch["terminal"], device=dev)
        y = double_dqn_target(self.q, self.q_target, r, s2, term, self.cfg.gamma)
        q_sa = self.q(s).gather(1, a[:, None]).squeeze(1)
        loss = nn.functional.mse_loss(q_sa, y)
        self.optimizer.zero_grad()
        loss.backward()
        self.optimizer.step()
        self.grad_steps += 1
        if self.grad_steps % self.cfg.target_period == 0:
            self.q_target.load_state_dict(self.q.state_dict())  # the target sync
        self.last_loss = float(loss.detach())
        return self.last_loss

    def end_episode(self) -> None:
        self.episode += 1

    # ------------------------------------------------------------ checkpoints
    def learner_state(self) -> dict:
        """Everything but the replay: weights, optimiser, counters and RNG states."""
        q, q_target = self.seat.export(self.q, self.q_target)  # a queued step runs first
        return {
            "q": q,
            "q_target": q_target,
            "optimizer": self.optimizer.state_dict(),
            "env_steps": self.env_steps,
            "grad_steps": self.grad_steps,
            "episode": self.episode,
            "epsilon": self.epsilon,
            "torch_rng": self.torch_gen.get_state(),
            "replay_rng": self.replay.rng.bit_generator.state,
            "explore_rng": self.explore_rng.bit_generator.state,
        }

    def flight_state(self) -> dict:
        """What flies and nothing more (a shipped checkpoint, agent/shipped.py): the online
        Q-network, counters and RNG states; no target network and no optimiser state, a
        third of the full state. Such a learner flies but cannot go on learning."""
        st = self.learner_state()
        return {"flight": True, **{k: v for k, v in st.items() if k not in FLIGHT_DROPS}}

    def load_learner_state(self, st: dict) -> None:
        self._fast = None
        self.q.load_state_dict(st["q"])
        if st.get("flight"):  # the target is the online net; the optimiser stays fresh
            self.q_target.load_state_dict(st["q"])
        else:
            self.q_target.load_state_dict(st["q_target"])
            self.optimizer.load_state_dict(st["optimizer"])
        self.env_steps = int(st["env_steps"])
        self.grad_steps = int(st["grad_steps"])
        self.episode = int(st["episode"])
        self.torch_gen.set_state(st["torch_rng"])
        self.replay.rng.bit_generator.state = st["replay_rng"]
        self.explore_rng.bit_generator.state = st["explore_rng"]
        self.seat.reload()

    # ------------------------------------------------------------ the group's seam
    def join(self, seat: Seat) -> None:
        """Take a seat in a group (SOLO: leave it). Joining made the parameters views of the
        group's storage, so the greedy fast path, which holds the old ones, is rebuilt."""
        self.seat = seat
        self._fast = None


class _FastForward:
    """Greedy inference of one state through an MLP of Linear and ReLU layers on the CPU,
    without `nn.Module` dispatch: the same kernels as ``q(x[None])`` (a 2-D Linear with bias
    is ``addmm(bias, x, weight.t())``), so the same bits and the same argmax, into buffers
    allocated once. The weights are detached views sharing the parameters' storage, so
    in-place updates (optimiser steps, ``load_state_dict``) are seen without rebuilding."""

    __slots__ = ("shape", "_x", "_xn", "_layers")

    def __init__(self, linears: list[nn.Linear], state_size: int):
        self.shape = (state_size,)
        self._x = torch.zeros((1, state_size), dtype=torch.float32)
        self._xn = self._x.numpy()
        layers = []
        for i, lin in enumerate(linears):
            out = torch.empty((1, lin.out_features), dtype=torch.float32)
            layers.append((lin.bias.detach(), lin.weight.detach().t(), out, i < len(linears) - 1))
        self._layers = tuple(layers)

    @classmethod
    def build(cls, q: nn.Module, state_size: int, device: torch.device):
        """(q, the fast path or None where `q` is not such an MLP on the CPU)."""
        net = getattr(q, "net", None)
        if type(q) is not QNetwork or not isinstance(net, nn.Sequential) or device.type != "cpu":
            return (q, None)
        mods = list(net)
        linears = mods[0::2]
        ok = (
            len(mods) % 2 == 1
            and all(type(m) is nn.Linear and m.bias is not None for m in linears)
            and all(type(m) is nn.ReLU for m in mods[1::2])
            and linears[0].in_features == state_size
            and all(
                p.dtype == torch.float32 and p.device.type == "cpu"
                for m in linears
                for p in (m.weight, m.bias)
            )
        )
        return (q, cls(linears, state_size) if ok else None)

    def __call__(self, state: np.ndarray) -> int:
        self._xn[0] = state
        x = self._x
        addmm, relu_ = torch.addmm, torch.relu_
        for bias, wt, out, relu in self._layers:
            addmm(bias, x, wt, out=out)
            if relu:
                relu_(out)
            x = out
        return int(x.argmax())
