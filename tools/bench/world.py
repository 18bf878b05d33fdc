"""Benchmark of the hub's world: single-run step time, batched throughput, scaling.

`run(quick)` returns a Markdown section (the project's bench report collects it);
`python -m skycell.tools.bench.world [--quick]` prints it. Timings are wall-clock on whatever
machine runs it; other load on the machine shows up in them.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
import tracemalloc

import numpy as np

from skycell.hub.config import UserGroup, WorldConfig
from skycell.hub.world import PHASES, World


def _cfg(uavs: int = 8, users: int = 400, model: str = "a2g") -> WorldConfig:
    half = users // 2
    cfg = WorldConfig(
        users=[
            UserGroup(count=users - half, placement="uniform", mobility="static"),
            UserGroup(count=half, placement="blocks", mobility="gmm"),
        ]
    )
    cfg.uavs.count = uavs
    cfg.channel.model = model
    return cfg


def _actions(R: int, U: int, cfg: WorldConfig, n: int = 16) -> list[np.ndarray]:
    """n sets of (R, U) random discrete action indices, for World.step_discrete (the path of
    the swarm's DDQN agents and the PettingZoo adapter)."""
    rng = np.random.default_rng(0)
    return [rng.integers(0, 7, (R, U)) for _ in range(n)]


SINGLE_TARGET_S = 150e-6  # one run, 8 UAVs x 400 users: a whole World.step
BATCH_TARGET = 25_000  # 2000 runs, 8 x 400: run-steps per second


def _time_steps(
    world: World, acts: list[np.ndarray], steps: int, repeats: int = 1, phases: bool = True
) -> float:
    """Median over `repeats` of the seconds per step, with phase timing off; then one
    profiled pass fills world.timings (per step). Each repeat is the start of a fresh
    episode (reset, one warm-up step, then `steps` timed steps, at most the episode's
    length): a world stepped on past its episode flies its UAVs' batteries flat (about
    7,000 steps with the default battery), and a swarm of dead UAVs is not what a step costs."""
    steps = max(1, min(steps, world.cfg.steps - 1))

    def episode() -> float:
        world.reset()
        world.step_discrete(acts[0])
        t0 = time.perf_counter()
        for t in range(steps):
            world.step_discrete(acts[t % len(acts)])
        return (time.perf_counter() - t0) / steps

    world.profile = False
    per = [episode() for _ in range(repeats)]
    if not phases:
        return float(np.median(per))
    world.profile = True
    world.reset()
    world.step_discrete(acts[0])
    for k in world.timings:
        world.timings[k] = 0.0
    for t in range(steps):
        world.step_discrete(acts[t % len(acts)])
    world.profile = False
    for k in world.timings:
        world.timings[k] /= steps
    return float(np.median(per))


def single_run(steps: int, repeats: int = 5, model: str = "a2g") -> tuple[float, dict]:
    cfg = _cfg(model=model)
    w = World(cfg, [1])
    w.reset()
    dt = _time_steps(w, _actions(1, cfg.uavs.count, cfg, 64), steps, repeats)
    return dt, dict(w.timings)


def batch(R: int, steps: int, repeats: int = 3, model: str = "a2g") -> tuple[float, dict]:
    cfg = _cfg(model=model)
    w = World(cfg, list(range(R)))
    w.reset()
    dt = _time_steps(w, _actions(R, cfg.uavs.count, cfg, 4), steps, repeats)
    return dt, dict(w.timings)


def scale_point(uavs: int, users: int, steps: int) -> tuple[float, float]:
    """(seconds per step, peak traced MiB over a reset and a step) for one run."""
    cfg = _cfg(uavs, users)
    w = World(cfg, [7])
    w.reset()
    dt = _time_steps(w, _actions(1, uavs, cfg, 8), steps, phases=False)
    tracemalloc.start()
    w2 = World(cfg, [7])
    w2.reset()
    w2.step_discrete(_actions(1, uavs, cfg, 1)[0])
    peak = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    return dt, peak


def run(quick: bool = False) -> str:
    single_steps = 300 if quick else 1500  # a paper episode
    R = 2000
    batch_steps = 4 if quick else 20
    scale_steps = 3 if quick else 20
    lines = ["## World step benchmark", ""]
    lines.append(
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"numpy {np.__version__}; default scenario (200 static uniform + 200 GMM block "
        f"users, `a2g` urban channel), random discrete actions. "
        f"{'Quick run: few steps, noisy.' if quick else ''}"
    )
    lines.append("")
    s_dt, s_ph = single_run(single_steps, 3 if quick else 9)
    b_dt, b_ph = batch(R, batch_steps, 2 if quick else 3)

    def verdict(ok: bool) -> str:
        return "**met**" if ok else "**not met**"

    lines += ["| case | per step | run-steps/s | target | |", "| --- | ---: | ---: | ---: | --- |"]
    lines.append(
        f"| 1 run, 8 UAVs x 400 users | {s_dt * 1e6:.0f} us | {1 / s_dt:,.0f} | "
        f"<= {SINGLE_TARGET_S * 1e6:.0f} us | {verdict(s_dt <= SINGLE_TARGET_S)} |"
    )
    lines.append(
        f"| {R} runs, 8 UAVs x 400 users | {b_dt * 1e3:.1f} ms | {R / b_dt:,.0f} | "
        f">= {BATCH_TARGET:,} run-steps/s | {verdict(R / b_dt >= BATCH_TARGET)} |"
    )
    lines += [
        "",
        f"Times are medians over repeats with phase timing off; each repeat is a fresh "
        f"episode (a reset, one warm-up step, then {min(single_steps, 1499)} timed steps for "
        f"the single run, {batch_steps} for the batch), so every UAV is flying, as in the "
        f"paper's 1,500-step episodes. Phase breakdown (time per step, from a separate "
        f"pass with `World.profile = True`, whose clock reads add about 1 us per phase):",
        "",
    ]
    lines += ["| phase | 1 run (us) | 2000 runs (ms) |", "| --- | ---: | ---: |"]
    for p in PHASES:
        lines.append(f"| {p} | {s_ph[p] * 1e6:.1f} | {b_ph[p] * 1e3:.2f} |")
    lines.append(
        f"| rest (arguments, StepInfo) | {max(s_dt - sum(s_ph.values()), 0.0) * 1e6:.1f} | "
        f"{max(b_dt - sum(b_ph.values()), 0.0) * 1e3:.2f} |"
    )
    lines += [
        "",
        "Channel models side by side (the same world and actions, `a2g` and `los` "
        "alternating in one process, medians over the rounds; the targets are for the "
        "default, `a2g`):",
        "",
        "| channel | 1 run, per step | channel phase | 2000 runs, run-steps/s |",
        "| --- | ---: | ---: | ---: |",
    ]
    rounds = 2 if quick else 3
    side: dict[str, list[tuple[float, float, float]]] = {"a2g": [], "los": []}
    for _ in range(rounds):
        for model in side:
            dt1, ph1 = single_run(single_steps, 1 if quick else 3, model)
            dtb, _ = batch(R, batch_steps, 1, model)
            side[model].append((dt1, ph1["channel"], R / dtb))
    for model, vals in side.items():
        a = np.median(np.array(vals), axis=0)
        lines.append(f"| `{model}` | {a[0] * 1e6:.0f} us | {a[1] * 1e6:.1f} us | {a[2]:,.0f} |")
    ratio = np.median([a[0] / b[0] for a, b in zip(side["a2g"], side["los"], strict=True)])
    lines.append("")
    lines.append(f"Single run, `a2g` / `los` per round: median ratio {ratio:.2f}.")
    lines += ["", "Scaling, one run (time per step; peak traced memory of a reset + step):", ""]
    users_list, uav_list = (400, 2000, 10000), (8, 25, 100)
    lines.append("| users \\ UAVs | " + " | ".join(str(u) for u in uav_list) + " |")
    lines.append("| --- |" + " ---: |" * len(uav_list))
    for n in users_list:
        cells = []
        for u in uav_list:
            dt, peak = scale_point(u, n, scale_steps)
            cells.append(f"{dt * 1e3:.2f} ms, {peak:.1f} MiB")
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    lines.append("")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="few steps (< 20 s)")
    print(run(quick=ap.parse_args().quick))


if __name__ == "__main__":
    main()
