"""What a full `paper` campaign costs: `python -m skycell.tools.bench.campaign_cost`.

Why: docs/CLUSTER.md says how many core-hours (and, with `--device cuda`, GPU-hours) to book
before a campaign is started on a cluster; guessing it wastes either the booking or the
campaign. The numbers come from measured cells, scaled as experiments/schedules.toml does:

1. A training step's CPU time at 8 UAVs and minibatch 128, per method, from the measured
   cells of a committed campaign (default results/study-study: 60 x 500 steps at 8 UAVs,
   greedy evaluations of 10 runs every 10 episodes, 100 final runs of 1,500 steps): the cell's
   cell_wall_s less its evaluations (run-steps at the reference cells' measured rate: a
   reference cell is nothing but its evaluation) and its checkpoints (0.5 s per episode).
2. Minibatch 1,024, the paper's: that step times the ratio a benchmark measured side by side
   (docs/BENCHMARKS.md, Learner throughput: the whole grouped loop 6.40 -> 26.10 ms for
   CMAD-DDQN; MADDPG's grouped flush at 1,024 from tools/bench/gpu_cell.py against its whole
   loop at 128, 24.54 ms). `--ddqn-ratio` and `--maddpg-ratio` replace them.
3. Other fleet sizes: DDQN linear in the UAVs, MADDPG as U^1.7 (its critics see every UAV;
   experiments/schedules.toml); evaluations linear in the UAVs.
4. The paper's schedule: 250 x 1,500 steps, 2,000 final runs and 20 greedy runs every 25
   episodes of 1,500 steps, every cell of experiments/*.toml (tools/experiment/spec.py).

The measured cells ran on a shared 2-core machine (two cells at once beside other sessions),
so these are core-hours of such cores: a quiet core runs 1.5-3x faster (docs/BENCHMARKS.md).
GPU-hours: with `--gpu-step-ms DDQN,MADDPG` (tools/bench/gpu_cell.py's cuda rows, ms of
gradient steps per training step) each learner cell holds one GPU (and one core) for its
training with the GPU's step plus the CPU's rest, and its evaluations on the CPU.
"""

from __future__ import annotations

import argparse
import collections
import csv
import statistics
from pathlib import Path

from skycell.tools.experiment import spec

ROOT = Path(__file__).resolve().parents[2]
DDQN_RATIO = 26.10 / 6.40  # whole grouped loop, minibatch 1024 / 128 (docs/BENCHMARKS.md)
MADDPG_RATIO = (173.0 + 24.54 - 16.97) / 24.54  # gpu_cell flush at 1024 + the rest / loop 128
REST_MS = {"ddqn": 2.9, "maddpg": 24.54 - 16.97}  # the step besides the gradient steps, 128
CHECKPOINT_S = 0.5


def measured(path: Path) -> tuple[dict[str, float], float, int]:
    """({method: CPU ms per training step at 8 UAVs, minibatch 128}, s per evaluation
    run-step at 8 UAVs, cells) from a campaign's cells.csv."""
    with path.open() as f:
        rows = list(csv.DictReader(f))
    sched = spec.load_experiment(rows[0]["experiment"]).schedule(rows[0]["schedule"])
    run_steps = int(rows[0]["eval_steps"])
    refs = [float(r["cell_wall_s"]) for r in rows if r["method"] in spec.REFERENCES]
    per_run_step = statistics.median(refs) / (sched.runs * run_steps)
    marks = sched.episodes // sched.greedy_every + 1
    learner_eval = (sched.runs + sched.greedy_runs * marks) * run_steps * per_run_step
    walls = collections.defaultdict(list)
    for r in rows:
        if r["method"] not in spec.REFERENCES:
            walls[r["method"]].append(float(r["cell_wall_s"]))
    steps = sched.episodes * sched.steps
    step = {
        m: 1000 * (statistics.median(w) - learner_eval - sched.episodes * CHECKPOINT_S) / steps
        for m, w in walls.items()
    }
    return step, per_run_step, len(rows)


def cell_seconds(
    cell: spec.Cell,
    step128: dict[str, float],
    per_run_step: float,
    ratios: dict[str, float],
    gpu_ms: dict[str, float] | None = None,
) -> tuple[float, float]:
    """(core-seconds, GPU-seconds) of one paper cell."""
    u = spec._count(cell)
    marks = cell.episodes // cell.greedy_every + 1
    runs = cell.runs + (cell.greedy_runs * marks if cell.learner else 0)
    evaluation = runs * cell.run_steps * per_run_step * u / 8
    if not cell.learner:
        return evaluation, 0.0
    kind = "maddpg" if cell.method == "maddpg" else "ddqn"
    scale = (u / 8) ** 1.7 if kind == "maddpg" else u / 8
    steps = cell.episodes * cell.steps
    if gpu_ms is None:
        train = steps * step128[cell.method] * ratios[kind] * scale / 1000
        return train + evaluation + cell.episodes * CHECKPOINT_S, 0.0
    # on a GPU: its gradient steps, the rest of the step on the cell's core
    train = steps * (gpu_ms[kind] + REST_MS[kind] * scale) / 1000
    return train + evaluation + cell.episodes * CHECKPOINT_S, train


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", default=str(ROOT / "results" / "study-study" / "cells.csv"))
    ap.add_argument("--schedule", default="paper")
    ap.add_argument("--ddqn-ratio", type=float, default=DDQN_RATIO)
    ap.add_argument("--maddpg-ratio", type=float, default=MADDPG_RATIO)
    ap.add_argument("--gpu-step-ms", default=None, metavar="DDQN,MADDPG")
    args = ap.parse_args(argv)
    step128, per_run_step, n = measured(Path(args.cells))
    ratios = {"ddqn": args.ddqn_ratio, "maddpg": args.maddpg_ratio}
    gpu = None
    if args.gpu_step_ms:
        d, m = (float(x) for x in args.gpu_step_ms.split(","))
        gpu = {"ddqn": d, "maddpg": m}
    print(
        f"From {n} measured cells ({args.cells}): per training step at 8 UAVs, minibatch 128, "
        + ", ".join(f"{m} {v:.1f} ms" for m, v in step128.items())
        + f"; evaluation {per_run_step * 1e6:.0f} us per run-step; x{ratios['ddqn']:.2f} "
        f"(DDQN) and x{ratios['maddpg']:.2f} (MADDPG) for minibatch 1,024.\n"
    )
    print("| experiment | cells | core-hours | GPU-hours | longest cell (h) |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for name in spec.available():
        exp = spec.load_experiment(name)
        try:
            cells = spec.cells(exp, args.schedule)
        except Exception as exc:  # dublin without its CSV
            print(f"| {name} | - | - | - | ({type(exc).__name__}: needs its inputs) |")
            continue
        costs = [cell_seconds(c, step128, per_run_step, ratios, gpu) for c in cells]
        core = sum(c for c, _ in costs) / 3600
        gpu_h = sum(g for _, g in costs) / 3600
        longest = max(c for c, _ in costs) / 3600
        gpu_col = f"{gpu_h:,.0f}" if gpu else "-"
        print(f"| {name} | {len(cells)} | {core:,.0f} | {gpu_col} | {longest:,.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
