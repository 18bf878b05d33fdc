"""Benchmark: the vectorised evaluator, 2000 runs x 1500 steps of 8 CMAD-DDQN agents.

The paper averages 2000 runs; `skycell eval` runs them as one batch (the world's leading run
axis, all agents' networks in one set of tensor ops). Untrained weights cost the same as
trained ones, so the agents here are fresh. Peak memory is the process's maximum resident
set (ru_maxrss), measured in a child process so earlier sections do not inflate it.
"""

from __future__ import annotations

import json
import subprocess
import sys

CHILD = r"""
import json, resource, sys, time
from skycell.tools import scenario as sc
from skycell.tools.learn.evaluate import evaluate
from skycell.tools.swarm.local_swarm import build_policies
runs, steps, method = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
s = sc.load("paper-gmm", [f"steps={steps}", f"method={method}"])
pols = build_policies(s, s.world.uavs.count, learn=False) if method != "random" else None
t0 = time.perf_counter()
out = evaluate(s, pols, runs=runs, progress=False)
wall = time.perf_counter() - t0
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps({"wall_s": wall, "rss_mib": rss, "rate": out["run_steps_per_second"],
                  "ee": out["energy_efficiency_bits_per_joule"]}))
"""


def _measure(runs: int, steps: int, method: str) -> dict:
    res = subprocess.run(
        [sys.executable, "-c", CHILD, str(runs), str(steps), method],
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(res.stdout.strip().splitlines()[-1])


def run(quick: bool = False) -> str:
    runs, steps = (200, 100) if quick else (2000, 1500)
    rows = []
    for method in ("cmad", "random"):
        m = _measure(runs, steps, method)
        rows.append(
            f"| {method} | {runs} x {steps} | {m['wall_s']:.1f} | {m['rate']:,.0f} | "
            f"{m['rss_mib']:.0f} |"
        )
    return "\n".join(
        [
            "## Vectorised evaluation (`skycell eval`)",
            "",
            f"{runs} runs x {steps} steps of 8 agents over 400 users (paper-gmm), in one batch, "
            "one process. Command: `python -m skycell.tools.bench --only eval`.",
            "",
            "| method | runs x steps | wall (s) | run-steps/s | peak RSS (MiB) |",
            "| --- | --- | ---: | ---: | ---: |",
            *rows,
            "",
        ]
    )


if __name__ == "__main__":
    print(run(quick="--quick" in sys.argv))
