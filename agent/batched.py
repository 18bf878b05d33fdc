"""All U agents' trained networks evaluated as one (learning off): states (R, U, S) ->
actions (R, U), one batched matmul per layer instead of R x U tiny ones, the same math as U
separate networks (the vectorised evaluator, tools/learn/evaluate.py). The stack and its
forward are agent/stacked.py's, which grouped training uses too.

Agents are still independent: nothing is shared but the tensor that holds them, and building
a stack from the agents' networks is a copy (evaluation never rebinds a learner).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from skycell.agent.policy import MOVE_SLACK
from skycell.agent.stacked import Stack, forward, linears


class StackedMLP:
    """Copies of U ReLU MLPs with identical shapes; input (U, B, in) -> (U, B, out)."""

    def __init__(self, nets: Sequence[nn.Module], device: str | torch.device = "cpu"):
        first = linears(nets[0])
        sizes = [first[0].in_features] + [lin.out_features for lin in first]
        stack = Stack(sizes, len(nets), torch.device(device))
        for u, net in enumerate(nets):
            stack.copy_in(stack.P, u, net)
        self.sizes = sizes
        self.out_tanh = isinstance(list(nets[0].modules())[-1], nn.Tanh)
        # each weight held in memory as (U, in, out), seen in the stack's shape: bmm rounds
        # by the memory order of its right-hand side, and evaluation's numbers have always
        # been those of this order (the training stack multiplies the other, as nn.Linear)
        self.layers = [(w.transpose(1, 2).contiguous().transpose(1, 2), b) for w, b in stack.P]

    @torch.no_grad()
    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return forward(self.layers, x, self.out_tanh)


class BatchedGreedy:
    """Greedy actions of U trained Q-networks over R runs in one pass (learning off)."""

    def __init__(self, nets: Sequence[nn.Module], device: str = "cpu"):
        self.net = StackedMLP(nets, device)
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
        self.net = StackedMLP(actors, device)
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
