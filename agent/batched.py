"""All U agents' networks in one set of tensors: weights (U, in, out), one bmm per layer.

Greedy inference for R runs x U agents at once (the vectorised evaluator): states (R, U, S)
-> actions (R, U), one batched matmul per layer instead of R x U tiny ones; the same math as U
separate networks. (Training all agents' DDQN updates at once is agent/grouped.py.)

Agents are still independent: nothing is shared but the tensor that holds them. Stacked
weight [u] = linear.weight.T, so building a stack from the agents' networks is a copy.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from skycell.agent.policy import MOVE_SLACK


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

    def __init__(
        self,
        actors: Sequence[nn.Module],
        max_distance: float,
        device: str = "cpu",
        form: str = "cartesian",
    ):
        self.net = StackedMLP.from_modules(actors).to(device)
        self.device = torch.device(device)
        self.max_distance = max_distance
        self.form = form

    @classmethod
    def from_policies(cls, policies: Sequence, device: str = "cpu") -> BatchedActor:
        m = policies[0].cfg.maddpg
        forms = {p.cfg.maddpg.action_form for p in policies}
        if len(forms) != 1:
            raise ValueError(f"MADDPG actors of several action forms {sorted(forms)}")
        return cls([p.learner.actor for p in policies], m.max_distance, device, m.action_form)

    @torch.no_grad()
    def __call__(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(R, U, D) observations -> heading (R, U) in [0, 2 pi), distance (R, U), float64,
        the same mapping as `maddpg.u_to_heading_distance`."""
        x = torch.as_tensor(np.asarray(obs, np.float32), device=self.device)
        u = self.net(x.transpose(0, 1)).transpose(0, 1).cpu().numpy().astype(np.float64)
        reach = self.max_distance * (1.0 - MOVE_SLACK)
        if self.form == "polar":
            heading = np.fmod(np.pi * (u[..., 0] + 1.0), 2.0 * np.pi)
            distance = np.clip(self.max_distance * (u[..., 1] + 1.0) / 2.0, 0.0, reach)
            return heading, distance
        r = np.hypot(u[..., 0], u[..., 1])
        heading = np.where(r > 0.0, np.mod(np.arctan2(u[..., 1], u[..., 0]), 2.0 * np.pi), 0.0)
        heading = np.where(heading >= 2.0 * np.pi, 0.0, heading)
        distance = np.clip(self.max_distance * np.minimum(r, 1.0), 0.0, reach)
        return heading, distance
