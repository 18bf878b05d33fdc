"""`skycell experiment`: the paper's comparison figures, trained and evaluated end to end.

Two sweeps, as in the paper's Sec. VI:
- `uavs`: number of UAVs (Fig. 5: total EE, connected users, total energy, fairness; Fig. 6:
  bits exchanged) on one scenario;
- `mobility`: the user mobility model (Fig. 7: EE and connected users), over the scenarios
  paper-static, paper-rw, paper-rwp and paper-gmm.

For each point and each method the learners are trained (`skycell train`, one folder per
point: rerunning resumes, and finished points are skipped) and every method is evaluated over
the same R seeded runs (`skycell eval`). Results land in `OUT/results.csv`, one row per
(point, method) with mean and 95% CI of every metric and EE normalised to CMAD-DDQN's mean as
the paper plots it, and in one PNG per figure.

The paper trains 250 episodes of 1500 steps and evaluates 2000 runs; the defaults here are far
smaller so that a sweep finishes in minutes on a laptop: pass `--episodes 250 --steps 1500
--runs 2000` for the paper's budget (hours of CPU per trained point, docs/BENCHMARKS.md).
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from skycell.agent.checkpoint import load_checkpoint
from skycell.protocol.config import ConfigError
from skycell.tools import scenario as sc
from skycell.tools.evaluate import evaluate
from skycell.tools.train import train

METHODS = ("cmad", "mad", "maddpg", "random")
LEARNERS = ("cmad", "mad", "maddpg")
MOBILITY = {"static": "paper-static", "rw": "paper-rw", "rwp": "paper-rwp", "gmm": "paper-gmm"}
LABEL = {"cmad": "CMAD-DDQN", "mad": "MAD-DDQN", "maddpg": "MADDPG", "random": "Random"}
METRICS = (
    ("energy_efficiency_bits_per_joule", "total energy efficiency (bit/J)"),
    ("coverage_pct", "connected users (%)"),
    ("total_energy_j", "total energy (J)"),
    ("fairness_users", "fairness (Jain over users)"),
    ("overhead_bits_per_uav_step", "bits exchanged per UAV per step"),
)


@dataclass
class Point:
    """One x-value of a sweep: its label and the scenario overrides that make it."""

    label: str
    scenario: str
    overrides: list[str]


def sweep_points(sweep: str, values: list[str], scenario: str) -> list[Point]:
    if sweep == "uavs":
        return [Point(v, scenario, [f"uavs.count={int(v)}"]) for v in values]
    if sweep == "mobility":
        unknown = [v for v in values if v not in MOBILITY]
        if unknown:
            raise ConfigError("--values", unknown, "mobility models are " + ", ".join(MOBILITY))
        return [Point(v, MOBILITY[v], []) for v in values]
    raise ConfigError("--sweep", sweep, "one of: uavs, mobility")


def run_experiment(
    sweep: str,
    values: list[str],
    out: str | Path,
    scenario: str = "paper-gmm",
    methods: tuple[str, ...] = METHODS,
    overrides: tuple[str, ...] = (),
    runs: int = 100,
    progress: bool = True,
) -> list[dict[str, Any]]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    bad = [m for m in methods if m not in METHODS]
    if bad:
        raise ConfigError("--methods", bad, "allowed: " + ", ".join(METHODS))
    rows: list[dict[str, Any]] = []
    points = sweep_points(sweep, values, scenario)
    t0 = time.perf_counter()
    for i, point in enumerate(points):
        for method in methods:
            folder = out / f"{sweep}-{point.label}" / method
            done = folder / "eval.json"
            s = sc.load(point.scenario, [*overrides, *point.overrides, f"method={method}"])
            if done.is_file():
                result = json.loads(done.read_text())
            else:
                policies = None
                if method in LEARNERS:
                    train(s, folder, progress=progress, command=f"skycell experiment {sweep}")
                    ck = load_checkpoint(
                        folder / "checkpoint", world_model=s.world.model_fingerprint()
                    )
                    policies = ck.policies(s.agent)
                result = evaluate(s, policies, runs=runs, progress=progress)
                folder.mkdir(parents=True, exist_ok=True)
                done.write_text(json.dumps(result, indent=1) + "\n")
            row = {"sweep": sweep, "point": point.label, "method": method}
            for key, _ in METRICS:
                row[key] = result[key]
                row[f"{key}_ci95"] = result.get(f"{key}_ci95", 0.0)
            rows.append(row)
            if progress:
                el = time.perf_counter() - t0
                print(
                    f"experiment: {sweep}={point.label} {method}: EE "
                    f"{row['energy_efficiency_bits_per_joule']:,.0f} bit/J, coverage "
                    f"{row['coverage_pct']:.2f} % ({i + 1}/{len(points)} points, {el:.0f} s)",
                    flush=True,
                )
    normalise(rows)
    write_csv(out / "results.csv", rows)
    plot(rows, out, sweep)
    return rows


def normalise(rows: list[dict[str, Any]]) -> None:
    """EE relative to CMAD-DDQN's mean at the same point (the paper's Fig. 5a, 7a)."""
    ref = {r["point"]: r["energy_efficiency_bits_per_joule"] for r in rows if r["method"] == "cmad"}
    for r in rows:
        base = ref.get(r["point"])
        r["ee_normalised"] = r["energy_efficiency_bits_per_joule"] / base if base else float("nan")


def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def plot(rows: list[dict[str, Any]], out: Path, sweep: str) -> list[Path]:
    """Grouped bars (one group per point, one bar per method, 95% CI whiskers)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = list(dict.fromkeys(r["point"] for r in rows))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    x = np.arange(len(points))
    width = 0.8 / max(len(methods), 1)
    xlabel = "number of UAVs" if sweep == "uavs" else "user mobility model"
    paths = []
    panels = [("ee_normalised", "EE normalised to CMAD-DDQN"), *METRICS]
    for key, label in panels:
        fig, ax = plt.subplots(figsize=(7, 4), constrained_layout=True)
        for k, m in enumerate(methods):
            vals = [next(r for r in rows if r["point"] == p and r["method"] == m) for p in points]
            y = [v[key] for v in vals]
            err = [v.get(f"{key}_ci95", 0.0) for v in vals]
            ax.bar(
                x + (k - (len(methods) - 1) / 2) * width,
                y,
                width,
                yerr=err,
                capsize=2,
                label=LABEL.get(m, m),
            )
        ax.set_xticks(x, points)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(label)
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=8)
        path = out / f"{sweep}-{key}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def register(sub) -> None:
    p = sub.add_parser(
        "experiment",
        help="the paper's comparison figures: train and evaluate every method over a sweep",
    )
    p.add_argument("--sweep", choices=["uavs", "mobility"], default="uavs")
    p.add_argument(
        "--values",
        default=None,
        help="comma-separated points (default: 2,4,6,8,10,12 or static,rw,rwp,gmm)",
    )
    p.add_argument("--methods", default=",".join(METHODS))
    p.add_argument("--scenario", default="paper-gmm", help="for the uavs sweep")
    p.add_argument("--episodes", type=int, default=20, help="training episodes per point")
    p.add_argument("--steps", type=int, default=200, help="steps per episode")
    p.add_argument("--runs", type=int, default=100, help="evaluation runs per point")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--out", default="runs/experiment")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_cmd)


def _cmd(args) -> int:
    default = "2,4,6,8,10,12" if args.sweep == "uavs" else "static,rw,rwp,gmm"
    values = [v.strip() for v in (args.values or default).split(",") if v.strip()]
    overrides = [f"episodes={args.episodes}", f"steps={args.steps}", *args.overrides]
    rows = run_experiment(
        args.sweep,
        values,
        args.out,
        scenario=args.scenario,
        methods=tuple(m.strip() for m in args.methods.split(",")),
        overrides=tuple(overrides),
        runs=args.runs,
        progress=not args.quiet,
    )
    print(f"experiment: {len(rows)} rows in {args.out}/results.csv, figures in {args.out}/")
    return 0
