"""All U agents' networks in one set of tensors: weights (U, in, out), one bmm per layer.

Two uses, both the same math as U separate networks:
(a) greedy inference for R runs x U agents at once (the vectorised evaluator): states
    (R, U, S) -> actions (R, U), one batched matmul per layer instead of R x U tiny ones;
(b) one DDQN gradient step for every agent at once (in-process training): the loss is the sum
    of the U per-agent MSE losses. The agents' parameters are disjoint, so the gradient of the
    sum with respect to agent u's weights is exactly agent u's own gradient, and RMSprop is
    elementwise, so each agent's update is its own. Results equal the per-agent loop up to
    floating-point summation order (bmm vs mm), not bit-for-bit.

Agents are still independent learners: nothing is shared but the tensor that holds them.
The layout follows nn.Linear: stacked weight [u] = linear.weight.T, so converting between a
list of DDQN learners and a stack (and back) is a copy, optimiser state included.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from skycell.agent.ddqn import DDQN


def _linears(net: nn.Module) -> list[nn.Linear]:
    return [m for m in net.modules() if isinstance(m, nn.Linear)]


class StackedMLP(nn.Module):
    """U ReLU MLPs with identical shapes; input (U, B, in) -> (U, B, out)."""

    def __init__(self, sizes: Sequence[int], n: int, out_tanh: bool = False):
        super().__init__()
        self.sizes = list(sizes)
        self.out_tanh = out_tanh
        self.weights = nn.ParameterList(
            nn.Parameter(torch.zeros(n, a, b)) for a, b in zip(sizes[:-1], sizes[1:], strict=True)
        )
        self.biases = nn.ParameterList(nn.Parameter(torch.zeros(n, 1, b)) for b in sizes[1:])

    @classmethod
    def from_modules(cls, nets: Sequence[nn.Module]) -> StackedMLP:
        layers = [_linears(n) for n in nets]
        sizes = [layers[0][0].in_features] + [lin.out_features for lin in layers[0]]
        last = list(nets[0].modules())[-1]
        out = cls(sizes, len(nets), out_tanh=isinstance(last, nn.Tanh))
        out.copy_from(nets)
        return out

    @torch.no_grad()
    def copy_from(self, nets: Sequence[nn.Module]) -> None:
        for u, net in enumerate(nets):
            for w, b, lin in zip(self.weights, self.biases, _linears(net), strict=True):
                w[u].copy_(lin.weight.T)
                b[u, 0].copy_(lin.bias)

    @torch.no_grad()
    def copy_to(self, nets: Sequence[nn.Module]) -> None:
        for u, net in enumerate(nets):
            for w, b, lin in zip(self.weights, self.biases, _linears(net), strict=True):
                lin.weight.copy_(w[u].T)
                lin.bias.copy_(b[u, 0])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = torch.baddbmm(b, x, w)
            if i < last:
                x = torch.relu(x)
        return torch.tanh(x) if self.out_tanh else x


class BatchedGreedy:
    """Greedy actions of U trained Q-networks over R runs in one pass (learning off)."""

    def __init__(self, nets: Sequence[nn.Module], device: str = "cpu"):
        self.net = StackedMLP.from_modules(nets).to(device)
        self.device = torch.device(device)

    @classmethod
    def from_policies(cls, policies: Sequence, device: str = "cpu") -> BatchedGreedy:
        return cls([p.learner.q for p in policies], device)

    @torch.no_grad()
    def q_values(self, states: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(np.asarray(states, np.float32), device=self.device)
        return self.net(x.transpose(0, 1)).transpose(0, 1).cpu().numpy()  # (R, U, A)

    def __call__(self, states: np.ndarray) -> np.ndarray:
        """(R, U, S) float32 -> (R, U) int64 greedy action indices."""
        return self.q_values(states).argmax(axis=-1)


class BatchedActor:
    """MADDPG's deterministic actions of U trained actors over R runs (learning off)."""

    def __init__(self, actors: Sequence[nn.Module], max_distance: float, device: str = "cpu"):
        self.net = StackedMLP.from_modules(actors).to(device)
        self.device = torch.device(device)
        self.max_distance = max_distance

    @classmethod
    def from_policies(cls, policies: Sequence, device: str = "cpu") -> BatchedActor:
        d = policies[0].cfg.maddpg.max_distance
        return cls([p.learner.actor for p in policies], d, device)

    @torch.no_grad()
    def __call__(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(R, U, D) observations -> heading (R, U) in [0, 2 pi), distance (R, U), float64,
        the same mapping as `maddpg.u_to_heading_distance`."""
        x = torch.as_tensor(np.asarray(obs, np.float32), device=self.device)
        u = self.net(x.transpose(0, 1)).transpose(0, 1).cpu().numpy().astype(np.float64)
        heading = np.fmod(np.pi * (u[..., 0] + 1.0), 2.0 * np.pi)
        distance = np.clip(self.max_distance * (u[..., 1] + 1.0) / 2.0, 0.0, self.max_distance)
        return heading, distance


class BatchedDDQN:
    """U DDQN learners trained in lock-step with stacked tensors (same hyperparameters, same
    gradient-step count). Build from the learners, call `update` each step, `write_back` when
    the per-agent objects are needed again (checkpoints, live agents)."""

    def __init__(self, learners: Sequence[DDQN]):
        c = learners[0].cfg
        if any(lr.cfg != c for lr in learners) or len({lr.grad_steps for lr in learners}) != 1:
            raise ValueError("batched DDQN needs learners with one config and one step count")
        self.learners = list(learners)
        self.cfg = c
        self.device = learners[0].device
        self.q = StackedMLP.from_modules([lr.q for lr in learners]).to(self.device)
        self.q_target = StackedMLP.from_modules([lr.q_target for lr in learners]).to(self.device)
        self.optimizer = torch.optim.RMSprop(
            self.q.parameters(), lr=c.lr, alpha=c.rms_alpha, eps=c.rms_eps
        )
        self.grad_steps = learners[0].grad_steps
        self._import_optimizer_state()

    def _param_pairs(self):
        """(stacked parameter, list of the agents' matching parameters, transposed?)"""
        per = [_linears(lr.q) for lr in self.learners]
        for i, (w, b) in enumerate(zip(self.q.weights, self.q.biases, strict=True)):
            yield w, [p[i].weight for p in per], True
            yield b, [p[i].bias for p in per], False

    def _import_optimizer_state(self) -> None:
        opts = [lr.optimizer for lr in self.learners]
        if not all(opt.state for opt in opts):
            return  # fresh optimisers: nothing to carry over
        for stacked, params, transposed in self._param_pairs():
            sts = [opt.state[p] for opt, p in zip(opts, params, strict=True)]
            sq = [s["square_avg"].T if transposed else s["square_avg"][None] for s in sts]
            self.optimizer.state[stacked] = {
                "step": sts[0]["step"].clone(),
                "square_avg": torch.stack(sq).clone(),
            }

    def sample(self) -> dict[str, np.ndarray]:
        """One minibatch per agent from its own replay, stacked (U, B, ...)."""
        b = self.cfg.batch_size
        batches = [lr.replay.sample(b) for lr in self.learners]
        return {k: np.stack([x[k] for x in batches]) for k in batches[0]}

    def update(self, batch: dict[str, np.ndarray]) -> np.ndarray:
        """One gradient step for every agent; batch arrays (U, B, ...). Per-agent losses."""
        dev = self.device
        s = torch.as_tensor(batch["state"], device=dev)
        a = torch.as_tensor(batch["action"], device=dev)
        r = torch.as_tensor(batch["reward"], device=dev)
        s2 = torch.as_tensor(batch["next_state"], device=dev)
        term = torch.as_tensor(batch["terminal"], device=dev)
        with torch.no_grad():
            a_max = self.q(s2).argmax(dim=2, keepdim=True)
            q_next = self.q_target(s2).gather(2, a_max).squeeze(2)
            y = r + self.cfg.gamma * (1.0 - term) * q_next
        q_sa = self.q(s).gather(2, a[..., None]).squeeze(2)
        losses = ((q_sa - y) ** 2).mean(dim=1)  # (U,)
        self.optimizer.zero_grad()
        losses.sum().backward()
        self.optimizer.step()
        self.grad_steps += 1
        if self.grad_steps % self.cfg.target_period == 0:
            with torch.no_grad():
                for t, o in zip(self.q_target.parameters(), self.q.parameters(), strict=True):
                    t.copy_(o)
        return losses.detach().cpu().numpy()

    def write_back(self) -> None:
        """Copy weights, target weights, optimiser state and step count into the learners."""
        self.q.copy_to([lr.q for lr in self.learners])
        self.q_target.copy_to([lr.q_target for lr in self.learners])
        for stacked, params, transposed in self._param_pairs():
            st = self.optimizer.state.get(stacked)
            if not st:
                continue
            for u, (lr, p) in enumerate(zip(self.learners, params, strict=True)):
                sq = st["square_avg"][u]
                lr.optimizer.state[p] = {
                    "step": st["step"].clone(),
                    "square_avg": (sq.T if transposed else sq[0]).clone(),
                }
        for lr in self.learners:
            lr.grad_steps = self.grad_steps
