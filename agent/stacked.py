"""U networks of one shape as one: the stacked-MLP core that grouped training (agent/grouped.py
for DDQN, agent/maddpg_group.py for MADDPG) and batched inference (agent/batched.py) share,
and the seat through which a learner trains in a group (docs/MODEL.md, "Grouped training").

Why stacked: at these sizes one agent's layer is a small matmul, and U of them one after the
other spend their time dispatching. With the agents' weights stacked along an agent axis each
layer of all U networks is one batched matmul, and each elementwise optimiser op one op.

Nothing is shared between the agents but storage; agent u's numbers depend only on its own
weights and data, whichever other agents are stacked beside it or due in the same step.

One layout. Each kind of tensor (weights, target weights, gradient, an optimiser moment) is
one flat float32 buffer, parameter-major: layer l's weights (U, out, in), then its biases
(U, out). Every per-layer view is contiguous, agent u's slice of one is exactly the shape of
that agent's `nn.Linear` weight or bias (so a learner's parameters can *be* its slices), and an
optimiser step over a whole buffer touches every agent and layer at once.

One forward: per layer `baddbmm(b, x, w^T)`, ReLU between layers, tanh after the last where
asked (the MADDPG actor). The transposed view is what `nn.Linear` multiplies by too.

The masked optimiser steps are torch's RMSprop (DDQN) and Adam (MADDPG) written out op for op
on the flat buffers: an agent that is not due keeps its weights and moments bit-identical,
which torch's optimisers on a zero gradient would not (they still decay the moments).

The seat (`Seat`) is the seam between a learner and its group: the group hands each learner a
seat (`learner.join`), and the learner asks its seat to queue its step, to run the queued steps
before it reads its weights, and to move optimiser state in and out for checkpoints. A learner
training alone holds `SOLO`, whose answers mean "do it yourself".
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Self

import numpy as np
import torch
from torch import nn

Layers = list[tuple[torch.Tensor, torch.Tensor]]  # per layer: weights (U, out, in), bias (U, out)


def step_dtype() -> torch.dtype:
    """The dtype torch's optimisers keep their `step` counter in."""
    return torch.float64 if torch.get_default_dtype() == torch.float64 else torch.float32


def linears(net: nn.Module) -> list[nn.Linear]:
    return [m for m in net.modules() if isinstance(m, nn.Linear)]


def forward(
    layers: Layers, x: torch.Tensor, tanh_out: bool = False, acts: list[torch.Tensor] | None = None
) -> torch.Tensor:
    """U stacked ReLU MLPs: x (U, B, in) -> (U, B, out). With `acts`, each layer's output
    (after its ReLU) is appended to it, for a hand-written backward pass."""
    last = len(layers) - 1
    for l_, (w, b) in enumerate(layers):
        x = torch.baddbmm(b.unsqueeze(1), x, w.transpose(1, 2))
        if l_ < last:
            # in place where no graph keeps the pre-activation: the same values, one
            # allocation less per layer on the training hot path
            x = torch.relu(x) if x.requires_grad else x.relu_()
        if acts is not None:
            acts.append(x)
    return torch.tanh(x) if tanh_out else x


class Stack:
    """The weights of U MLPs of one shape in the one layout (module docstring)."""

    def __init__(self, sizes: Sequence[int], U: int, device: torch.device):
        self.sizes = list(sizes)
        self.shapes = [(o, i) for i, o in zip(self.sizes[:-1], self.sizes[1:], strict=True)]
        self.U = U
        self.device = device
        self.numel = U * sum(o * i + o for o, i in self.shapes)
        self.param = self.zeros()
        self.P = self.views(self.param)

    def zeros(self) -> torch.Tensor:
        """A fresh flat buffer of this layout."""
        return torch.zeros(self.numel, dtype=torch.float32, device=self.device)

    def views(self, flat: torch.Tensor) -> Layers:
        """Per layer, the (U, out, in) weights and (U, out) biases of a flat buffer."""
        out, off, U = [], 0, self.U
        for o, i in self.shapes:
            w = flat[off : off + U * o * i].view(U, o, i)
            off += U * o * i
            b = flat[off : off + U * o].view(U, o)
            off += U * o
            out.append((w, b))
        return out

    @staticmethod
    def slices(layers: Layers, u: int | slice) -> list[torch.Tensor]:
        """Agent u's tensors of `layers`, in the order of its module's parameters."""
        return [t[u] for w, b in layers for t in (w, b)]

    def agent_index(self) -> torch.Tensor:
        """The agent each element of a flat buffer belongs to (for per-agent masks)."""
        U, dev = self.U, self.device
        return torch.cat(
            [torch.arange(U, device=dev).repeat_interleave(n) for o, i in self.shapes
             for n in (o * i, o)]
        )  # fmt: skip

    @torch.no_grad()
    def copy_in(self, layers: Layers, u: int, net: nn.Module) -> None:
        """`net`'s Linear weights into slot u of `layers`."""
        for lin, (w, b) in zip(linears(net), layers, strict=True):
            w[u].copy_(lin.weight)
            b[u].copy_(lin.bias)

    @torch.no_grad()
    def bind(self, layers: Layers, u: int, net: nn.Module) -> None:
        """Copy `net`'s Linear weights into slot u of `layers` and make them views of it, so
        the module acts on, and `state_dict()` reads, the stacked values."""
        self.copy_in(layers, u, net)
        for lin, (w, b) in zip(linears(net), layers, strict=True):
            lin.weight = nn.Parameter(w[u], requires_grad=lin.weight.requires_grad)
            lin.bias = nn.Parameter(b[u], requires_grad=lin.bias.requires_grad)


class LearningStack(Stack):
    """A stack that learns: online and target weights and their gradient, one layout."""

    def __init__(self, sizes: Sequence[int], U: int, device: torch.device):
        super().__init__(sizes, U, device)
        self.target, self.grad = self.zeros(), self.zeros()
        self.T, self.G = self.views(self.target), self.views(self.grad)
        self.agent_of = self.agent_index()

    def bind_pair(self, u: int, online: nn.Module, target: nn.Module) -> None:
        """A learner's online and target net into slot u (`Stack.bind`)."""
        self.bind(self.P, u, online)
        self.bind(self.T, u, target)

    @torch.no_grad()
    def copy_target(self, u: int) -> None:
        """Agent u's target weights := its online weights (a hard target update)."""
        for (tw, tb), (w, b) in zip(self.T, self.P, strict=True):
            tw[u].copy_(w[u])
            tb[u].copy_(b[u])


class StackedOptimiser:
    """Per-agent optimiser state on a stack's gradient, with torch's state-dict form for one
    agent in and out (a checkpoint holds the per-agent optimiser's state)."""

    KEYS: tuple[str, ...] = ()  # torch's names of the moments, in its state's order

    def __init__(self, stack: LearningStack):
        self.stack = stack
        self.moments = [stack.zeros() for _ in self.KEYS]
        self.moment_views = [stack.views(m) for m in self.moments]

    def buffers(self) -> list[torch.Tensor]:
        return list(self.moments)

    def of_agent(self, u: int) -> list[torch.Tensor]:
        """Agent u's moments, moment by moment, each in its module's parameter order."""
        return [t for v in self.moment_views for t in Stack.slices(v, u)]

    @torch.no_grad()
    def load(self, u: int, states: Sequence[dict | None]) -> None:
        """Agent u's moments from one torch optimiser's per-parameter states (None: fresh)."""
        per_param = zip(*(Stack.slices(v, u) for v in self.moment_views), strict=True)
        for dsts, st in zip(per_param, states, strict=True):
            for key, dst in zip(self.KEYS, dsts, strict=True):
                if st:
                    dst.copy_(st[key])
                else:
                    dst.zero_()

    @torch.no_grad()
    def save(self, u: int, opt: torch.optim.Optimizer, steps: int) -> None:
        """Agent u's moments into `opt`, a torch optimiser over that agent's parameters, as
        if it had taken every one of the `steps` steps itself."""
        params = [p for g in opt.param_groups for p in g["params"]]
        opt.state.clear()
        if steps == 0:
            return  # a fresh optimiser has no state yet
        per_param = zip(*(Stack.slices(v, u) for v in self.moment_views), strict=True)
        for p, moments in zip(params, per_param, strict=True):
            opt.state[p] = {
                "step": torch.tensor(float(steps), dtype=step_dtype()),
                **{k: m.clone() for k, m in zip(self.KEYS, moments, strict=True)},
            }


def optimiser_states(opt: torch.optim.Optimizer) -> list[dict | None]:
    """A torch optimiser's per-parameter states, in parameter order (None: not stepped)."""
    return [opt.state.get(p) for g in opt.param_groups for p in g["params"]]


def state_steps(states: Sequence[dict | None], whose: str) -> int:
    """The step count the per-parameter states agree on (0 when none has stepped)."""
    steps = {int(s["step"]) for s in states if s}
    if len(steps) > 1:
        raise ValueError(f"{whose} disagree on the step")
    return steps.pop() if steps else 0


class RMSprop(StackedOptimiser):
    """torch's non-centred RMSprop without momentum, masked per agent:
    sq = alpha sq + (1 - alpha) g^2; p -= lr g / (sqrt(sq) + eps)."""

    KEYS = ("square_avg",)

    def __init__(self, stack: LearningStack, lr: float, alpha: float, eps: float):
        super().__init__(stack)
        self.lr, self.alpha, self.eps = lr, alpha, eps
        self.sq = self.moments[0]
        self.SQ = self.moment_views[0]
        self._den = torch.empty_like(self.sq)
        self._masks: dict[bytes, tuple[torch.Tensor, torch.Tensor]] = {}
        # sqrt(sq) + eps with sq raised to at least f = (eps 2^-26)^2 first: sqrt(f) is below a
        # quarter of eps's float32 spacing, so eps + sqrt(anything <= f) rounds to eps and the
        # result is bit-identical; but torch's CPU sqrt of 0 and of values below ~1e-36 (half
        # the square averages, for dead ReLUs) is ~20x slower than of normal numbers
        floor = (eps * 2.0**-26) ** 2
        self._sqrt_floor = floor if floor >= 1e-35 else 0.0

    def _mask(self, due: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """(elements not due, per-element alpha: alpha where due, 1 where not), by pattern."""
        key = due.tobytes()
        m = self._masks.get(key)
        if m is None:
            if len(self._masks) >= 64:
                self._masks.clear()
            due_t = torch.as_tensor(due, device=self.stack.device)[self.stack.agent_of]
            alpha = torch.where(due_t, self.alpha, 1.0).to(torch.float32)
            m = self._masks[key] = (~due_t, alpha)
        return m

    @torch.no_grad()
    def step(self, due: np.ndarray) -> None:
        """One step of the agents in `due` on the stack's gradient; the others untouched."""
        g, sq = self.stack.grad, self.sq
        if due.all():
            sq.mul_(self.alpha)
        else:
            idle, alpha = self._mask(due)
            g.masked_fill_(idle, 0.0)
            sq.mul_(alpha)
        sq.addcmul_(g, g, value=1 - self.alpha)
        den = self._den
        if self._sqrt_floor > 0.0:  # see __init__: the same bits, without sqrt(0)'s slow path
            torch.clamp(sq, min=self._sqrt_floor, out=den)
            torch.sqrt(den, out=den)
        else:
            torch.sqrt(sq, out=den)
        den.add_(self.eps)
        self.stack.param.addcdiv_(g, den, value=-self.lr)


BETAS = (0.9, 0.999)  # torch.optim.Adam's defaults, which MADDPG's optimisers use
ADAM_EPS = 1e-8


class Adam(StackedOptimiser):
    """torch's Adam (no weight decay, no amsgrad), op for op, on every slot. It does not
    mask: the caller keeps idle agents' slices (`Untouched`) around the whole update."""

    KEYS = ("exp_avg", "exp_avg_sq")

    def __init__(self, stack: LearningStack, lr: float):
        super().__init__(stack)
        self.lr = lr
        self.m, self.v = self.moments
        self.M, self.V = self.moment_views

    @torch.no_grad()
    def step(self, steps: np.ndarray) -> None:
        """`steps` (per agent, this step included) sets each agent's bias correction."""
        st, b1, b2 = self.stack, *BETAS
        self.m.lerp_(st.grad, 1 - b1)
        self.v.mul_(b2).addcmul_(st.grad, st.grad, value=1 - b2)
        if (steps == steps[0]).all():
            step = float(steps[0])
            denom = (self.v.sqrt() / math.sqrt(1 - b2**step)).add_(ADAM_EPS)
            st.param.addcdiv_(self.m, denom, value=-self.lr / (1 - b1**step))
            return
        s = torch.as_tensor(steps, dtype=torch.float64, device=st.param.device)
        size = (self.lr / (1 - b1**s)).to(torch.float32)[st.agent_of]
        bc2 = torch.sqrt(1 - b2**s).to(torch.float32)[st.agent_of]
        denom = (self.v.sqrt() / bc2).add_(ADAM_EPS)
        st.param.sub_(size * self.m / denom)


class Untouched:
    """The idle agents' slices of some flat buffers, put back after an update that wrote
    every slot: what masking means for a step with no elementwise mask of its own."""

    def __init__(self, stack: LearningStack, buffers: Sequence[torch.Tensor], due: np.ndarray):
        self.buffers = list(buffers)
        self.saved = [t.clone() for t in self.buffers]
        self.agent_of = stack.agent_of
        self.due = due
        self.device = stack.device

    @torch.no_grad()
    def restore(self) -> None:
        idle = torch.as_tensor(~self.due, device=self.device)[self.agent_of]
        for now, before in zip(self.buffers, self.saved, strict=True):
            now.copy_(torch.where(idle, before, now))


# ---------------------------------------------------------------- the seam and the group
class Seat:
    """A learner's place in a group: which group, which slot. The learner calls these methods
    where it would otherwise reach into the group, and the group hands it the seat
    (`learner.join`), so neither touches the other's private state. `SOLO` is the seat of a
    learner that trains alone: there flushing and reloading are nothing to do and exporting
    is plain `state_dict()`s, so the learner calls them unconditionally; only `queue` needs
    a group (alone, the learner takes its step itself)."""

    __slots__ = ("group", "slot")

    def __init__(self, group: Group | None = None, slot: int = -1):
        self.group = group
        self.slot = slot

    @property
    def grouped(self) -> bool:
        return self.group is not None

    def queue(self) -> None:
        """The learner is due: queue its step in the group, drawing its minibatch now (a
        learner alone takes its step itself)."""
        self.group.due(self.slot)

    def flush(self) -> None:
        """Before the learner reads its weights: run the group's queued steps, if any."""
        group = self.group
        if group is not None and group.pending:
            group.flush()

    def export(self, *nets: nn.Module) -> list[dict[str, torch.Tensor]]:
        """For a checkpoint, the `nets`' state dicts as this agent's own tensors. In a group,
        a queued step runs first and the group's optimiser state for this slot goes into the
        learner's own torch optimiser(s); the weights are views of the group's storage, and
        `torch.save` of a view writes its whole storage (every agent's), so they are copied."""
        if self.group is None:
            return [net.state_dict() for net in nets]
        self.group.export(self.slot)
        return [{k: v.clone() for k, v in net.state_dict().items()} for net in nets]

    def reload(self) -> None:
        """After the learner loaded a state into its weights (views of the slot, in place):
        the group takes its optimiser state over and drops a step queued before the load."""
        if self.group is not None:
            self.group.reload(self.slot)


SOLO = Seat()


class Group:
    """What a group of stacked learners does whatever the method: seats its learners, queues
    the agents that are due and leaves. Updates are lazy: `due` queues agent u's minibatch,
    `flush` runs one stacked step for every queued agent, and everything that reads the
    weights (an action, a checkpoint, a second `due` of the same agent) flushes first, so
    the result never depends on when the caller flushes."""

    KIND = ""  # the method's name, in messages
    LEARNER: type = object  # the learner class it groups
    SAME: tuple[str, ...] = ()  # what every learner of a group must agree on

    def __init__(self, learners: Sequence[Any]):
        learners = list(learners)
        if not learners:
            raise ValueError(f"a {self.KIND} group needs at least one learner")
        first = learners[0]
        for j, lr in enumerate(learners):
            for name in self.SAME:
                if getattr(lr, name) != getattr(first, name):
                    raise ValueError(
                        f"a {self.KIND} group needs one {name} for all learners: learner {j} "
                        f"has {getattr(lr, name)!r}, learner 0 {getattr(first, name)!r}"
                    )
            if lr.seat.grouped:
                raise ValueError(f"learner {j} already belongs to a {self.KIND} group")
        self.learners = learners
        self.cfg = first.cfg
        self.device = first.device
        self.U = len(learners)
        self.B = self.cfg.batch_size
        self.opt_steps = np.zeros(self.U, dtype=np.int64)  # each agent's optimiser steps
        self.queued = np.zeros(self.U, dtype=bool)
        self.pending = False  # queued.any(), kept as a bool: every action asks it

    @classmethod
    def of(cls, policies: Sequence) -> Self | None:
        """The group of `policies`' learners when every one is of this group's method (its
        LEARNER); else None."""
        learners = [getattr(p, "learner", None) for p in policies]
        if not learners or not all(isinstance(lr, cls.LEARNER) for lr in learners):
            return None
        return cls(learners)

    # ------------------------------------------------ what each method's group defines
    def draw(self, u: int) -> None:
        """Agent u's minibatch from its own replay into the group's host arrays."""
        raise NotImplementedError

    def flush(self) -> Any:
        raise NotImplementedError

    def export(self, u: int) -> None:
        raise NotImplementedError

    def take_in(self, u: int) -> None:
        """Learner u's own optimiser state into slot u."""
        raise NotImplementedError

    # ------------------------------------------------ shared
    def due(self, u: int) -> None:
        """Agent u learns this step: draw its minibatch now (its replay generator, the
        per-agent path's draw) and queue its step."""
        if self.queued[u]:
            self.flush()  # its previous step first: updates of one agent stay in order
        self.draw(u)
        self.queued[u] = True
        self.pending = True

    def take_queue(self) -> np.ndarray | None:
        """The agents due in this flush (the queue emptied), or None when nobody is."""
        if not self.pending:
            return None
        due = self.queued.copy()
        self.queued[:] = False
        self.pending = False
        return due

    def reload(self, u: int) -> None:
        """Learner u loaded a state (its weights went into the slot's views in place): take
        its optimiser state over, and drop a minibatch queued before the load."""
        self.queued[u] = False
        self.pending = bool(self.queued.any())
        self.take_in(u)

    def nets(self, lr: Any) -> tuple[nn.Module, ...]:
        """The learner's modules whose parameters are views of this group's storage."""
        raise NotImplementedError

    @torch.no_grad()
    def release(self) -> None:
        """Hand every learner its own optimiser state back and leave the group: from here on
        each trains per agent again. Its parameters get storage of their own (same values,
        same Parameter objects, so its torch optimiser still holds them): as views of the
        group's, `torch.save` of its state would write every agent's weights."""
        self.flush()
        for u, lr in enumerate(self.learners):
            self.export(u)
            lr.join(SOLO)
            for net in self.nets(lr):
                for p in net.parameters():
                    p.data = p.data.clone()
