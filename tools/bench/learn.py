"""Learner throughput: is skycell's DDQN update as fast as bare torch, and what does batching
all agents buy? Prints a Markdown section (also returned by `run`, for tools/bench/__init__.py).

Run: `python -m skycell.tools.bench.learn [--quick] [--cuda]`. Measured side by side in one
process, interleaved rounds, median of rounds, one torch thread (the agents' setting):
1. `DDQN.update` at batch 1024 (23-128-64-7, RMSprop, Double-DQN target) vs a bare torch loop
   written inline doing the same math on the same minibatch;
2. one batched update of 8 agents (`BatchedDDQN`) vs 8 per-agent `DDQN.update` calls;
3. the paper's full schedule (250 episodes x 1500 steps, one update per step, 8 agents)
   projected from each.
"""

from __future__ import annotations

import platform
import statistics
import time

import numpy as np
import torch
from torch import nn

from skycell.agent.batched import BatchedDDQN
from skycell.agent.config import DDQNConfig
from skycell.agent.ddqn import DDQN

STATE, ACTIONS, AGENTS = 23, 7, 8
SCHEDULE_STEPS = 250 * 1500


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


def _sync() -> None:
    if torch.cuda.is_available():
        torch.cuda.synchronize()


def _time(fn, n: int) -> float:
    _sync()
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    _sync()
    return (time.perf_counter() - t0) / n


def _interleaved(fns: dict[str, callable], n: int, rounds: int) -> dict[str, float]:
    for fn in fns.values():  # warm-up
        _time(fn, 3)
    samples = {k: [] for k in fns}
    for _ in range(rounds):
        for k, fn in fns.items():
            samples[k].append(_time(fn, n))
    return {k: statistics.median(v) for k, v in samples.items()}


def _hours(seconds: float) -> str:
    return f"{seconds / 3600:.1f} h" if seconds >= 3600 else f"{seconds / 60:.1f} min"


def run(quick: bool = False, device: str = "cpu") -> str:
    """`device` "cuda" measures the same on a GPU (the batched path is meant for one)."""
    torch.set_num_threads(1)
    cfg = DDQNConfig(device=device)
    rng = np.random.default_rng(0)
    n, rounds = (8, 3) if quick else (40, 7)

    # 1. one agent: skycell vs bare torch, same minibatch
    agent = DDQN(STATE, ACTIONS, cfg, seed=0)
    bare = _bare(cfg)
    b = _batch(rng, cfg.batch_size)
    one = _interleaved({"skycell": lambda: agent.update(b), "bare": lambda: bare(b)}, n, rounds)
    overhead = one["skycell"] / one["bare"] - 1.0

    # 2. 8 agents: batched vs per-agent loop, the same 8 minibatches
    learners = [DDQN(STATE, ACTIONS, cfg, seed=0, agent_id=j) for j in range(AGENTS)]
    batched = BatchedDDQN([DDQN(STATE, ACTIONS, cfg, seed=0, agent_id=j) for j in range(AGENTS)])
    per = [_batch(rng, cfg.batch_size) for _ in range(AGENTS)]
    stacked = {k: np.stack([p[k] for p in per]) for k in per[0]}

    def loop():
        for lr, pb in zip(learners, per, strict=True):
            lr.update(pb)

    multi = _interleaved(
        {"loop": loop, "batched": lambda: batched.update(stacked)}, max(2, n // 4), rounds
    )

    loop_total = multi["loop"] * SCHEDULE_STEPS
    batched_total = multi["batched"] * SCHEDULE_STEPS
    lines = [
        f"## Learner throughput (DDQN, batch 1024, 23-128-64-7, RMSprop, 1 torch thread, {device})",
        "",
        f"Machine: {platform.processor() or platform.machine()}, torch {torch.__version__}, "
        f"{'quick' if quick else 'full'} run ({rounds} interleaved rounds, median).",
        "",
        "| what | ms per update | updates/s |",
        "| --- | ---: | ---: |",
        f"| `DDQN.update`, 1 agent | {one['skycell'] * 1e3:.2f} | {1 / one['skycell']:.0f} |",
        f"| bare torch loop, same math | {one['bare'] * 1e3:.2f} | {1 / one['bare']:.0f} |",
        f"| 8 agents, per-agent loop | {multi['loop'] * 1e3:.2f} | {1 / multi['loop']:.1f} |",
        f"| 8 agents, `BatchedDDQN` | {multi['batched'] * 1e3:.2f} | {1 / multi['batched']:.1f} |",
        "",
        f"skycell vs bare torch: {overhead * 100:+.1f}% "
        f"({'within' if overhead <= 0.10 else 'outside'} the 10% target). "
        f"Batched vs loop: {multi['loop'] / multi['batched']:.2f}x.",
        "",
        f"Paper schedule (250 x 1500 steps, one update per step, 8 agents, updates only): "
        f"per-agent loop {_hours(loop_total)}, batched {_hours(batched_total)} "
        f"(one process, one thread; 8 agent processes on 8 cores run the loop's share each "
        f"in {_hours(loop_total / AGENTS)}).",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    import sys

    print(run(quick="--quick" in sys.argv, device="cuda" if "--cuda" in sys.argv else "cpu"))
