"""`skycell simulate`: the world alone, R independent runs in one vectorised batch.

No agents, no messages: the quickest way to see what a scenario does under a fixed policy,
and the path the evaluator's batched runs share. Run r is seeded `seed + r`, so a batch of R
runs is the same as R single runs with those seeds.
"""

from __future__ import annotations

import time
from typing import Literal

import numpy as np

from skycell.hub.world import World
from skycell.tools.learn.evaluate import BatchedRandom, BatchedSpread
from skycell.tools.progress import progress_bar as tqdm  # a bar on a tty, lines in a log
from skycell.tools.scenario import Scenario
from skycell.tools.summary import METRIC_KEYS, mean_ci95


def simulate(
    scenario: Scenario,
    runs: int = 1,
    policy: Literal["random", "hover", "spread"] = "random",
    progress: bool = True,
) -> dict:
    seeds = [scenario.seed + r for r in range(runs)]
    world = World(scenario.world, seeds=seeds)
    U = world.U
    # one generator per (run, UAV), exactly as the agents' random policies seed theirs, so
    # run r here is `skycell up --method random --seed seeds[r]`
    random = BatchedRandom(seeds, U, scenario.agent.maddpg.max_distance)
    # and run r of the spread policy is `skycell up --method spread --seed seeds[r]`
    spread = BatchedSpread(runs, U, scenario.agent) if policy == "spread" else None
    info = world.reset()
    steps = scenario.world.steps
    t0 = time.perf_counter()
    bar = tqdm(total=steps, desc="simulate", unit="step", disable=not progress, leave=False)
    hover = np.zeros((runs, U, 3))
    for _ in range(steps):
        # moves cross the wire as float32 in the swarm (Action.move): round the same way
        if policy == "random":
            moves = random(info.alive).astype(np.float32).astype(np.float64)
        else:
            moves = spread(info) if spread is not None else hover
        info = world.step(moves)
        bar.update(1)
        if bar.n % 50 == 0:
            bar.set_postfix(run_steps_per_s=f"{bar.n * runs / (time.perf_counter() - t0):,.0f}")
    bar.close()
    wall = time.perf_counter() - t0
    per_run = world.episode_summary()
    out: dict = {"runs": runs, "policy": policy, "scenario": scenario.name, "seed": scenario.seed}
    for key in METRIC_KEYS:
        mean, ci = mean_ci95(per_run[key])
        out[key] = mean
        out[f"{key}_ci95"] = ci
    out.update(
        overhead_payload_bits=0,
        overhead_wire_bits=0,
        steps=steps,
        steps_per_second=steps / wall if wall > 0 else float("inf"),
        run_steps_per_second=steps * runs / wall if wall > 0 else float("inf"),
        wall_s=wall,
    )
    return out
