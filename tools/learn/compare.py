"""`skycell compare`: every shipped method beside the reference policies random, hover and
spread, on the same seeded runs.

One command answers "what do the shipped agents buy?": each shipped checkpoint that fits the
scenario (agent/shipped.py) and the three reference policies (docs/MODEL.md, Reference
policies: the floors a learner has to clear) are evaluated greedily on the very same
R seeded runs (tools/learn/evaluate.py: run r is seeded EVAL_SEED + r for every method, so the
comparison is paired), and the table gives each metric with its 95 % CI and the energy
efficiency relative to CMAD-DDQN as the paper's Fig. 5 plots it. `--png` draws the table.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from skycell.agent import shipped
from skycell.agent.checkpoint import load_checkpoint
from skycell.agent.methods import LEARNERS
from skycell.tools.learn.evaluate import evaluate

ORDER = ("cmad", "mad", "maddpg", "random", "hover", "spread")
LABEL = {"cmad": "CMAD-DDQN", "mad": "MAD-DDQN", "maddpg": "MADDPG", "random": "random",
         "hover": "hover", "spread": "spread"}  # fmt: skip
COLUMNS = (
    ("energy_efficiency_bits_per_joule", "EE (bit/J)", "{:,.0f}"),
    ("coverage_pct", "coverage (%)", "{:.1f}"),
    ("total_energy_j", "energy (kJ)", "{:,.0f}"),
    ("fairness_users", "fairness users", "{:.3f}"),
    ("fairness_load", "fairness load", "{:.3f}"),
    ("overhead_bits_per_uav_step", "bits/UAV/step", "{:,.0f}"),
)


def compare(
    scenario: Any, runs: int = 50, seed: int | None = None, progress: bool = True
) -> list[dict[str, Any]]:
    """One evaluation per method: the shipped ones that fit `scenario`, then random, hover
    and spread, all on the runs seeded `seed + r`."""
    from skycell.tools import scenario as sc

    rows = []
    for method in ORDER:
        s = sc.load(data=scenario.to_dict(), overrides=[f"method={method}"])
        policies = None
        if method in LEARNERS:
            found, why = shipped.find(method, s.to_dict(), s.world.model_fingerprint())
            if found is None:
                if progress:
                    print(f"compare: {why}: left out", file=sys.stderr)
                continue
            policies = load_checkpoint(found.path, expect_method=method).policies(s.agent)
        ev = evaluate(s, policies, runs=runs, seed=seed, progress=progress)
        rows.append(ev)
        seed = ev["seed"]  # the same runs for every method
    return rows


def table(rows: list[dict[str, Any]]) -> str:
    """Markdown: one row per method, mean ± 95 % CI, EE relative to CMAD-DDQN."""
    ref = next((r for r in rows if r["method"] == "cmad"), None)
    head = ["method", *[c[1] for c in COLUMNS]] + (["EE vs CMAD-DDQN"] if ref else [])
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for r in rows:
        cells = [LABEL.get(r["method"], r["method"])]
        for key, _, fmt in COLUMNS:
            scale = 1e-3 if key == "total_energy_j" else 1.0
            ci = r.get(f"{key}_ci95", 0.0) or 0.0
            cells.append(f"{fmt.format(r[key] * scale)} ± {fmt.format(ci * scale)}")
        if ref:
            ee, ee0 = r["energy_efficiency_bits_per_joule"], ref["energy_efficiency_bits_per_joule"]
            cells.append(f"{100 * (ee / ee0 - 1):+.1f} %")
        lines.append("| " + " | ".join(cells) + " |")
    runs = rows[0]["runs"] if rows else 0
    seed = rows[0]["seed"] if rows else 0
    lines.append("")
    lines.append(f"{runs} runs of {rows[0]['steps'] if rows else 0} steps, seeded {seed} + r, "
                 "the same for every method; ± is the 95 % CI over runs.")  # fmt: skip
    return "\n".join(lines)


def plot(rows: list[dict[str, Any]], path: str | Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(COLUMNS), figsize=(3.2 * len(COLUMNS), 3.6),
                             constrained_layout=True)  # fmt: skip
    names = [LABEL.get(r["method"], r["method"]) for r in rows]
    # the learners in blue, the reference policies (the floors) in grey
    colors = ["tab:blue" if r["method"] in LEARNERS else "tab:gray" for r in rows]
    for ax, (key, label, _) in zip(axes, COLUMNS, strict=True):
        scale = 1e-3 if key == "total_energy_j" else 1.0  # kJ, as the table
        vals = [r[key] * scale for r in rows]
        errs = [(r.get(f"{key}_ci95", 0.0) or 0.0) * scale for r in rows]
        ax.bar(range(len(rows)), vals, yerr=errs, capsize=3, color=colors)
        ax.set_xticks(range(len(rows)), names, rotation=45, ha="right")
        ax.set_title(label, fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def cmd_compare(args: Any) -> int:
    from skycell.tools.args import load_scenario, reward_flag_overrides
    from skycell.tools.summary import write_json

    reward_flag_overrides(args)
    scenario = load_scenario(args)
    rows = compare(scenario, args.runs, args.eval_seed, progress=not args.quiet)
    reward = scenario.agent.reward
    print(f"compare on {scenario.name}, {scenario.world.uavs.count} UAVs, reward {reward!r}:\n")
    print(table(rows))
    if args.png:
        plot(rows, args.png, f"{scenario.name}: shipped agents ({reward}) vs reference policies")
        print(f"\nplot: {args.png}")
    write_json(args.summary_json, {"scenario": scenario.name, "reward": reward, "rows": rows})
    return 0


def register(sub: Any) -> None:
    from skycell.tools.args import add_reward_flag, runs_int, scenario_args

    p = sub.add_parser(
        "compare",
        help="the shipped agents beside random, hover and spread on the same seeded runs",
    )
    scenario_args(p)
    add_reward_flag(p, "which shipped set to compare")
    p.add_argument("--runs", type=runs_int, default=50, help="evaluation runs (default 50)")
    p.add_argument(
        "--eval-seed",
        type=int,
        default=None,
        help="run r is seeded EVAL_SEED + r (default: scenario seed + 1000000)",
    )
    p.add_argument("--png", default=None, metavar="OUT.png", help="also draw the comparison")
    p.set_defaults(func=cmd_compare)
