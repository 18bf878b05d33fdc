"""report.md of `skycell experiment`: the paper's claims beside what the tidy CSV measured.

Every number comes from the rows of cells.csv as read back from disk and their aggregate over
training seeds (tools/experiment_report.py). A gain's verdict reads its 95 % CI: "holds" when
the CI is above zero and holds the paper's value; "direction holds" when it is above zero but
misses the paper's size; "not settled" when it spans zero; "does not hold" when it lies
wholly below. The explanations are the ones the measurements point to (budget, flat or rising
learning curves, the channel model), said as possibilities, not findings.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from skycell.tools import experiment_spec as spec
from skycell.tools.experiment_report import (
    BITS,
    EE,
    LABEL,
    PAPER_COVERAGE,
    PAPER_GAIN,
    PAPER_STEPS,
    ratio,
)


def gain_verdict(g: float, half: float, paper: float) -> str:
    lo, hi = g - half, g + half
    if math.isnan(half):
        return "not settled (no CI)"
    if lo > 0:
        if lo <= paper <= hi:
            return "holds"
        return "direction holds; " + ("smaller" if paper > hi else "larger") + " than the paper's"
    if hi < 0:
        return "does not hold: CMAD-DDQN is behind"
    if paper > hi:
        return "does not hold: no gain measurable, the paper's value is outside the CI"
    return "not settled: the CI spans no gain and the paper's value"


def coverage_verdict(m: float, half: float) -> str:
    lo, hi = m - half, m + half
    if hi < PAPER_COVERAGE[0]:
        return "does not hold: below the paper's range"
    if lo > PAPER_COVERAGE[1]:
        return "does not hold: above the paper's range"
    if PAPER_COVERAGE[0] <= m <= PAPER_COVERAGE[1]:
        return "holds"
    return "consistent within the CI"


def _pct(g: float, half: float) -> str:
    return f"{g:+.1f} % ({g - half:+.1f} to {g + half:+.1f})"


def _val(r: dict[str, Any], key: str, digits: int = 1) -> str:
    return f"{r[key]:,.{digits}f} ± {r[f'{key}_ci95']:,.{digits}f}"


def _find(agg, point, method):
    return next((a for a in agg if a["point"] == point and a["method"] == method), None)


def claims(exp: spec.Experiment, agg: list[dict[str, Any]]) -> list[tuple[str, str, str, str]]:
    """(claim, paper, measured, verdict) rows."""
    out = []
    ref = exp.reference
    cmad = _find(agg, ref, "cmad")
    for other, paper in PAPER_GAIN.items():
        base = _find(agg, ref, other)
        name = f"EE of CMAD-DDQN vs {LABEL[other]} at {ref}"
        if cmad is None or base is None:
            out.append((name, f"+{paper:.0f} %", "not measured by this experiment", "n/a"))
            continue
        r, half = ratio(cmad, base, EE)
        g, h = 100 * (r - 1), 100 * half
        out.append((name, f"+{paper:.0f} %", _pct(g, h), gain_verdict(g, h, paper)))
    at8 = [a for a in agg if a["method"] == "cmad" and int(a["uavs"]) == 8]
    for a in at8 if at8 else [None]:
        name = "coverage of CMAD-DDQN at 8 UAVs" + (f" ({a['point']})" if a else "")
        paper = f"{PAPER_COVERAGE[0]:.0f}-{PAPER_COVERAGE[1]:.0f} %"
        if a is None:
            out.append((name, paper, "not measured by this experiment", "n/a"))
            continue
        m, h = a["coverage_pct"], a["coverage_pct_ci95"]
        out.append((name, paper, f"{m:.1f} % ± {h:.1f}", coverage_verdict(m, h)))
    beyond = [
        (c, m)
        for c in agg
        if c["method"] == "cmad" and int(c["uavs"]) > 8
        for m in [_find(agg, c["point"], "maddpg")]
        if m is not None
    ]
    if not beyond:
        out.append(
            (
                "bits per UAV per step: CMAD-DDQN below MADDPG beyond 8 UAVs",
                "fewer",
                "not measured by this experiment (no point beyond 8 UAVs with both)",
                "n/a",
            )
        )
    for c, m in beyond:
        lower = c[BITS] + c[f"{BITS}_ci95"] < m[BITS] - m[f"{BITS}_ci95"]
        out.append(
            (
                f"bits per UAV per step: CMAD-DDQN below MADDPG at {c['point']}",
                "fewer",
                f"{c[BITS]:,.0f} ± {c[f'{BITS}_ci95']:,.0f} vs {m[BITS]:,.0f} ± "
                f"{m[f'{BITS}_ci95']:,.0f}",
                "holds" if lower else "does not hold",
            )
        )
    mine = [a for a in agg if a["method"] == "cmad"]
    if mine:
        worst = max(mine, key=lambda a: a[BITS] / max(a["overhead_bound_bits_per_uav_step"], 1))
        within = all(a[BITS] <= a["overhead_bound_bits_per_uav_step"] for a in mine)
        out.append(
            (
                "CMAD-DDQN's bits per UAV per step within its bound (U_L - 1) E at every point",
                "within",
                f"highest {worst[BITS]:,.0f} of {worst['overhead_bound_bits_per_uav_step']:,.0f} "
                f"({worst['point']})",
                "holds" if within else "does not hold",
            )
        )
    return out


def _ranked(agg: list[dict[str, Any]], point: str, key: str) -> list[dict[str, Any]]:
    return sorted((a for a in agg if a["point"] == point), key=lambda a: -float(a[key]))


def order(agg: list[dict[str, Any]], point: str, key: str = EE) -> str:
    """The methods at `point` from best to worst by mean `key`, each neighbouring pair joined
    by ">" when the ratio's 95 % CI lies above 1 (settled) and by "≈" when it does not."""
    here = _ranked(agg, point, key)
    if not here:
        return ""
    text = LABEL[here[0]["method"]]
    for better, worse in zip(here, here[1:], strict=False):
        r, half = ratio(better, worse, key)
        text += (" > " if r - half > 1 else " ≈ ") + LABEL[worse["method"]]
    return text


def rankings(agg: list[dict[str, Any]]) -> tuple[list[str], str]:
    """Table rows (point, order by EE, order by coverage, CMAD-DDQN's EE gain over each
    baseline) and one sentence: is the order by mean EE the same at every point?"""
    points = list(dict.fromkeys(str(a["point"]) for a in agg))
    rows, by_mean = [], {}
    for p in points:
        gains = []
        cmad = _find(agg, p, "cmad")
        for other in PAPER_GAIN:
            base = _find(agg, p, other)
            if cmad is None or base is None:
                gains.append("")
                continue
            r, half = ratio(cmad, base, EE)
            gains.append(_pct(100 * (r - 1), 100 * half))
        rows.append(f"| {p} | {order(agg, p)} | {order(agg, p, 'coverage_pct')} | "
                    + " | ".join(gains) + " |")  # fmt: skip
        by_mean[p] = ", ".join(LABEL[a["method"]] for a in _ranked(agg, p, EE))
    if len(set(by_mean.values())) <= 1:
        verdict = (
            f"The order by mean EE is the same at every point: {next(iter(by_mean.values()))}."
            if by_mean
            else "No point has cells."
        )
    else:
        groups: dict[str, list[str]] = {}
        for p, o in by_mean.items():
            groups.setdefault(o, []).append(p)
        changes = "; ".join(f"{o} at {', '.join(ps)}" for o, ps in groups.items())
        verdict = f"The order by mean EE changes between points: {changes}."
    legend = (
        ' In the table, ">" joins two methods whose ratio of means has a 95 % CI above 1, "≈" '
        "two whose CI holds 1."
    )
    return rows, verdict + legend


def flatness(entry: dict[str, Any]) -> float | None:
    """Change of the greedy EE over the last third of training, relative to its last value
    (None with fewer than three greedy evaluations)."""
    eps = entry["greedy_episode"]
    if len(eps) < 3:
        return None
    m = entry[f"greedy_{EE}"][0]
    k = int(np.searchsorted(eps, eps[-1] - (eps[-1] - eps[0]) / 3))
    k = min(k, len(eps) - 2)
    return float((m[-1] - m[k]) / abs(m[-1])) if m[-1] else None


def explanations(
    exp: spec.Experiment,
    sched: spec.Schedule,
    agg: list[dict[str, Any]],
    learning: dict[str, dict[str, dict[str, Any]]],
) -> list[str]:
    out = []
    steps = sched.episodes * sched.steps
    if steps < PAPER_STEPS:
        out.append(
            f"Budget: each learner trained {sched.episodes} episodes x {sched.steps} steps = "
            f"{steps:,} steps, {100 * steps / PAPER_STEPS:.2g} % of the paper's 250 x 1,500 "
            f"({sched.note}). Gains that need long training (coordination through the "
            "neighbours' telemetry) may not have appeared yet."
        )
    for method, entry in learning.get(exp.reference, {}).items():
        m, ci = entry[f"greedy_{EE}"]
        if len(m) >= 2 and m[-1] + ci[-1] < m[0] - ci[0]:
            out.append(
                f"{LABEL[method]} at {exp.reference}: the trained agents' greedy EE "
                f"({m[-1]:,.0f} bit/J) is below the untrained ones' ({m[0]:,.0f}, episode 0), "
                "beyond both CIs: training traded EE for something else the reward pays for "
                "(connected users), or has not yet learnt what it pays for; an untrained "
                "network's argmax can repeat one cheap move."
            )
        f = flatness(entry)
        if f is None:
            continue
        state = "flat" if abs(f) < 0.05 else ("still rising" if f > 0 else "falling")
        out.append(
            f"Learning curve of {LABEL[method]} at {exp.reference}: the greedy EE changed by "
            f"{100 * f:+.1f} % over the last third of training ({state}"
            + ("; more training may change the ranking)." if state != "flat" else ").")
        )
    seeds = max((a["seeds"] for a in agg if a["method"] in spec.LEARNERS), default=0)
    if seeds:
        out.append(
            f"Training seeds: {seeds} per learner cell; the CIs over them use Student's t "
            f"({seeds - 1} degrees of freedom), wide when seeds disagree, which is itself the "
            "finding that one training run cannot rank the methods."
        )
    cov = [a for a in agg if a["method"] == "cmad" and int(a["uavs"]) == 8]
    if cov and min(a["coverage_pct"] + a["coverage_pct_ci95"] for a in cov) < PAPER_COVERAGE[0]:
        out.append(
            "Coverage below the paper's 92-95 %: under world v2's channel, interference at the "
            "5 dB SINR threshold limits how many users 8 UAVs can serve at all (docs/MODEL.md, "
            "'Why model version 2', finding 1: a spread placement of 8 hovering UAVs serves "
            "about 70 % of the users at its best altitude with a2g, about 21 % with los); the "
            "paper's 92-95 % came from its own channel and may not be reachable here."
        )
    if any(a["method"] == "maddpg" for a in agg):
        out.append(
            "Bits: a MADDPG agent sends its telemetry to every other UAV ((U - 1) messages per "
            "step), a CMAD-DDQN agent to the UAVs in range that listen to it (at most K = 6), so "
            "the two coincide up to K + 1 = 7 UAVs in range and part beyond."
        )
    return out


def report_markdown(
    exp: spec.Experiment,
    sched: spec.Schedule,
    rows: list[dict[str, Any]],
    agg: list[dict[str, Any]],
    learning: dict[str, dict[str, dict[str, Any]]],
    figures: list[Path],
    out: Path,
) -> str:
    commits = sorted({str(r["commit"]) for r in rows})
    lines = [
        f"# Experiment `{exp.name}`, schedule `{sched_name(rows)}`",
        "",
        f"{exp.description} (paper: {exp.paper}). Computed from `cells.csv` ({len(rows)} cells; "
        f"commit {', '.join(commits)}).",
        "",
        f"Schedule: {sched.episodes} episodes x {sched.steps} steps of training, "
        f"{sched.runs} evaluation runs per cell (seeds never used in training), "
        f"{sched.seeds} training seed(s) per learner; {sched.note}.",
        "",
        "Means over training seeds with their 95 % CI (Student's t over the seeds; a method "
        "with one cell: over its evaluation runs); ratios by the delta method.",
        "",
        "## The paper's claims",
        "",
        "| claim | paper | measured (95 % CI) | verdict |",
        "| --- | --- | --- | --- |",
    ]
    lines += [f"| {c} | {p} | {m} | {v} |" for c, p, m, v in claims(exp, agg)]
    table, verdict = rankings(agg)
    lines += [
        "",
        "## The ranking at each point",
        "",
        verdict,
        "",
        "| point | by EE | by coverage | CMAD-DDQN vs MAD-DDQN | vs MADDPG | vs Random |",
        "| --- | --- | --- | --- | --- | --- |",
        *table,
    ]
    refs = [LABEL[m] for m in spec.REFERENCES if any(a["method"] == m for a in agg)]
    if refs:
        lines += [
            "",
            f"{', '.join(refs)}: reference policies (docs/MODEL.md, Reference policies), "
            "untrained, one cell per point; a learner ranked below one has not cleared that "
            "floor.",
        ]
    lines += ["", "## What may explain it", ""]
    lines += [f"- {e}" for e in explanations(exp, sched, agg, learning)]
    lines += [
        "",
        "## Every point",
        "",
        "| point | method | seeds | EE (bit/J) | EE / CMAD-DDQN | coverage (%) | energy (J) | "
        "fairness users | fairness load | bits/UAV/step | bound |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for a in agg:
        norm = (
            ""
            if math.isnan(a["ee_normalised"])
            else f"{a['ee_normalised']:.3f} ± {a['ee_normalised_ci95']:.3f}"
        )
        lines.append(
            f"| {a['point']} | {LABEL[a['method']]} | {a['seeds']} | {_val(a, EE, 0)} | {norm} | "
            f"{_val(a, 'coverage_pct')} | {_val(a, 'total_energy_j', 0)} | "
            f"{_val(a, 'fairness_users', 3)} | {_val(a, 'fairness_load', 3)} | "
            f"{_val(a, BITS, 0)} | {a['overhead_bound_bits_per_uav_step']:,.0f} |"
        )
    lines += ["", "## Figures", ""]
    lines += [f"- `{p.relative_to(out)}`" for p in figures]
    lines += [
        "",
        "Tables: `cells.csv` (one row per cell: mean and CI over its evaluation runs), "
        "`summary.csv` (over training seeds); per cell, `cells/POINT/METHOD/seed-K/` holds the "
        "checkpoint, `curves.csv` (training episodes), `greedy.csv` and `eval.json`.",
        "",
    ]
    return "\n".join(lines)


def sched_name(rows: list[dict[str, Any]]) -> str:
    return str(rows[0]["schedule"]) if rows else "?"
