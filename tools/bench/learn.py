"""Learner throughput: does `skycell train` run at the speed of the math? Prints a Markdown
section (also returned by `run`, for tools/bench/__init__.py).

Run: `python -m skycell.tools.bench.learn [--quick] [--cuda]`. Everything is measured side by
side in one process, in interleaved rounds (median of rounds), one torch thread (the agents'
setting), 8 agents, 23-128-64-7, RMSprop, Double-DQN target, at minibatch 128 and 1024:
1. the bare per-agent loop: 8 plain torch updates (nn.Sequential, autograd, torch's RMSprop)
   on fixed minibatches, nothing of skycell in it: the reference;
2. the update alone: 8 `DDQN.update` calls (the per-agent path), and one `DdqnGroup.flush`
   (agent/grouped.py: the 8 gradient steps stacked), on minibatches drawn from full replays;
3. the whole training loop per environment step once learning has started: the loop
   `skycell train` runs (tools/learn/train.py: the in-process swarm with every message encoded and
   decoded, state building, rewards, replay, epsilon-greedy acting, the episode tracker),
   grouped (the default) and per agent (`--per-agent-updates`), on paper-gmm with 8 UAVs and
   `learning_starts` = the minibatch, timed from the step after learning started;
4. one agent's `DDQN.update` against the bare update at 1024 (skycell's own overhead);
5. MADDPG at 8 UAVs and minibatch 128 (the cpu schedule's setting): 8 `MADDPG.update` calls
   against one `MaddpgGroup.flush` (agent/maddpg_group.py), and the whole training loop
   grouped and per agent.
The paper's schedule (250 x 1500 steps) is projected from the whole-loop rows.
"""

from __future__ import annotations

import platform
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch
from torch import nn

from skycell.agent.config import DDQNConfig
from skycell.agent.ddqn import DDQN
from skycell.agent.grouped import DdqnGroup
from skycell.agent.maddpg_group import MaddpgGroup

STATE, ACTIONS, AGENTS = 23, 7, 8
SCHEDULE_STEPS = 250 * 1500
BATCHES = (128, 1024)


def _batch(rng: np.random.Generator, b: int) -> dict[str, np.ndarray]:
    return {
        "state": rng.random((b, STATE), dtype=np.float32),
        "action": rng.integers(0, ACTIONS, b),
        "reward": rng.normal(size=b).astype(np.float32),
        "next_state": rng.random((b, STATE), dtype=np.float32),
        "terminal": (rng.random(b) < 0.01).astype(np.float32),
    }


def _bare(cfg: DDQNConfig):
    """The same update with nothing of skycell in it."""
    dev = torch.device(cfg.device)

    def net():
        return nn.Sequential(
            nn.Linear(STATE, 128), nn.ReLU(), nn.Linear(128, 64), nn.ReLU(), nn.Linear(64, ACTIONS)
        ).to(dev)

    q, qt = net(), net()
    qt.load_state_dict(q.state_dict())
    opt = torch.optim.RMSprop(q.parameters(), lr=cfg.lr, alpha=cfg.rms_alpha, eps=cfg.rms_eps)
    steps = [0]

    def update(b):
        s, a = torch.as_tensor(b["state"], device=dev), torch.as_tensor(b["action"], device=dev)
        r = torch.as_tensor(b["reward"], device=dev)
        s2 = torch.as_tensor(b["next_state"], device=dev)
        d = torch.as_tensor(b["terminal"], device=dev)
        with torch.no_grad():
            am = q(s2).argmax(1, keepdim=True)
            y = r + cfg.gamma * (1 - d) * qt(s2).gather(1, am).squeeze(1)
        loss = ((q(s).gather(1, a[:, None]).squeeze(1) - y) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        steps[0] += 1
        if steps[0] % cfg.target_period == 0:
            qt.load_state_dict(q.state_dict())

    return update


def _filled(cfg: DDQNConfig, rng: np.random.Generator) -> list[DDQN]:
    """8 learners whose replays hold `buffer_size` random transitions."""
    out = []
    for j in range(AGENTS):
        lr = DDQN(STATE, ACTIONS, cfg, seed=0, agent_id=j)
        n = cfg.buffer_size
        b = _batch(rng, n)
        for k, v in b.items():
            lr.replay.data[k][:] = v
        lr.replay.size, lr.replay.pos = n, 0
        out.append(lr)
    return out


def _sync() -> None:
    if torch.cuda.is_available():
        torch.cuda.synchronize()


def _clocks() -> tuple[float, float]:
    """(CPU time of this thread, wall time). With one torch thread all the work runs on this
    thread, and its CPU time is not inflated when other processes take the cores of this
    shared machine; wall time is (and is what counts on a GPU)."""
    return time.thread_time(), time.perf_counter()


def _time(fn, n: int) -> tuple[float, float]:
    _sync()
    c0, w0 = _clocks()
    for _ in range(n):
        fn()
    _sync()
    c1, w1 = _clocks()
    return (c1 - c0) / n, (w1 - w0) / n


class _TrainLoop:
    """One measurement of the training loop: a fresh 8-agent paper-gmm run whose replays
    reach `learning_starts` = the minibatch after `batch` steps; the per-step time of the
    `steps` steps after that, as train() runs them (its EpisodeTracker hook included)."""

    def __init__(self, batch: int, steps: int, grouped: bool, device: str, method: str = "cmad"):
        from skycell.tools import scenario as sc

        self.batch, self.steps, self.grouped = batch, steps, grouped
        lrn = "maddpg" if method == "maddpg" else "ddqn"
        self.scenario = sc.load(
            "paper-gmm",
            [
                "uavs.count=8",
                f"method={method}",
                "episodes=2",  # epsilon 1 -> 0.01: episode 1 acts greedily (forward passes)
                f"steps={batch + 2 + steps}",
                f"{lrn}.batch_size={batch}",
                f"{lrn}.learning_starts={batch}",
                f"{lrn}.device={device}",
            ],
        )

    def __call__(self) -> tuple[float, float]:
        from skycell.tools.learn.train import EpisodeTracker
        from skycell.tools.swarm.local_swarm import build_policies, run_local

        s = self.scenario
        pols = build_policies(s, AGENTS, learn=True)
        for p in pols:
            p.learner.episode = 1  # the last episode's epsilon: greedy actions, as late training
        group = (DdqnGroup.of(pols) or MaddpgGroup.of(pols)) if self.grouped else None
        tracker = EpisodeTracker(AGENTS)
        first, last = self.batch + 2, self.batch + 2 + self.steps
        marks: dict[int, tuple[float, float]] = {}

        def hook(hub, info) -> None:
            tracker.on_step(pols, info)
            if info.step in (first, last):
                _sync()
                marks[int(info.step)] = _clocks()

        run_local(s, policies=pols, on_step=hook, first_episode=0, n_episodes=1, group=group)
        learned = [p.learner.grad_steps for p in pols]
        if min(learned) < self.steps:
            raise RuntimeError(f"bench: learning did not run every step ({learned})")
        (c0, w0), (c1, w1) = marks[first], marks[last]
        return (c1 - c0) / self.steps, (w1 - w0) / self.steps


def _interleaved(
    fns: dict[str, tuple[Callable, int]], rounds: int
) -> dict[str, tuple[float, float]]:
    """(CPU, wall) medians per call over `rounds`; each round runs every case once, in turn."""
    samples: dict[str, list[tuple[float, float]]] = {k: [] for k in fns}
    for fn, n in fns.values():  # warm-up
        if not isinstance(fn, _TrainLoop):
            _time(fn, min(n, 3))
    for _ in range(rounds):
        for k, (fn, n) in fns.items():
            samples[k].append(fn() if isinstance(fn, _TrainLoop) else _time(fn, n))
    return {
        k: (statistics.median(c for c, _ in v), statistics.median(w for _, w in v))
        for k, v in samples.items()
    }


def _hours(seconds: float) -> str:
    return f"{seconds / 3600:.1f} h" if seconds >= 3600 else f"{seconds / 60:.0f} min"


def measure(quick: bool = False, device: str = "cpu") -> dict[str, tuple[float, float]]:
    """(CPU, wall) seconds per call of every case, keyed `<case>@<batch>`."""
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    rounds = 3 if quick else 5
    train_steps = {128: 40 if quick else 150, 1024: 10 if quick else 40}
    fns: dict[str, tuple[Callable, int]] = {}
    for b in BATCHES:
        cfg = DDQNConfig(device=device, batch_size=b, learning_starts=b)
        n = max(2, (24 if quick else 60) * 128 // b)
        bares = [_bare(cfg) for _ in range(AGENTS)]
        fixed = [_batch(rng, b) for _ in range(AGENTS)]
        per = _filled(cfg, rng)
        grp_learners = _filled(cfg, rng)
        group = DdqnGroup(grp_learners)

        def bare_loop(bares=bares, fixed=fixed):
            for upd, mb in zip(bares, fixed, strict=True):
                upd(mb)

        def per_agent(per=per, b=b):
            for lr in per:
                lr.update(lr.replay.sample(b))

        def grouped(group=group):
            for u in range(AGENTS):
                group.due(u)
            group.flush()

        fns[f"bare@{b}"] = (bare_loop, n)
        fns[f"update_per_agent@{b}"] = (per_agent, n)
        fns[f"update_grouped@{b}"] = (grouped, n)
        fns[f"train_grouped@{b}"] = (_TrainLoop(b, train_steps[b], True, device), 1)
        fns[f"train_per_agent@{b}"] = (_TrainLoop(b, train_steps[b], False, device), 1)
    cfg = DDQNConfig(device=device)
    one, bare1 = DDQN(STATE, ACTIONS, cfg, seed=0), _bare(cfg)
    mb = _batch(rng, cfg.batch_size)
    fns["one_ddqn@1024"] = (lambda: one.update(mb), 10 if quick else 40)
    fns["one_bare@1024"] = (lambda: bare1(mb), 10 if quick else 40)
    fns |= _maddpg_cases(quick, device, rng)
    return _interleaved(fns, rounds) | {"rounds": (rounds, rounds)}


def _maddpg_cases(quick: bool, device: str, rng: np.random.Generator):
    """MADDPG at 8 UAVs, minibatch 128: the updates alone (per agent and stacked, on replays
    of random transitions) and the whole training loop, grouped and per agent."""
    from skycell.agent.config import MADDPGConfig
    from skycell.agent.maddpg import MADDPG
    from skycell.agent.state import maddpg_obs_size

    b, d = 128, maddpg_obs_size(AGENTS)
    cfg = MADDPGConfig(device=device, batch_size=b, learning_starts=b, buffer_size=2 * b)

    def filled() -> list[MADDPG]:
        out = []
        for j in range(AGENTS):
            lr = MADDPG(d, AGENTS, j, cfg, seed=0)
            for v in lr.replay.data.values():
                v[:] = rng.random(v.shape, dtype=np.float32)
            lr.replay.size, lr.replay.pos = cfg.buffer_size, 0
            out.append(lr)
        return out

    per, group = filled(), MaddpgGroup(filled())

    def per_agent():
        for lr in per:
            lr.update(lr.replay.sample(b))

    def grouped():
        for u in range(AGENTS):
            group.due(u)
        group.flush()

    n, steps = (3, 20) if quick else (10, 60)
    return {
        "maddpg_update_per_agent@128": (per_agent, n),
        "maddpg_update_grouped@128": (grouped, n),
        "maddpg_train_grouped@128": (_TrainLoop(b, steps, True, device, "maddpg"), 1),
        "maddpg_train_per_agent@128": (_TrainLoop(b, steps, False, device, "maddpg"), 1),
    }


def run(quick: bool = False, device: str = "cpu") -> str:
    """`device` "cuda" measures the same on a GPU (there wall time is the measure)."""
    t = measure(quick, device)
    rounds = t.pop("rounds")[0]
    pick = 0 if device == "cpu" else 1  # the clock the targets are judged on
    ms = {k: v[pick] * 1e3 for k, v in t.items()}
    wall = {k: v[1] * 1e3 for k, v in t.items()}
    clock = "CPU ms of the measuring thread" if pick == 0 else "wall ms"
    lines = [
        f"## Learner throughput and the training loop (DDQN: 8 agents, 23-128-64-7, RMSprop; "
        f"MADDPG; 1 torch thread, {device})",
        "",
        f"Machine: {platform.processor() or platform.machine()}, torch {torch.__version__}; "
        f"{'quick' if quick else 'full'} run, {rounds} interleaved rounds, medians. "
        "Command: `python -m skycell.tools.bench.learn` (part of `make bench`). Per environment "
        "step of 8 agents. The training-loop rows are the whole `skycell train` loop on "
        "paper-gmm (8 UAVs, 400 users: world, messages encoded and decoded, states, rewards, "
        "replay, epsilon-greedy acting and the gradient steps) once learning has started, "
        "with `--set ddqn.batch_size=B --set ddqn.learning_starts=B`. The bare loop is 8 plain "
        "torch updates (nn.Sequential, autograd, torch's RMSprop) on fixed minibatches, with "
        "no sampling: the reference the targets name.",
        "",
        f"| per environment step, 8 agents ({clock}) | minibatch 128 | minibatch 1024 | "
        "wall ms, 128 | wall ms, 1024 |",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    rows = [
        ("bare per-agent torch loop (updates only, the reference)", "bare"),
        ("updates only: 8 x `DDQN.update` (per-agent path)", "update_per_agent"),
        ("updates only: one `DdqnGroup.flush` (8 agents stacked)", "update_grouped"),
        ("**whole `skycell train` loop, grouped (default)**", "train_grouped"),
        ("whole `skycell train` loop, `--per-agent-updates`", "train_per_agent"),
    ]
    for label, key in rows:
        a, b = f"{key}@128", f"{key}@1024"
        lines.append(f"| {label} | {ms[a]:.2f} | {ms[b]:.2f} | {wall[a]:.2f} | {wall[b]:.2f} |")
    speed128 = ms["bare@128"] / ms["train_grouped@128"]
    over1024 = ms["train_grouped@1024"] / ms["bare@1024"] - 1.0
    wspeed128 = wall["bare@128"] / wall["train_grouped@128"]
    wover1024 = wall["train_grouped@1024"] / wall["bare@1024"] - 1.0
    one = ms["one_ddqn@1024"] / ms["one_bare@1024"] - 1.0
    ok128, ok1024 = speed128 >= 1.5, over1024 <= 0.25
    lines += [
        "",
        f"- Minibatch 128: the whole training loop is **{speed128:.2f}x faster** than the bare "
        f"per-agent updates alone (target >= 1.5x: **{'met' if ok128 else 'not met'}**; "
        f"wall clock {wspeed128:.2f}x); grouped vs per-agent training loop: "
        f"{ms['train_per_agent@128'] / ms['train_grouped@128']:.2f}x.",
        f"- Minibatch 1024: the whole training loop costs **{over1024 * 100:+.0f} %** against "
        f"the bare updates alone (target within +25 %: **{'met' if ok1024 else 'not met'}**; "
        f"wall clock {wover1024 * 100:+.0f} %); grouped vs per-agent training loop: "
        f"{ms['train_per_agent@1024'] / ms['train_grouped@1024']:.2f}x.",
        f"- Updates only, stacked vs the bare loop: "
        f"{ms['bare@128'] / ms['update_grouped@128']:.2f}x at 128, "
        f"{ms['bare@1024'] / ms['update_grouped@1024']:.2f}x at 1024. Everything else in the "
        f"grouped loop (world, messages, states, replay, acting) costs "
        f"{ms['train_grouped@128'] - ms['update_grouped@128']:.2f} ms per step at 128.",
        f"- One agent, minibatch 1024: `DDQN.update` {ms['one_ddqn@1024']:.2f} ms vs bare "
        f"{ms['one_bare@1024']:.2f} ms ({one * 100:+.1f} %).",
        f"- The paper's schedule (250 x 1500 steps, 8 agents, minibatch 1024) at the grouped "
        f"loop's rate: {_hours(t['train_grouped@1024'][pick] * SCHEDULE_STEPS)} in one "
        f"process on one thread (per agent: "
        f"{_hours(t['train_per_agent@1024'][pick] * SCHEDULE_STEPS)}).",
        "",
        f"MADDPG, 8 UAVs (actor {maddpg_sizes()[0]}, critic {maddpg_sizes()[1]}, Adam), "
        f"minibatch 128, per environment step ({clock}; wall ms in brackets):",
        "",
        "| | 8 x `MADDPG.update` / `--per-agent-updates` | one `MaddpgGroup.flush` / grouped "
        "(default) | speed-up |",
        "| --- | ---: | ---: | ---: |",
    ]
    for label, key in (("updates only", "update"), ("whole `skycell train` loop", "train")):
        a, g = f"maddpg_{key}_per_agent@128", f"maddpg_{key}_grouped@128"
        lines.append(
            f"| {label} | {ms[a]:.2f} ({wall[a]:.2f}) | {ms[g]:.2f} ({wall[g]:.2f}) | "
            f"{ms[a] / ms[g]:.2f}x |"
        )
    lines.append("")
    return "\n".join(lines)


def maddpg_sizes() -> tuple[str, str]:
    from skycell.agent.config import MADDPGConfig
    from skycell.agent.maddpg import ACTION_FEATURES
    from skycell.agent.state import maddpg_obs_size

    c, d = MADDPGConfig(), maddpg_obs_size(AGENTS)
    actor = "-".join(map(str, (d, *c.actor_hidden, 2)))
    critic = "-".join(map(str, (AGENTS * (d + ACTION_FEATURES), *c.critic_hidden, 1)))
    return actor, critic


if __name__ == "__main__":
    import sys

    print(run(quick="--quick" in sys.argv, device="cuda" if "--cuda" in sys.argv else "cpu"))
