"""What `skycell experiment` writes once its cells are done: the tables, the figures, the
learning curves and report.md, every one computed from the tidy CSV (cells.csv) read back
from disk, with the reference policies' run-by-run values from their eval.json, so the report
says nothing the files do not.

Uncertainty: within a cell (cells.csv, one row per cell and so per training seed), a metric's
mean and 95 % CI are over its evaluation runs (tools/learn/evaluate.py, normal approximation). Over
training seeds (summary.csv): the mean, the interquartile mean and a 95 % bootstrap interval
over the seeds, the number of seeds finished, what the interval is over and how it was made;
a reference policy's interval is over its evaluation runs, and a learner with fewer than 5
finished seeds has none (tools/experiment/stats.py). EE normalised to CMAD-DDQN is each
method's paired ratio to CMAD-DDQN at its point, with that ratio's interval, so it carries
CMAD-DDQN's own spread; CMAD-DDQN's row carries its own interval divided by its mean.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from skycell.protocol import atomic
from skycell.protocol.sizes import telemetry_sizes
from skycell.tools.experiment import spec, stats
from skycell.tools.summary import METRIC_KEYS

LABEL = stats.LABELS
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
        src = res.get("reused_from")  # computed by another campaign (tools/experiment/reuse.py)
        row["reused_from"] = f"{src['experiment']}/{src['cell']}" if src else ""
        rows.append(row)
    return rows


def _rounded(v: Any, digits: int) -> Any:
    return float(f"{v:.{digits}g}") if isinstance(v, float) and math.isfinite(v) else v


def write_csv(path: Path, rows: list[dict[str, Any]], digits: int | None = None) -> None:
    """`digits`: floats to that many significant digits. summary.csv is written so (12): its
    bootstrap bounds come from sums whose last bit depends on the CPU's numpy kernels
    (results/README.md), and a committed table must rebuild to the byte on any machine
    (tests/test_results_committed.py). cells.csv is not rounded: the report's bootstrap reads
    it back, and BCa's bias correction counts resamples below the estimate, so a resample that
    ties the estimate exactly would move a bound."""
    with atomic.atomic_path(path) as tmp, tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        if digits is None:
            w.writerows(rows)
        else:
            w.writerows({k: _rounded(v, digits) for k, v in row.items()} for row in rows)


TEXT_COLUMNS = {"experiment", "point", "method", "schedule", "commit", "ci_over", "cpu", "node",
                "python", "torch", "device", "reused_from"}  # fmt: skip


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


def groups(
    rows: list[dict[str, Any]], per_run: Mapping[tuple[str, str, int], Mapping[str, Any]]
) -> dict[tuple[str, str], stats.Group]:
    """(point, method) -> its cells by training seed, and a reference's values run by run
    (`per_run`: eval.json's, by (point, method, seed))."""
    out: dict[tuple[str, str], stats.Group] = {}
    for r in rows:
        point, method, seed = str(r["point"]), str(r["method"]), int(r["seed"])
        g = out.setdefault(
            (point, method), stats.Group(point, method, method in spec.LEARNERS, {}, {})
        )
        g.seeds[seed] = {k: float(r[k]) for k in (*METRICS, *(f"{m}_ci95" for m in METRICS))}
        if not g.learner:
            runs = per_run.get((point, method, seed), {})
            g.runs = {k: [float(v) for v in vs] for k, vs in runs.items()}
    return out


def _over(iv: stats.Interval, g: stats.Group) -> str:
    if iv.has:
        return iv.over
    if g.learner:
        n = len(g.seeds)
        return f"none: {n} training seed{'' if n == 1 else 's'}"
    return f"none: {iv.why}"


def aggregate(
    rows: list[dict[str, Any]], axes: list[str], grp: dict[tuple[str, str], stats.Group]
) -> list[dict[str, Any]]:
    """One row per (point, method): seeds finished, and per metric the mean, IQM and 95 %
    interval (module docstring; tools/experiment/stats.py)."""
    first: dict[tuple[str, str], dict[str, Any]] = {}
    wall: dict[tuple[str, str], float] = {}
    for r in rows:
        k = (str(r["point"]), str(r["method"]))
        first.setdefault(k, r)
        wall[k] = wall.get(k, 0.0) + float(r["cell_wall_s"])
    out = []
    for (point, method), g in grp.items():
        r0 = first[point, method]
        agg: dict[str, Any] = {"point": point, **{a: r0[a] for a in axes}}
        agg.update(method=method, uavs=r0["uavs"], seeds=len(g.seeds))
        ivs = {key: g.interval(key) for key in METRICS}
        agg["interval_over"] = _over(ivs[EE], g)
        used = sorted({iv.method for iv in ivs.values() if iv.has})
        agg["interval_method"] = "+".join(used) if used else "none"
        for key, iv in ivs.items():
            vals = g.runs.get(key) if not g.learner and key in g.runs else g.values(key)
            agg[key] = iv.value
            agg[f"{key}_iqm"] = stats.iqm(vals)
            agg[f"{key}_lo"], agg[f"{key}_hi"] = iv.lo, iv.hi
        agg["overhead_bound_bits_per_uav_step"] = max(
            float(r["overhead_bound_bits_per_uav_step"]) for r in rows
            if (str(r["point"]), str(r["method"])) == (point, method)
        )  # fmt: skip
        agg["runs"] = int(r0["runs"])
        agg["cell_wall_s"] = round(wall[point, method], 2)
        cmad = grp.get((point, "cmad"))
        if cmad is None:
            norm = stats.Interval(math.nan)
        elif method == "cmad":  # its own spread, relative to its mean
            m = ivs[EE].value
            norm = stats.Interval(1.0, ivs[EE].lo / m, ivs[EE].hi / m)
        else:
            norm = stats.compare(g, cmad, EE)
        agg["ee_normalised"] = norm.value
        agg["ee_normalised_lo"], agg["ee_normalised_hi"] = norm.lo, norm.hi
        out.append(agg)
    return out


def errors(rows: list[dict[str, Any] | None], key: str) -> np.ndarray:
    """Matplotlib's asymmetric error bars (2 x n) from the rows' interval bounds; NaN (no
    whisker, not a zero-length one that reads as a certain value) without."""
    m = np.array([r[key] if r else np.nan for r in rows], dtype=np.float64)
    lo = np.array([r[f"{key}_lo"] if r else np.nan for r in rows], dtype=np.float64)
    hi = np.array([r[f"{key}_hi"] if r else np.nan for r in rows], dtype=np.float64)
    return np.stack([m - lo, hi - m])


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _series(exp: spec.Experiment, agg: list[dict[str, Any]]):
    """x-axis: the experiment's last axis that is not a reward axis (the last axis if all
    are); one series per method and value of the others, so one per (method, reward set). A
    reference policy ignores the reward: its cells at two reward sets are the same runs of the
    same policy, so it is one series (the first reward set's)."""
    plain = [a for a in exp.axes if not a.reward]
    x_axis = plain[-1] if plain else exp.axes[-1]
    others = [a for a in exp.axes if a is not x_axis]
    xs = [v for v in x_axis.values if any(str(r[x_axis.name]) == str(v) for r in agg)]
    series: dict[str, list[dict[str, Any] | None]] = {}
    for r in agg:
        ref = r["method"] in spec.REFERENCES
        parts = [str(r[o.name]) for o in others if not (ref and o.reward)]
        label = " ".join([LABEL.get(r["method"], r["method"]), *parts])
        row = series.setdefault(label, [None] * len(xs))
        i = [str(v) for v in xs].index(str(r[x_axis.name]))
        if row[i] is None:
            row[i] = r
    return x_axis, xs, series


def _seed_values(rows: list[dict[str, Any]], cell: dict[str, Any] | None, key: str) -> list:
    """A learner's per-seed values at an aggregate's point, where it has no interval (below
    5 seeds the seeds themselves are the evidence, not a bar's whisker); none for a ratio
    that cells.csv does not hold (EE normalised)."""
    if (
        cell is None
        or cell["method"] in spec.REFERENCES
        or np.isfinite(cell.get(f"{key}_lo", np.nan))
    ):
        return []
    at = (cell["point"], cell["method"])
    return [r[key] for r in rows if (r["point"], r["method"]) == at and key in r]


def plot_figures(
    exp: spec.Experiment,
    agg: list[dict[str, Any]],
    out: Path,
    rows: list[dict[str, Any]] | None = None,
) -> list[Path]:
    """The paper's bar charts: one group per x value, one bar per series, 95 % interval
    whiskers (summary.csv's bounds); a learner without an interval (fewer than 5 seeds) has
    its training seeds drawn as dots instead (cells.csv, `rows`), so a bar never looks more
    certain than its seeds; the legend sits beside the axes, off the bars.
    The bits figure marks each bar's bound (tidy CSV: overhead_bound_bits_per_uav_step)."""
    plt = _plt()
    x_axis, xs, series = _series(exp, agg)
    x = np.arange(len(xs))
    width = 0.8 / max(len(series), 1)
    paths = []
    for name in exp.figures:
        if name == "curves":
            continue
        key, ylabel, stem = FIGURES[name]
        fig, ax = plt.subplots(figsize=(9.0, 4.2), constrained_layout=True)
        dots = False
        for k, (label, cells) in enumerate(series.items()):
            pos = x + (k - (len(series) - 1) / 2) * width
            y = [c[key] if c else np.nan for c in cells]
            ax.bar(pos, y, width, yerr=errors(cells, key), capsize=2, label=label)
            for px, c in zip(pos, cells, strict=True):
                vals = _seed_values(rows or [], c, key)
                ax.scatter([px] * len(vals), vals, s=6, color="k", zorder=3, linewidths=0)
                dots = dots or bool(vals)
            if name == "bits":
                bound = [c["overhead_bound_bits_per_uav_step"] if c else np.nan for c in cells]
                ax.scatter(pos, bound, marker="_", s=120, color="k", zorder=3)
        if dots:
            ax.scatter([], [], s=6, color="k", label="a training seed (no interval below 5)")
        if name == "bits":
            ax.scatter([], [], marker="_", s=120, color="k", label="bound (U - 1) E")
        if name == "ee_normalised":
            ax.axhline(1.0, color="k", lw=0.8, alpha=0.5)
        ax.set_xticks(x, [str(v) for v in xs])
        ax.set_xlabel(x_axis.label or x_axis.name)
        ax.set_ylabel(ylabel)
        ax.set_title(f"{exp.name}: {ylabel}", fontsize=10)
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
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


def curves(out: Path, cells: list[spec.Cell], point: str) -> dict[str, dict[str, Any]]:
    """Per learner at `point`: training episodes' values (moving average; mean and 95 %
    bootstrap band over training seeds) and the greedy evaluations (the same), each as
    (mean, lo, hi) arrays."""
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
            entry[key] = stats.band(ma, ("curve", point, method, key))
            gr = np.stack([np.array([g[i][key] for i in range(n_gr)]) for g in greedy])
            entry[f"greedy_{key}"] = stats.band(gr, ("greedy", point, method, key))
        found[method] = entry
    return found


def plot_curves(
    exp: spec.Experiment, out: Path, learning: dict[str, dict[str, dict[str, Any]]]
) -> list[Path]:
    """The paper's Fig. 4 per point: EE and connected users against training episode
    (`learning`: curves() by point)."""
    plt = _plt()
    paths = []
    (out / "curves").mkdir(exist_ok=True)
    for point, data in learning.items():
        if not data:
            continue
        fig, axes = plt.subplots(1, 2, figsize=(12, 4.2), constrained_layout=True)
        for ax, key, ylabel in (
            (axes[0], EE, "total energy efficiency (bit/J)"),
            (axes[1], "coverage_pct", "connected users (%)"),
        ):
            for k, (method, d) in enumerate(data.items()):
                color = f"C{k}"
                m, lo, hi = d[key]
                ax.plot(d["episode"], m, color=color, label=f"{LABEL[method]} training "
                        f"(moving average of {d['window']}, {d['seeds']} seeds)")  # fmt: skip
                ax.fill_between(d["episode"], lo, hi, color=color, alpha=0.2, lw=0)
                gm, glo, ghi = d[f"greedy_{key}"]
                ax.errorbar(d["greedy_episode"], gm, yerr=[gm - glo, ghi - gm], fmt="o--",
                            color=color, ms=4, capsize=2, lw=0.8,
                            label=f"{LABEL[method]} greedy")  # fmt: skip
            ax.set_xlabel("episodes trained")
            ax.set_ylabel(ylabel)
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=7)
        fig.suptitle(
            f"{exp.name} at {point}: learning curves (bands: 95 % bootstrap interval over seeds)"
        )
        path = out / "curves" / f"{point}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        paths.append(path)
    return paths
