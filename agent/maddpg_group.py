"""The MADDPG learners of one in-process run trained together: one stacked update per
environment step for every agent that is due (docs/MODEL.md, MADDPG, "Grouped training").

Why: at 8 UAVs one agent's update is three passes of a 336-128-64-1 critic and two of a
39-128-64-2 actor at minibatch 128, a few dozen small ops each; eight of them one after
the other spend much of their time dispatching. The agents' actors and critics live in
stacks (agent/stacked.py), so each layer of all U updates is one batched matmul (as
agent/grouped.py does for DDQN).

Nothing is shared between the agents but storage, and every step means what the per-agent
`MADDPG.update` means, in the same order:
- each learner's actor, critic and their targets are views of its slice of the stacks, so
  acting (`MADDPG.act_u`) and `state_dict()` read the current values;
- each agent decides by its own rule whether it learns, and draws its minibatch from its own
  replay with its own generator at that moment (the per-agent path's draw);
- the critic step: the target from each agent's target actor on its own next observation and
  its target critic; the loss is the sum of the per-agent MSE losses (disjoint parameters,
  so agent u's gradient is its own); the stack's Adam, each agent with its own step count;
- the actor step, on the critic *after* its step, as in `MADDPG.update`: the gradient of
  -Q with respect to the actor only (the critic's weights are constants here; the per-agent
  path computes their gradients too and throws them away);
- the soft target updates, per agent;
- an agent that is not due keeps its weights, targets and Adam state bit-identical (its
  slices are put back after the update, `Untouched`).

Autograd does the backward passes (on the stacked leaves, so its bookkeeping is per layer,
not per agent). Results equal the per-agent loop to float rounding (bmm vs mm summation
order), not bit-for-bit; the grouped path is itself deterministic.

Updates are lazy, as in agent/grouped.py (agent/stacked.py, `Group`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from skycell.agent.maddpg import ACTION_FEATURES, MADDPG, encode_u
from skycell.agent.stacked import (
    Adam,
    Group,
    Layers,
    LearningStack,
    Seat,
    Untouched,
    forward,
    optimiser_states,
    state_steps,
)

_Kind = tuple[nn.Module, nn.Module, LearningStack, Adam, str]


def _leaves(layers: Layers) -> list[torch.Tensor]:
    """The stacked weights as autograd leaves sharing their storage."""
    return [t.detach().requires_grad_() for w, b in layers for t in (w, b)]


def _pairs(flat: list[torch.Tensor]) -> Layers:
    return list(zip(flat[0::2], flat[1::2], strict=True))


class MaddpgGroup(Group):
    """U MADDPG learners (one config, one observation size, one fleet) updated stacked."""

    KIND = "MADDPG"
    LEARNER = MADDPG
    SAME = ("cfg", "obs_size", "n_agents")

    def __init__(self, learners: Sequence[MADDPG]):
        super().__init__(learners)
        first, c, U, B, dev = self.learners[0], self.cfg, self.U, self.B, self.device
        self.form = c.action_form  # one cfg for all learners (Group.SAME)
        N, D = first.n_agents, first.obs_size
        self.actor = LearningStack([D, *c.actor_hidden, 2], U, dev)
        self.critic = LearningStack([first.critic_in, *c.critic_hidden, 1], U, dev)
        self.actor_adam = Adam(self.actor, c.actor_lr)
        self.critic_adam = Adam(self.critic, c.critic_lr)
        self._rows = torch.arange(U, device=dev)
        self._own = torch.tensor([lr.agent_id for lr in self.learners], device=dev)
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
        for u, lr in enumerate(self.learners):
            self._bind(u, lr)

    # ------------------------------------------------------------ layout
    def _kinds(self, lr: MADDPG) -> tuple[_Kind, ...]:
        """(online net, target net, stack, its Adam, the learner's optimiser attribute)."""
        return (
            (lr.actor, lr.actor_target, self.actor, self.actor_adam, "actor_opt"),
            (lr.critic, lr.critic_target, self.critic, self.critic_adam, "critic_opt"),
        )

    @torch.no_grad()
    def _bind(self, u: int, lr: MADDPG) -> None:
        """Move learner u's weights, targets and Adam state into slot u, make its parameters
        views of the slot, and seat it."""
        states = []
        for online, target, st, adam, opt_name in self._kinds(lr):
            st.bind_pair(u, online, target)
            states.append(optimiser_states(getattr(lr, opt_name)))
            setattr(lr, opt_name, torch.optim.Adam(online.parameters(), lr=adam.lr))
        self._import(u, states)
        lr.join(Seat(self, u))

    def nets(self, lr: MADDPG) -> tuple[nn.Module, ...]:
        return tuple(net for kind in self._kinds(lr) for net in kind[:2])

    def _import(self, u: int, states: list[list[dict | None]]) -> None:
        self.opt_steps[u] = state_steps(
            [s for kind in states for s in kind], f"learner {u}: its actor and critic optimisers"
        )
        for adam, kind in zip((self.actor_adam, self.critic_adam), states, strict=True):
            adam.load(u, kind)

    def take_in(self, u: int) -> None:
        lr = self.learners[u]
        self._import(u, [optimiser_states(o) for o in (lr.actor_opt, lr.critic_opt)])

    # ------------------------------------------------------------ learning
    def draw(self, u: int) -> None:
        replay = self.learners[u].replay
        idx = replay.sample_indices(self.B)
        for name, host in self._host.items():
            replay.data[name].take(idx, 0, out=host[u])

    def flush(self) -> np.ndarray | None:
        """One stacked update for every queued agent; the others' weights, targets, Adam
        state and counters stay exactly as they are. Returns the per-agent (critic, actor)
        losses, (U, 2), nan where not due; None when nobody was queued."""
        due = self.take_queue()
        if due is None:
            return None
        kept = None
        if not due.all():  # the idle agents' slices come back untouched below
            kept = [
                Untouched(st, [st.param, st.target, *adam.buffers()], due)
                for st, adam in ((self.actor, self.actor_adam), (self.critic, self.critic_adam))
            ]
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
            mu2 = forward(self.actor.T, obs2[rows, :, own], True)
            act2[rows, :, own] = encode_u(mu2, self.form)
            q_next = forward(self.critic.T, critic_in(obs2, act2)).squeeze(2)
            y = r + c.gamma * (1.0 - d["terminal"]) * q_next
        # the critic's step
        leaves = _leaves(self.critic.P)
        diff = forward(_pairs(leaves), critic_in(obs, act)).squeeze(2) - y
        critic_losses = (diff * diff).mean(dim=1)
        grads = torch.autograd.grad(critic_losses.sum(), leaves)
        with torch.no_grad():
            for dst, g in zip(self.critic.slices(self.critic.G, slice(None)), grads, strict=True):
                dst.copy_(g)
            self.critic_adam.step(steps)
        # the actor's step, on the critic just updated
        leaves = _leaves(self.actor.P)
        act_pi = act.clone()
        pre = forward(_pairs(leaves), obs[rows, :, own])  # before the final tanh
        act_pi[rows, :, own] = encode_u(torch.tanh(pre), self.form)
        q_pi = forward(self.critic.P, critic_in(obs, act_pi)).squeeze(2)
        actor_losses = -q_pi.mean(dim=1)
        if c.actor_reg:  # as the per-agent step: the tanh kept out of saturation
            actor_losses = actor_losses + c.actor_reg * (pre * pre).mean(dim=(1, 2))
        grads = torch.autograd.grad(actor_losses.sum(), leaves)
        with torch.no_grad():
            for dst, g in zip(self.actor.slices(self.actor.G, slice(None)), grads, strict=True):
                dst.copy_(g)
            self.actor_adam.step(steps)
            for st in (self.actor, self.critic):
                st.target.mul_(1.0 - c.tau).add_(st.param, alpha=c.tau)
            for k in kept or ():
                k.restore()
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
    def export(self, u: int) -> None:
        """Write slot u's Adam state into learner u's own torch optimisers, so its
        `learner_state()` (a checkpoint) is what the per-agent path saves."""
        self.flush()
        lr = self.learners[u]
        for _online, _target, _st, adam, opt_name in self._kinds(lr):
            adam.save(u, getattr(lr, opt_name), int(self.opt_steps[u]))
