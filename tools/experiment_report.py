"""What `skycell experiment` writes once its cells are done: the tables, the figures, the
learning curves and report.md, every one computed from the tidy CSV (cells.csv) read back
from disk, so the report says nothing the table does not.

Uncertainty: within a cell, a metric's mean and 95 % CI are over its evaluation runs
(tools/evaluate.py, normal approximation). Over training seeds (summary.csv), the mean is over
the cells' means and the CI is Student's t over them (with 3 seeds t = 4.30, not 1.96): a
ranking of RL methods is about training runs, not evaluation runs. A method with one cell (a
reference policy, or one seed) keeps its evaluation CI. The claims' gains take the delta
method's CI, treating the two means as independent; EE normalised to CMAD-DDQN divides each
mean and CI by CMAD-DDQN's mean at its point, as the paper's figure does.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

import numpy as np

from skycell.protocol.sizes import telemetry_sizes
from skycell.tools import experiment_spec as spec
from skycell.tools.summary import METRIC_KEYS

LABEL = {"cmad": "CMAD-DDQN", "mad": "MAD-DDQN", "maddpg": "MADDPG", "random": "Random",
         "hover": "Hover", "spread": "Spread"}  # fmt: skip
METRICS = (*METRIC_KEYS, "overhead_bits_per_uav_step", "overhead_wire_bits_per_uav_step")
EE = "energy_efficiency_bits_per_joule"
BITS = "overhead_bits_per_uav_step"
FIGURES = {
    "ee_normalised": ("ee_normalised", "total EE normalised to CMAD-DDQN", "fig-ee-normalised"),
    "ee": (EE, "total energy efficiency (bit/J)", "fig-ee"),
    "coverage": ("coverage_pct", "connected users (%)", "fig-coverage"),
    "energy": ("total_energy_j", "total energy (J)", "fig-energy"),
    "fairness_users": ("fairness_users", "fairness over users (Jain)", "fig-fairness-users"),
    "fairness_load": (
        "fairness_load",
        "fairness of the load over UAVs (Jain)",
        "fig-fairness-load",
    ),
    "bits": (BITS, "bits exchanged per UAV per step (payload)", "fig-bits"),
}
# The paper's claims (Sec. VI): EE of CMAD-DDQN over each baseline, coverage at 8 UAVs.
PAPER_GAIN = {"mad": 15.0, "maddpg": 65.0, "random": 85.0}
PAPER_COVERAGE = (92.0, 95.0)
PAPER_STEPS = 250 * 1500
# Student's t, two-sided 95 %, by degrees of freedom (1..30); beyond, 1.96 + 2.5 / df is
# within 0.003 of it.
T95 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179,
       2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064,
       2.060, 2.056, 2.052, 2.048, 2.045, 2.042)  # fmt: skip


def t95(df: int) -> float:
    if df < 1:
        return math.nan
    return T95[df - 1] if df <= len(T95) else 1.96 + 2.5 / df


def overhead_bound(cell: spec.Cell, scenario) -> float:
    """The paper's bound per UAV per step, (U - 1) E, with E the largest message this run can
    send (the widest sender id, step and score; MADDPG's action and free-score fields):
    U = 1 + min(K, UAVs - 1) for CMAD-DDQN, the fleet for MADDPG, 0 for methods that send
    nothing (docs/MODEL.md, Control overhead)."""
    u = scenario.world.uavs.count
    n = scenario.world.n_users
    if cell.method == "cmad":
        peers = min(scenario.world.comms.max_neighbours, u - 1)
        e = telemetry_sizes(u - 1, 0, cell.steps, n)
    elif cell.method == "maddpg":
        peers = u - 1
        e = telemetry_sizes(u - 1, 0, cell.steps, n, n_last_action=2, score_free=n)
    else:
        return 0.0
    return float(peers * 8 * int(e))


def tidy_rows(
    exp: spec.Experiment, cells: list[spec.Cell], results: list[dict[str, Any]]
) -> list[dict[str, Any]]:
    """One row per cell: its point (and axis values), method, training seed, every metric's
    mean and CI over its evaluation runs, the runs and their seeds, the budget, the commit."""
    rows = []
    for cell, res in zip(cells, results, strict=True):
        scenario = cell.load()
        row: dict[str, Any] = {"experiment": exp.name, "point": cell.point}
        row.update({a.name: cell.coords[a.name] for a in exp.axes})
        row.update(method=cell.method, seed=cell.seed, uavs=res["agents"])
        for key in METRICS:
            row[key] = res[key]
            row[f"{key}_ci95"] = res.get(f"{key}_ci95", 0.0)
        row["overhead_bound_bits_per_uav_step"] = overhead_bound(cell, scenario)
        row.update(
            runs=res["runs"],
            eval_seed_first=res["eval_seeds"][0],
            eval_seed_last=res["eval_seeds"][1],
            train_seed=scenario.seed if cell.learner else "",
            episodes=cell.episodes if cell.learner else 0,
            steps=cell.steps,
            eval_steps=cell.run_steps,
            schedule=cell.schedule,
            commit=res["commit"],
            cell_wall_s=round(res["cell_wall_s"], 2),
        )
        prov = res.get("provenance", {})  # where it ran: these columns only may differ
        row.update({k: prov.get(k, "") for k in ("cpu", "node", "python", "torch", "device")})
        rows.append(row)
    return rows


def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    tmp = path.with_suffix(".tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    tmp.replace(path)


TEXT_COLUMNS = {"experiment", "point", "method", "schedule", "commit", "ci_over", "cpu", "node",
                "python", "torch", "device"}  # fmt: skip


def read_csv(path: Path, text: tuple[str, ...] = ()) -> list[dict[str, Any]]:
    """Rows with numbers as numbers, except the columns that are labels (`TEXT_COLUMNS`,
    `text`: a point "8" or a commit of digits stays a string)."""
    keep = TEXT_COLUMNS | set(text)
    with path.open() as f:
        return [{k: v if k in keep else _num(v) for k, v in r.items()} for r in csv.DictReader(f)]


def _num(text: str) -> Any:
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def aggregate(rows: list[dict[str, Any]], axes: list[str]) -> list[dict[str, Any]]:
    """One row per (point, method) over its training seeds (module docstring)."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((str(r["point"]), str(r["method"])), []).append(r)
    out = []
    for (point, method), rs in groups.items():
        agg: dict[str, Any] = {"point": point, **{a: rs[0][a] for a in axes}}
        agg.update(method=method, uavs=rs[0]["uavs"], seeds=len(rs))
        agg["ci_over"] = "training seeds" if len(rs) > 1 else "evaluation runs"
        for key in METRICS:
            x = np.array([float(r[key]) for r in rs])
            eval_ci = float(np.mean([float(r[f"{key}_ci95"]) for r in rs]))
            agg[key] = float(x.mean())
            if len(rs) > 1:
                agg[f"{key}_ci95"] = float(t95(len(rs) - 1) * x.std(ddof=1) / math.sqrt(len(rs)))
            else:
                agg[f"{key}_ci95"] = eval_ci
            agg[f"{key}_eval_ci95"] = eval_ci
        agg["overhead_bound_bits_per_uav_step"] = max(
            float(r["overhead_bound_bits_per_uav_step"]) for r in rs
        )
        agg["runs"] = int(rs[0]["runs"])
        out.append(agg)
    for agg in out:
        ref = next((a for a in out if a["point"] == agg["point"] and a["method"] == "cmad"), None)
        # as the paper plots it: every mean and CI divided by CMAD-DDQN's mean at the point
        base = ref[EE] if ref is not None and ref[EE] else math.nan
        agg["ee_normalised"] = agg[EE] / base
        agg["ee_normalised_ci95"] = agg[f"{EE}_ci95"] / base
    return out


def ratio(a: dict[str, Any], b: dict[str, Any], key: str) -> tuple[float, float]:
    """a[key] / b[key] and its 95 % CI half-width (delta method, independent means)."""
    ma, mb = float(a[key]), float(b[key])
    if mb == 0 or ma == 0:
        return (ma / mb if mb else math.nan), math.nan
    r = ma / mb
    rel = math.hypot(float(a[f"{key}_ci95"]) / ma, float(b[f"{key}_ci95"]) / mb)
    return r, abs(r) * rel


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _series(exp: spec.Experiment, agg: list[dict[str, Any]]):
    """x-axis: the experiment's last axis; one series per method and value of the others."""
    x_axis = exp.axes[-1]
    others = [a.name for a in exp.axes[:-1]]
    xs = [v for v in x_axis.values if any(str(r[x_axis.name]) == str(v) for r in agg)]
    series: dict[str, list[dict[str, Any] | None]] = {}
    for r in agg:
        label = " ".join([LABEL.get(r["method"], r["method"]), *(str(r[o]) for o in others)])
        series.setdefault(label, [None] * len(xs))
    for r in agg:
        label = " ".join([LABEL.get(r["method"], r["method"]), *(str(r[o]) for o in others)])
        series[label][[str(v) for v in xs].index(str(r[x_axis.name]))] = r
    return x_axis, xs, series


def plot_figures(exp: spec.Experiment, agg: list[dict[str, Any]], out: Path) -> list[Path]:
    """The paper's bar charts: one group per x value, one bar per series, 95 % CI whiskers;
    the bits figure marks each bar's bound (tidy CSV: overhead_bound_bits_per_uav_step)."""
    plt = _plt()
    x_axis, xs, series = _series(exp, agg)
    x = np.arange(len(xs))
    width = 0.8 / max(len(series), 1)
    paths = []
    for name in exp.figures:
        if name == "curves":
            continue
        key, ylabel, stem = FIGURES[name]
        fig, ax = plt.subplots(figsize=(7.5, 4.2), constrained_layout=True)
        for k, (label, cells) in enumerate(series.items()):
            pos = x + (k - (len(series) - 1) / 2) * width
            y = [c[key] if c else np.nan for c in cells]
            err = [c[f"{key}_ci95"] if c else 0.0 for c in cells]
            ax.bar(pos, y, width, yerr=np.nan_to_num(err), capsize=2, label=label)
            if name == "bits":
                bound = [c["overhead_bound_bits_per_uav_step"] if c else np.nan for c in cells]
                ax.scatter(pos, bound, marker="_", s=120, color="k", zorder=3)
        if name == "bits":
            ax.scatter([], [], marker="_", s=120, color="k", label="bound (U - 1) E")
        if name == "ee_normalised":
            ax.axhline(1.0, color="k", lw=0.8, alpha=0.5)
        ax.set_xticks(x, [str(v) for v in xs])
        ax.set_xlabel(x_axis.label or x_axis.name)
        ax.set_ylabel(ylabel)
        ax.set_title(f"{exp.name}: {ylabel}", fontsize=10)
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
        path = out / f"{stem}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def moving_average(y: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over the last `window` values (fewer at the start)."""
    c = np.cumsum(np.insert(y.astype(np.float64), 0, 0.0))
    i = np.arange(1, len(y) + 1)
    lo = np.maximum(i - window, 0)
    return (c[i] - c[lo]) / (i - lo)


def _band(stack: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    m = stack.mean(axis=0)
    if stack.shape[0] < 2:
        return m, np.zeros_like(m)
    return m, t95(stack.shape[0] - 1) * stack.std(axis=0, ddof=1) / math.sqrt(stack.shape[0])


def curves(out: Path, cells: list[spec.Cell], point: str) -> dict[str, dict[str, Any]]:
    """Per learner at `point`: training episodes' values (moving average, mean and CI band
    over training seeds) and the greedy evaluations (mean and CI over seeds)."""
    found: dict[str, dict[str, Any]] = {}
    for method in spec.LEARNERS:
        mine = [c for c in cells if c.point == point and c.method == method]
        if not mine:
            continue
        train = [read_csv(out / c.folder / "curves.csv") for c in mine]
        greedy = [read_csv(out / c.folder / "greedy.csv") for c in mine]
        n_ep = min(len(t) for t in train)
        n_gr = min(len(g) for g in greedy)
        window = max(1, n_ep // 10)
        entry: dict[str, Any] = {"seeds": len(mine), "window": window}
        entry["episode"] = np.arange(1, n_ep + 1)  # episodes trained when the episode ended
        entry["greedy_episode"] = np.array(
            [g[i]["episode"] for g in greedy[:1] for i in range(n_gr)]
        )
        for key in (EE, "coverage_pct"):
            ma = np.stack(
                [moving_average(np.array([r[key] for r in t[:n_ep]]), window) for t in train]
            )
            entry[key] = _band(ma)
            gr = np.stack([np.array([g[i][key] for i in range(n_gr)]) for g in greedy])
            entry[f"greedy_{key}"] = _band(gr)
        found[method] = entry
    return found


def plot_curves(exp: spec.Experiment, out: Path, cells: list[spec.Cell]) -> list[Path]:
    """The paper's Fig. 4 per point: EE and connected users against training episode."""
    plt = _plt()
    paths = []
    (out / "curves").mkdir(exist_ok=True)
    for point in dict.fromkeys(c.point for c in cells if c.learner):
        data = curves(out, cells, point)
        fig, axes = plt.subplots(1, 2, figsize=(12, 4.2), constrained_layout=True)
        for ax, key, ylabel in (
            (axes[0], EE, "total energy efficiency (bit/J)"),
            (axes[1], "coverage_pct", "connected users (%)"),
        ):
            for k, (method, d) in enumerate(data.items()):
                color = f"C{k}"
                m, ci = d[key]
                ax.plot(d["episode"], m, color=color, label=f"{LABEL[method]} training "
                        f"(moving average of {d['window']}, {d['seeds']} seeds)")  # fmt: skip
                ax.fill_between(d["episode"], m - ci, m + ci, color=color, alpha=0.2, lw=0)
                gm, gci = d[f"greedy_{key}"]
                ax.errorbar(d["greedy_episode"], gm, yerr=gci, fmt="o--", color=color, ms=4,
                            capsize=2, lw=0.8, label=f"{LABEL[method]} greedy")  # fmt: skip
            ax.set_xlabel("episodes trained")
            ax.set_ylabel(ylabel)
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=7)
        fig.suptitle(f"{exp.name} at {point}: learning curves (bands: 95 % CI over seeds)")
        path = out / "curves" / f"{point}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        paths.append(path)
    return paths
