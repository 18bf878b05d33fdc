"""The DDQN learners of one in-process run trained together: one stacked gradient step per
environment step for every agent that is due (docs/MODEL.md, DDQN, "Grouped training").

Why: at minibatch 128 one agent's update is about 15 MFLOP, so eight separate updates spend
most of their time dispatching small ops. The agents' networks live in one stack
(agent/stacked.py), so each layer of all U updates is one batched matmul.

Every step means what the per-agent `DDQN.update` means:
- each learner's `nn.Linear` parameters are views of its slice of the stack, so acting
  (`DDQN.greedy`, its fast path) reads the stacked weights directly and `state_dict()` sees
  the current values;
- each agent decides by its own rule whether it learns this step (`DDQN.observe`), and draws
  its minibatch from its own replay with its own generator at that moment: the same draws in
  the same order as the per-agent path;
- the loss is the sum of the per-agent MSE losses. The parameters are disjoint, so the
  gradient with respect to agent u's slice is agent u's own gradient;
- RMSprop is the stack's masked one (agent/stacked.py): an agent that is not due keeps its
  weights and square_avg bit-identical;
- gradient-step counts, optimiser step counts and target copies are per agent.

The backward pass is written out (a ReLU MLP's gradients are three lines per layer):
autograd's bookkeeping costs more than the math at these sizes. The results equal the
per-agent loop to float rounding (bmm vs mm summation order), not bit-for-bit. The grouped path
is itself deterministic: an agent's numbers depend only on its own data, whichever other agents
are due in the same step.

Updates are lazy (agent/stacked.py, `Group`). The in-process swarm flushes once per step,
after every agent has stored its transition and before any acts (tools/swarm/local_swarm.py);
that is what makes the step one batched update.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from skycell.agent.ddqn import DDQN
from skycell.agent.stacked import (
    Group,
    LearningStack,
    RMSprop,
    Seat,
    forward,
    optimiser_states,
    state_steps,
)


class DdqnGroup(Group):
    """U DDQN learners (one config, one state size) whose gradient steps run stacked."""

    KIND = "DDQN"
    LEARNER = DDQN
    SAME = ("cfg", "state_size", "n_actions")

    def __init__(self, learners: Sequence[DDQN]):
        super().__init__(learners)
        first, c, U, B, dev = self.learners[0], self.cfg, self.U, self.B, self.device
        self.net = LearningStack([first.state_size, *c.hidden, first.n_actions], U, dev)
        self.rms = RMSprop(self.net, c.lr, c.rms_alpha, c.rms_eps)
        self.P, self.T, self.G, self.SQ = self.net.P, self.net.T, self.net.G, self.rms.SQ
        # the minibatches, gathered straight from the replays: x holds (s, s') per agent so
        # the online net sees both in one pass
        S = first.state_size
        self._x_host = np.zeros((U, 2 * B, S), dtype=np.float32)
        self._a_host = np.zeros((U, B, 1), dtype=np.int64)
        self._r_host = np.zeros((U, B), dtype=np.float32)
        self._t_host = np.zeros((U, B), dtype=np.float32)
        hosts = (self._x_host, self._a_host, self._r_host, self._t_host)
        # on the CPU the tensors are the host arrays; elsewhere flush copies them over
        self._x, self._a, self._r, self._t = (torch.from_numpy(h).to(dev) for h in hosts)
        self._dout = torch.zeros((U, B, first.n_actions), dtype=torch.float32, device=dev)
        for u, lr in enumerate(self.learners):
            self._bind(u, lr)

    @torch.no_grad()
    def _bind(self, u: int, lr: DDQN) -> None:
        """Move learner u's weights, target weights and optimiser state into slot u, make its
        parameters views of the slot, and seat it."""
        self.net.bind_pair(u, lr.q, lr.q_target)
        old = lr.optimizer
        lr.optimizer = torch.optim.RMSprop(
            lr.q.parameters(), lr=self.cfg.lr, alpha=self.cfg.rms_alpha, eps=self.cfg.rms_eps
        )
        self._import(u, optimiser_states(old))
        lr.join(Seat(self, u))

    def nets(self, lr: DDQN) -> tuple[nn.Module, ...]:
        return lr.q, lr.q_target

    def _import(self, u: int, states: list[dict | None]) -> None:
        self.opt_steps[u] = state_steps(states, f"learner {u}: its optimiser's parameters")
        self.rms.load(u, states)

    def take_in(self, u: int) -> None:
        self._import(u, optimiser_states(self.learners[u].optimizer))

    # ------------------------------------------------------------ learning
    def draw(self, u: int) -> None:
        lr, B = self.learners[u], self.B
        data = lr.replay.data
        idx = lr.replay.sample_indices(B)
        x = self._x_host[u]
        data["state"].take(idx, 0, out=x[:B])
        data["next_state"].take(idx, 0, out=x[B:])
        data["action"].take(idx, out=self._a_host[u, :, 0])
        data["reward"].take(idx, out=self._r_host[u])
        data["terminal"].take(idx, out=self._t_host[u])

    @torch.no_grad()
    def flush(self) -> np.ndarray | None:
        """One stacked gradient step for every queued agent; the others' weights, square_avg
        and counters stay exactly as they are. Returns the per-agent losses (nan where not
        due), or None when nobody was queued."""
        due = self.take_queue()
        if due is None:
            return None
        c, B, L = self.cfg, self.B, len(self.P)
        if self.device.type != "cpu":
            for dst, src in zip((self._x, self._a, self._r, self._t),
                                (self._x_host, self._a_host, self._r_host, self._t_host),
                                strict=True):  # fmt: skip
                dst.copy_(torch.from_numpy(src))
        x, a = self._x, self._a
        # forward: online net on (s, s'), target net on s'
        acts = [x]
        out = forward(self.P, x, acts=acts)
        ht = forward(self.T, x[:, B:])
        a_max = out[:, B:].argmax(dim=2, keepdim=True)
        q_next = ht.gather(2, a_max).squeeze(2)
        y = self._r + c.gamma * (1.0 - self._t) * q_next
        diff = out[:, :B].gather(2, a).squeeze(2) - y
        losses = (diff * diff).mean(dim=1)
        # backward of sum_u mean_b diff^2 (disjoint parameters: agent u's gradient)
        dz = self._dout
        dz.zero_()
        dz.scatter_(2, a, (diff * (2.0 / B)).unsqueeze(2))
        for l_ in reversed(range(L)):
            h_in = acts[l_][:, :B]
            gw, gb = self.G[l_]
            torch.bmm(dz.transpose(1, 2), h_in, out=gw)
            torch.sum(dz, dim=1, out=gb)
            if l_ > 0:
                dz = torch.ops.aten.threshold_backward(torch.bmm(dz, self.P[l_][0]), h_in, 0.0)
        self.rms.step(due)
        losses_np = losses.cpu().numpy().astype(np.float64)
        losses_np[~due] = np.nan
        for u in np.flatnonzero(due):
            lr = self.learners[u]
            self.opt_steps[u] += 1
            lr.grad_steps += 1
            lr.last_loss = float(losses_np[u])
            if lr.grad_steps % c.target_period == 0:
                self.net.copy_target(u)
        return losses_np

    # ------------------------------------------------------------ per-agent state
    def export(self, u: int) -> None:
        """Write slot u's optimiser state into learner u's own torch RMSprop, so its
        `learner_state()` (a checkpoint) is exactly what the per-agent path saves."""
        self.flush()
        self.rms.save(u, self.learners[u].optimizer, int(self.opt_steps[u]))
