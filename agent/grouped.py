"""The DDQN learners of one in-process run trained together: one stacked gradient step per
environment step for every agent that is due (docs/MODEL.md, DDQN, "Grouped training").

Why: at minibatch 128 one agent's update is about 15 MFLOP, so eight separate updates spend
most of their time dispatching small ops. With the agents' parameters stacked along an agent
axis, each layer of all U updates is one batched matmul.

Nothing is shared between the agents but storage:
- each learner's `nn.Linear` parameters become views of its slice of the stacked tensors, so
  acting (`DDQN.greedy`, `_FastForward`) reads the stacked weights directly and
  `state_dict()` sees the current values;
- each agent decides by its own rule whether it learns this step (`DDQN.observe`), and draws
  its minibatch from its own replay with its own generator at that moment: the same draws in
  the same order as the per-agent path;
- the loss is the sum of the per-agent MSE losses. The parameters are disjoint, so the
  gradient with respect to agent u's slice is agent u's own gradient;
- RMSprop is written out (sq = alpha sq + (1 - alpha) g^2; p -= lr g / (sqrt(sq) + eps): torch's
  non-centred RMSprop without momentum, op for op) with a per-agent mask. An agent that is not
  due keeps its weights and square_avg bit-identical; torch's RMSprop on a zero gradient would
  still decay square_avg;
- gradient-step counts, optimiser step counts and target copies are per agent.

The backward pass is written out as well (a ReLU MLP's gradients are three lines per layer):
autograd's bookkeeping costs more than the math at these sizes. The results equal the
per-agent loop to float rounding (bmm vs mm summation order), not bit-for-bit. The grouped path
is itself deterministic: an agent's numbers depend only on its own data, whichever other agents
are due in the same step.

Updates are lazy. `due` queues agent u's minibatch; `flush` runs one stacked step for every
queued agent. Everything that reads the weights (a greedy action, a checkpoint, a second `due`
of the same agent) flushes first, so the result never depends on when the caller flushes. The
in-process swarm flushes once per step, after every agent has stored its transition and before
any acts (tools/swarm/local_swarm.py); that is what makes the step one batched update.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from skycell.agent.ddqn import DDQN


def step_dtype() -> torch.dtype:
    """The dtype torch's optimisers keep their `step` counter in."""
    return torch.float64 if torch.get_default_dtype() == torch.float64 else torch.float32


# What the grouped learners share (this module's DdqnGroup, agent/maddpg_group.py's
# MaddpgGroup): one flat buffer per kind of tensor, parameter-major: layer l's weights
# (U, out, in), then its biases (U, out); each stacked tensor is contiguous and agent u's
# slice is that agent's nn.Linear.


def alike(learners: Sequence, names: tuple[str, ...], kind: str) -> list:
    """The learners as a list, refused unless they agree on every attribute in `names` and
    none belongs to a group already."""
    learners = list(learners)
    if not learners:
        raise ValueError(f"a {kind} group needs at least one learner")
    first = learners[0]
    for j, lr in enumerate(learners):
        for name in names:
            if getattr(lr, name) != getattr(first, name):
                raise ValueError(
                    f"a {kind} group needs one {name} for all learners: learner {j} has "
                    f"{getattr(lr, name)!r}, learner 0 {getattr(first, name)!r}"
                )
        if lr._group is not None:
            raise ValueError(f"learner {j} already belongs to a {kind} group")
    return learners


def layer_shapes(sizes: Sequence[int]) -> list[tuple[int, int]]:
    """(out, in) of each layer of an MLP with these sizes."""
    return [(o, i) for i, o in zip(sizes[:-1], sizes[1:], strict=True)]


def stacked_views(
    flat: torch.Tensor, shapes: list[tuple[int, int]], U: int
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Per layer, the (U, out, in) weights and (U, out) biases of a flat buffer."""
    out, off = [], 0
    for o, i in shapes:
        w = flat[off : off + U * o * i].view(U, o, i)
        off += U * o * i
        b = flat[off : off + U * o].view(U, o)
        off += U * o
        out.append((w, b))
    return out


def agent_index(shapes: list[tuple[int, int]], U: int, device: torch.device) -> torch.Tensor:
    """The agent each element of a flat buffer belongs to (for per-agent masks)."""
    return torch.cat(
        [torch.arange(U, device=device).repeat_interleave(n) for o, i in shapes for n in (o * i, o)]
    )


def bind_linears(net: nn.Module, stack: list[tuple[torch.Tensor, torch.Tensor]], u: int) -> None:
    """Copy `net`'s Linear weights into slot u of `stack` and make them views of it, so the
    module acts on, and `state_dict()` reads, the stacked values."""
    with torch.no_grad():
        lins = [m for m in net.modules() if isinstance(m, nn.Linear)]
        for lin, (w, b) in zip(lins, stack, strict=True):
            w[u].copy_(lin.weight)
            b[u].copy_(lin.bias)
            lin.weight = nn.Parameter(w[u], requires_grad=lin.weight.requires_grad)
            lin.bias = nn.Parameter(b[u], requires_grad=lin.bias.requires_grad)


class DdqnGroup:
    """U DDQN learners (one config, one state size) whose gradient steps run stacked."""

    def __init__(self, learners: Sequence[DDQN]):
        learners = alike(learners, ("cfg", "state_size", "n_actions"), "DDQN")
        first = learners[0]
        self.learners = learners
        self.cfg = c = first.cfg
        self.device = first.device
        self.U = U = len(learners)
        self.B = B = c.batch_size
        self._shapes = layer_shapes([first.state_size, *c.hidden, first.n_actions])
        numel = sum(o * i + o for o, i in self._shapes)
        dev, f32 = self.device, torch.float32
        # one flat buffer per kind (above: stacked_views)
        self._param = torch.zeros(U * numel, dtype=f32, device=dev)
        self._target = torch.zeros_like(self._param)
        self._grad = torch.zeros_like(self._param)
        self._sq = torch.zeros_like(self._param)
        self._den = torch.empty_like(self._param)
        self.P, self.T = self._view(self._param), self._view(self._target)
        self.G, self.SQ = self._view(self._grad), self._view(self._sq)
        self._agent_of = agent_index(self._shapes, U, dev)
        self._masks: dict[bytes, tuple[torch.Tensor, torch.Tensor]] = {}
        # sqrt(sq) + eps with sq raised to at least f = (eps 2^-26)^2 first: sqrt(f) is below a
        # quarter of eps's float32 spacing, so eps + sqrt(anything <= f) rounds to eps and the
        # result is bit-identical; but torch's CPU sqrt of 0 and of values below ~1e-36 (half
        # the square averages, for dead ReLUs) is ~20x slower than of normal numbers
        floor = (c.rms_eps * 2.0**-26) ** 2
        self._sqrt_floor = floor if floor >= 1e-35 else 0.0
        self.opt_steps = np.zeros(U, dtype=np.int64)  # each agent's RMSprop step count
        self.queued = np.zeros(U, dtype=bool)
        self.pending = False  # queued.any(), kept as a bool: greedy() asks it every action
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
        self._dout = torch.zeros((U, B, first.n_actions), dtype=f32, device=dev)
        for u, lr in enumerate(learners):
            self._bind(u, lr)

    @classmethod
    def of(cls, policies: Sequence) -> DdqnGroup | None:
        """The group of `policies`' learners when every one is a DDQN learner; else None
        (MADDPG has its own, agent/maddpg_group.py; the other methods do not learn)."""
        learners = [getattr(p, "learner", None) for p in policies]
        if not learners or not all(isinstance(lr, DDQN) for lr in learners):
            return None
        return cls(learners)

    # ------------------------------------------------------------ layout
    def _view(self, flat: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        return stacked_views(flat, self._shapes, self.U)

    @torch.no_grad()
    def _bind(self, u: int, lr: DDQN) -> None:
        """Move learner u's weights, target weights and optimiser state into slot u, and make
        its parameters views of the slot."""
        for net, stack in ((lr.q, self.P), (lr.q_target, self.T)):
            bind_linears(net, stack, u)
        old = lr.optimizer
        lr.optimizer = torch.optim.RMSprop(
            lr.q.parameters(), lr=self.cfg.lr, alpha=self.cfg.rms_alpha, eps=self.cfg.rms_eps
        )
        self._import_optimizer(u, [old.state.get(p) for g in old.param_groups for p in g["params"]])
        lr._fast = None  # the greedy fast path held the old parameters
        lr._group, lr._slot = self, u

    @torch.no_grad()
    def _import_optimizer(self, u: int, states: list[dict | None]) -> None:
        if not any(states):
            self.opt_steps[u] = 0
            for w, b in self.SQ:
                w[u].zero_()
                b[u].zero_()
            return
        sqs = [t for w, b in self.SQ for t in (w[u], b[u])]
        for dst, st in zip(sqs, states, strict=True):
            dst.copy_(st["square_avg"])
        self.opt_steps[u] = int(states[0]["step"])

    # ------------------------------------------------------------ learning
    def due(self, u: int) -> None:
        """Agent u learns this step: draw its minibatch now (its replay generator, the
        per-agent path's draw) and queue its gradient step."""
        if self.queued[u]:
            self.flush()  # its previous step first: updates of one agent stay in order
        lr, B = self.learners[u], self.B
        data = lr.replay.data
        idx = lr.replay.sample_indices(B)
        x = self._x_host[u]
        data["state"].take(idx, 0, out=x[:B])
        data["next_state"].take(idx, 0, out=x[B:])
        data["action"].take(idx, out=self._a_host[u, :, 0])
        data["reward"].take(idx, out=self._r_host[u])
        data["terminal"].take(idx, out=self._t_host[u])
        self.queued[u] = True
        self.pending = True

    def _mask(self, due: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """(elements not due, per-element alpha: alpha where due, 1 where not), by pattern."""
        key = due.tobytes()
        m = self._masks.get(key)
        if m is None:
            if len(self._masks) >= 64:
                self._masks.clear()
            due_t = torch.as_tensor(due, device=self.device)[self._agent_of]
            alpha = torch.where(due_t, self.cfg.rms_alpha, 1.0).to(torch.float32)
            m = self._masks[key] = (~due_t, alpha)
        return m

    @torch.no_grad()
    def flush(self) -> np.ndarray | None:
        """One stacked gradient step for every queued agent; the others' weights, square_avg
        and counters stay exactly as they are. Returns the per-agent losses (nan where not
        due), or None when nobody was queued."""
        if not self.pending:
            return None
        due = self.queued.copy()
        self.queued[:] = False
        self.pending = False
        c, B, L = self.cfg, self.B, len(self._shapes)
        if self.device.type != "cpu":
            for dst, src in zip((self._x, self._a, self._r, self._t),
                                (self._x_host, self._a_host, self._r_host, self._t_host),
                                strict=True):  # fmt: skip
                dst.copy_(torch.from_numpy(src))
        x, a = self._x, self._a
        # forward: online net on (s, s'), target net on s'
        acts = [x]
        h = x
        for l_, (w, b) in enumerate(self.P):
            h = torch.baddbmm(b.unsqueeze(1), h, w.transpose(1, 2))
            if l_ < L - 1:
                h.relu_()
            acts.append(h)
        ht = x[:, B:]
        for l_, (w, b) in enumerate(self.T):
            ht = torch.baddbmm(b.unsqueeze(1), ht, w.transpose(1, 2))
            if l_ < L - 1:
                ht.relu_()
        out = acts[-1]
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
        # RMSprop, masked per agent
        g, sq = self._grad, self._sq
        if due.all():
            sq.mul_(c.rms_alpha)
        else:
            idle, alpha = self._mask(due)
            g.masked_fill_(idle, 0.0)
            sq.mul_(alpha)
        sq.addcmul_(g, g, value=1 - c.rms_alpha)
        den = self._den
        if self._sqrt_floor > 0.0:  # see __init__: the same bits, without sqrt(0)'s slow path
            torch.clamp(sq, min=self._sqrt_floor, out=den)
            torch.sqrt(den, out=den)
        else:
            torch.sqrt(sq, out=den)
        den.add_(c.rms_eps)
        self._param.addcdiv_(g, self._den, value=-c.lr)
        losses_np = losses.cpu().numpy().astype(np.float64)
        losses_np[~due] = np.nan
        for u in np.flatnonzero(due):
            lr = self.learners[u]
            self.opt_steps[u] += 1
            lr.grad_steps += 1
            lr.last_loss = float(losses_np[u])
            if lr.grad_steps % c.target_period == 0:
                for (tw, tb), (w, b) in zip(self.T, self.P, strict=True):
                    tw[u].copy_(w[u])
                    tb[u].copy_(b[u])
        return losses_np

    # ------------------------------------------------------------ per-agent state
    @torch.no_grad()
    def export(self, u: int) -> None:
        """Write slot u's optimiser state into learner u's own torch RMSprop, so its
        `learner_state()` (a checkpoint) is exactly what the per-agent path saves."""
        self.flush()
        lr = self.learners[u]
        params = [p for g in lr.optimizer.param_groups for p in g["params"]]
        lr.optimizer.state.clear()
        if self.opt_steps[u] == 0:
            return  # a fresh optimiser has no state yet
        sqs = [t for w, b in self.SQ for t in (w[u], b[u])]
        for p, sq in zip(params, sqs, strict=True):
            lr.optimizer.state[p] = {
                "step": torch.tensor(float(self.opt_steps[u]), dtype=step_dtype()),
                "square_avg": sq.clone(),
            }

    def reload(self, u: int) -> None:
        """Learner u loaded a state (its weights went into the slot's views in place): take
        its optimiser state over, and drop a minibatch queued before the load."""
        lr = self.learners[u]
        self.queued[u] = False
        self.pending = bool(self.queued.any())
        opt = lr.optimizer
        self._import_optimizer(u, [opt.state.get(p) for g in opt.param_groups for p in g["params"]])

    def release(self) -> None:
        """Hand every learner its own optimiser state back and leave the group: from here on
        each trains per agent again (its parameters stay views of this storage)."""
        self.flush()
        for u, lr in enumerate(self.learners):
            self.export(u)
            lr._group, lr._slot = None, -1
