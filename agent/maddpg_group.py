"""The MADDPG learners of one in-process run trained together: one stacked update per
environment step for every agent that is due (docs/MODEL.md, MADDPG, "Grouped training").

Why: at 8 UAVs one agent's update is three passes of a 336-128-64-1 critic and two of a
39-128-64-2 actor at minibatch 128, a few dozen small ops each; eight of them one after
the other spend much of their time dispatching. With the agents' parameters stacked along
an agent axis, each layer of all U updates is one batched matmul (as agent/grouped.py does
for DDQN).

Nothing is shared between the agents but storage, and every step means what the per-agent
`MADDPG.update` means, in the same order:
- each learner's actor, critic and their targets become views of its slice of stacked
  tensors, so acting (`MADDPG.act_u`) and `state_dict()` read the current values;
- each agent decides by its own rule whether it learns, and draws its minibatch from its own
  replay with its own generator at that moment (the per-agent path's draw);
- the critic step: the target from each agent's target actor on its own next observation and
  its target critic; the loss is the sum of the per-agent MSE losses (disjoint parameters,
  so agent u's gradient is its own); Adam written out, each agent with its own step count;
- the actor step, on the critic *after* its step, as in `MADDPG.update`: the gradient of
  -Q with respect to the actor only (the critic's weights are constants here; the per-agent
  path computes their gradients too and throws them away);
- the soft target updates, per agent;
- an agent that is not due keeps its weights, targets and Adam state bit-identical.

Autograd does the backward passes (on the stacked leaves, so its bookkeeping is per layer,
not per agent). Results equal the per-agent loop to float rounding (bmm vs mm summation
order), not bit-for-bit; the grouped path is itself deterministic.

Updates are lazy, as in agent/grouped.py: `due` queues agent u's minibatch, `flush` runs one
stacked step for every queued agent, and everything that reads the weights (an action, a
checkpoint, a second `due` of the same agent) flushes first.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

from skycell.agent.grouped import (
    agent_index,
    alike,
    bind_linears,
    layer_shapes,
    stacked_views,
    step_dtype,
)
from skycell.agent.maddpg import ACTION_FEATURES, MADDPG, encode_u

BETAS = (0.9, 0.999)  # torch.optim.Adam's defaults, which MADDPG's optimisers use
ADAM_EPS = 1e-8


class _Stack:
    """One kind of network (actor or critic) of U agents: online and target weights, their
    gradient and Adam's two moments, each one flat buffer, layer-major, with per-layer
    (U, out, in) and (U, out) views; agent u's slice is that agent's `nn.Linear`."""

    def __init__(self, sizes: list[int], U: int, device: torch.device):
        self.shapes = layer_shapes(sizes)
        numel = sum(o * i + o for o, i in self.shapes)
        self.U = U
        z = torch.zeros(U * numel, dtype=torch.float32, device=device)
        self.param, self.target, self.grad = z, z.clone(), z.clone()
        self.m, self.v = z.clone(), z.clone()
        self.P, self.T = self.views(self.param), self.views(self.target)
        self.G, self.M, self.V = self.views(self.grad), self.views(self.m), self.views(self.v)
        self.agent_of = agent_index(self.shapes, U, device)

    def views(self, flat: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        return stacked_views(flat, self.shapes, self.U)

    def buffers(self) -> tuple[torch.Tensor, ...]:
        return self.param, self.target, self.m, self.v

    def slices(self, stack: list[tuple[torch.Tensor, torch.Tensor]], u: int) -> list[torch.Tensor]:
        return [t[u] for w, b in stack for t in (w, b)]


def _forward(layers, x: torch.Tensor, tanh_out: bool) -> torch.Tensor:
    """A stacked ReLU MLP: x (U, B, in) -> (U, B, out); `layers` are (U, o, i), (U, o) pairs."""
    last = len(layers) - 1
    for l_, (w, b) in enumerate(layers):
        x = torch.baddbmm(b.unsqueeze(1), x, w.transpose(1, 2))
        if l_ < last:
            x = torch.relu(x)
    return torch.tanh(x) if tanh_out else x


def _leaves(layers) -> list[torch.Tensor]:
    """The stacked weights as autograd leaves sharing their storage."""
    return [t.detach().requires_grad_() for w, b in layers for t in (w, b)]


def _pairs(flat: list[torch.Tensor]) -> list[tuple[torch.Tensor, torch.Tensor]]:
    return list(zip(flat[0::2], flat[1::2], strict=True))


class MaddpgGroup:
    """U MADDPG learners (one config, one observation size, one fleet) updated stacked."""

    def __init__(self, learners: Sequence[MADDPG]):
        learners = alike(learners, ("cfg", "obs_size", "n_agents"), "MADDPG")
        first = learners[0]
        self.learners = learners
        self.cfg = c = first.cfg
        self.form = c.action_form  # alike(): every learner's cfg is the same
        self.device = dev = first.device
        self.U = U = len(learners)
        self.B = B = c.batch_size
        N, D = first.n_agents, first.obs_size
        self.actor = _Stack([D, *c.actor_hidden, 2], U, dev)
        self.critic = _Stack([first.critic_in, *c.critic_hidden, 1], U, dev)
        self._rows = torch.arange(U, device=dev)
        self._own = torch.tensor([lr.agent_id for lr in learners], device=dev)
        self.opt_steps = np.zeros(U, dtype=np.int64)  # each agent's Adam step count
        self.queued = np.zeros(U, dtype=bool)
        self.pending = False
        f32 = np.float32
        self._host = {
            "obs": np.zeros((U, B, N, D), f32),
            "act": np.zeros((U, B, N, ACTION_FEATURES), f32),
            "reward": np.zeros((U, B), f32),
            "next_obs": np.zeros((U, B, N, D), f32),
            "next_act": np.zeros((U, B, N, ACTION_FEATURES), f32),
            "terminal": np.zeros((U, B), f32),
        }
        # on the CPU the tensors are the host arrays; elsewhere flush copies them over
        self._dev = {k: torch.from_numpy(v).to(dev) for k, v in self._host.items()}
        for u, lr in enumerate(learners):
            self._bind(u, lr)

    @classmethod
    def of(cls, policies: Sequence) -> MaddpgGroup | None:
        """The group of `policies`' learners when every one is a MADDPG learner; else None."""
        learners = [getattr(p, "learner", None) for p in policies]
        if not learners or not all(isinstance(lr, MADDPG) for lr in learners):
            return None
        return cls(learners)

    # ------------------------------------------------------------ layout
    def _nets(self, lr: MADDPG):
        """(online net, target net, stack, optimiser attribute, learning rate) per kind."""
        c = self.cfg
        return (
            (lr.actor, lr.actor_target, self.actor, "actor_opt", c.actor_lr),
            (lr.critic, lr.critic_target, self.critic, "critic_opt", c.critic_lr),
        )

    @torch.no_grad()
    def _bind(self, u: int, lr: MADDPG) -> None:
        """Move learner u's weights, targets and Adam state into slot u, and make its
        parameters views of the slot."""
        states = []
        for online, target, st, opt_name, rate in self._nets(lr):
            for net, stack in ((online, st.P), (target, st.T)):
                bind_linears(net, stack, u)
            old = getattr(lr, opt_name)
            states.append([old.state.get(p) for g in old.param_groups for p in g["params"]])
            setattr(lr, opt_name, torch.optim.Adam(online.parameters(), lr=rate))
        self._import_optimizers(u, states)
        lr._group, lr._slot = self, u

    @torch.no_grad()
    def _import_optimizers(self, u: int, states: list[list[dict | None]]) -> None:
        steps = {int(s["step"]) for kind in states for s in kind if s}
        if len(steps) > 1:
            raise ValueError(f"learner {u}: its actor and critic optimisers disagree on the step")
        self.opt_steps[u] = steps.pop() if steps else 0
        for st, kind in zip((self.actor, self.critic), states, strict=True):
            for m, v, s in zip(st.slices(st.M, u), st.slices(st.V, u), kind, strict=True):
                if s:
                    m.copy_(s["exp_avg"])
                    v.copy_(s["exp_avg_sq"])
                else:
                    m.zero_()
                    v.zero_()

    # ------------------------------------------------------------ learning
    def due(self, u: int) -> None:
        """Agent u learns this step: draw its minibatch now (its replay generator, the
        per-agent path's draw) and queue its update."""
        if self.queued[u]:
            self.flush()  # its previous update first: updates of one agent stay in order
        replay = self.learners[u].replay
        idx = replay.sample_indices(self.B)
        for name, host in self._host.items():
            replay.data[name].take(idx, 0, out=host[u])
        self.queued[u] = True
        self.pending = True

    def _adam(self, st: _Stack, rate: float, steps: np.ndarray) -> None:
        """torch's Adam (no weight decay, no amsgrad), op for op, on every slot; `steps`
        (per agent, this step included) sets each agent's bias correction."""
        b1, b2 = BETAS
        st.m.lerp_(st.grad, 1 - b1)
        st.v.mul_(b2).addcmul_(st.grad, st.grad, value=1 - b2)
        if (steps == steps[0]).all():
            step = float(steps[0])
            denom = (st.v.sqrt() / math.sqrt(1 - b2**step)).add_(ADAM_EPS)
            st.param.addcdiv_(st.m, denom, value=-rate / (1 - b1**step))
            return
        s = torch.as_tensor(steps, dtype=torch.float64, device=st.param.device)
        size = (rate / (1 - b1**s)).to(torch.float32)[st.agent_of]
        bc2 = torch.sqrt(1 - b2**s).to(torch.float32)[st.agent_of]
        denom = (st.v.sqrt() / bc2).add_(ADAM_EPS)
        st.param.sub_(size * st.m / denom)

    def flush(self) -> np.ndarray | None:
        """One stacked update for every queued agent; the others' weights, targets, Adam
        state and counters stay exactly as they are. Returns the per-agent (critic, actor)
        losses, (U, 2), nan where not due; None when nobody was queued."""
        if not self.pending:
            return None
        due = self.queued.copy()
        self.queued[:] = False
        self.pending = False
        kept = None
        if not due.all():  # the idle agents' slices come back untouched below
            kept = [(st, [t.clone() for t in st.buffers()]) for st in (self.actor, self.critic)]
        if self.device.type != "cpu":
            for k, t in self._dev.items():
                t.copy_(torch.from_numpy(self._host[k]))
        d = self._dev
        obs, act, r = d["obs"], d["act"], d["reward"]
        U, B, rows, own = self.U, self.B, self._rows, self._own
        steps = self.opt_steps + 1
        c = self.cfg

        def critic_in(o: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
            return torch.cat([o.reshape(U, B, -1), a.reshape(U, B, -1)], dim=2)

        with torch.no_grad():
            obs2, act2 = d["next_obs"], d["next_act"].clone()
            act2[rows, :, own] = encode_u(
                _forward(self.actor.T, obs2[rows, :, own], True), self.form
            )
            q_next = _forward(self.critic.T, critic_in(obs2, act2), False).squeeze(2)
            y = r + c.gamma * (1.0 - d["terminal"]) * q_next
        # the critic's step
        leaves = _leaves(self.critic.P)
        diff = _forward(_pairs(leaves), critic_in(obs, act), False).squeeze(2) - y
        critic_losses = (diff * diff).mean(dim=1)
        grads = torch.autograd.grad(critic_losses.sum(), leaves)
        with torch.no_grad():
            for dst, g in zip(self.critic.slices(self.critic.G, slice(None)), grads, strict=True):
                dst.copy_(g)
            self._adam(self.critic, c.critic_lr, steps)
        # the actor's step, on the critic just updated
        leaves = _leaves(self.actor.P)
        act_pi = act.clone()
        pre = _forward(_pairs(leaves), obs[rows, :, own], False)  # before the final tanh
        act_pi[rows, :, own] = encode_u(torch.tanh(pre), self.form)
        q_pi = _forward(self.critic.P, critic_in(obs, act_pi), False).squeeze(2)
        actor_losses = -q_pi.mean(dim=1)
        if c.actor_reg:  # as the per-agent step: the tanh kept out of saturation
            actor_losses = actor_losses + c.actor_reg * (pre * pre).mean(dim=(1, 2))
        grads = torch.autograd.grad(actor_losses.sum(), leaves)
        with torch.no_grad():
            for dst, g in zip(self.actor.slices(self.actor.G, slice(None)), grads, strict=True):
                dst.copy_(g)
            self._adam(self.actor, c.actor_lr, steps)
            for st in (self.actor, self.critic):
                st.target.mul_(1.0 - c.tau).add_(st.param, alpha=c.tau)
            if kept is not None:
                for st, saved in kept:
                    idle = torch.as_tensor(~due, device=self.device)[st.agent_of]
                    for now, before in zip(st.buffers(), saved, strict=True):
                        now.copy_(torch.where(idle, before, now))
        losses = torch.stack([critic_losses, actor_losses], dim=1).detach()
        out = losses.cpu().numpy().astype(np.float64)
        out[~due] = np.nan
        for u in np.flatnonzero(due):
            lr = self.learners[u]
            self.opt_steps[u] += 1
            lr.grad_steps += 1
            lr.last_losses = (float(out[u, 0]), float(out[u, 1]))
        return out

    # ------------------------------------------------------------ per-agent state
    @torch.no_grad()
    def export(self, u: int) -> None:
        """Write slot u's Adam state into learner u's own torch optimisers, so its
        `learner_state()` (a checkpoint) is what the per-agent path saves."""
        self.flush()
        lr = self.learners[u]
        for _online, _target, st, opt_name, _rate in self._nets(lr):
            opt = getattr(lr, opt_name)
            opt.state.clear()
            if self.opt_steps[u] == 0:
                continue  # a fresh optimiser has no state yet
            params = [p for g in opt.param_groups for p in g["params"]]
            moments = zip(st.slices(st.M, u), st.slices(st.V, u), strict=True)
            for p, (m, v) in zip(params, moments, strict=True):
                opt.state[p] = {
                    "step": torch.tensor(float(self.opt_steps[u]), dtype=step_dtype()),
                    "exp_avg": m.clone(),
                    "exp_avg_sq": v.clone(),
                }

    def reload(self, u: int) -> None:
        """Learner u loaded a state (its weights went into the slot's views in place): take
        its optimisers' state over, and drop a minibatch queued before the load."""
        lr = self.learners[u]
        self.queued[u] = False
        self.pending = bool(self.queued.any())
        opts = (lr.actor_opt, lr.critic_opt)
        self._import_optimizers(
            u, [[o.state.get(p) for g in o.param_groups for p in g["params"]] for o in opts]
        )

    def release(self) -> None:
        """Hand every learner its own optimiser state back and leave the group: from here on
        each trains per agent again (its parameters stay views of this storage)."""
        self.flush()
        for u, lr in enumerate(self.learners):
            self.export(u)
            lr._group, lr._slot = None, -1
