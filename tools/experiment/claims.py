"""report.md of `skycell experiment`: the paper's claims beside what the cells measured.

Every number comes from the rows of cells.csv as read back from disk (and the reference
policies' runs from their eval.json), through the intervals and paired comparisons of
tools/experiment/stats.py. Each paper claim gets exactly one of three verdicts, by the rule
written there and printed in the report (stats.RULE):

- "consistent with the paper": the 95 % interval is settled in the paper's direction (a
  gain's interval wholly above no difference; a level's, the coverage, wholly inside the
  paper's range); whether the paper's magnitude lies in the interval is said beside it;
- "contradicts it": settled in the opposite direction;
- "not settled": the interval includes no difference, or there is none (fewer than 5 seeds).

The claims are judged at the experiment's reference point and, where the experiment has a
reward axis, at every reward set of it. Every learner is also set against the floors, hover
and spread, at every point. The ranking at a point prints a chain of groups: ">" between two
groups only when every pair across them is settled, "≈" inside a group only when no pair in
it is; a group holding a settled pair that cannot be cut is printed in parentheses; and every
pair's verdict is listed beneath, so a settled pair is never hidden. The learning curves say
where training stands (greedy EE over the last third, mean over seeds; more than 5 %: still
moving), and the compute it took is summed from the cells. The explanations are the ones the
measurements point to, said as possibilities, not findings.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from skycell.tools.experiment import spec
from skycell.tools.experiment import stats as st
from skycell.tools.experiment.report import (
    BITS,
    EE,
    LABEL,
    PAPER_COVERAGE,
    PAPER_GAIN,
    PAPER_STEPS,
)

COV = "coverage_pct"
MOVING = 0.05  # greedy EE change over the last third beyond which training is still moving
Groups = dict[tuple[str, str], st.Group]


def claim_points(exp: spec.Experiment, points: list[str]) -> list[str]:
    """The reference point and, with a reward axis, every point that differs from it only in
    the reward set, in the order given."""
    coords = {p.label: p.coords for p in exp.points()}
    ref = coords.get(exp.reference, {})
    keep = [a.name for a in exp.axes if not a.reward]
    return [
        p
        for p in points
        if p == exp.reference
        or (p in coords and all(str(coords[p][k]) == str(ref.get(k)) for k in keep) and ref)
    ]


def _points(grp: Groups) -> list[str]:
    return list(dict.fromkeys(p for p, _ in grp))


def claims(exp: spec.Experiment, agg: list[dict[str, Any]], grp: Groups) -> list[tuple[str, ...]]:
    """(claim, paper, measured with its 95 % interval, verdict) rows."""
    out = []
    at = claim_points(exp, _points(grp)) or [exp.reference]
    for point in at:
        cmad = grp.get((point, "cmad"))
        for other, paper in PAPER_GAIN.items():
            base = grp.get((point, other))
            name = f"EE of CMAD-DDQN vs {LABEL[other]} at {point}"
            if cmad is None or base is None:
                out.append((name, f"+{paper:.0f} %", "not measured by this experiment", "n/a"))
                continue
            iv = st.compare(cmad, base, EE)
            out.append((name, f"+{paper:.0f} %", st.gain_text(iv),
                        st.verdict(iv, 1 + paper / 100)))  # fmt: skip
    at8 = [g for g in grp.values() if g.method == "cmad" and _uavs(agg, g.point) == 8]
    paper_cov = f"{PAPER_COVERAGE[0]:.0f}-{PAPER_COVERAGE[1]:.0f} %"
    for g in at8 or [None]:
        name = "coverage of CMAD-DDQN at 8 UAVs" + (f" ({g.point})" if g else "")
        if g is None:
            out.append((name, paper_cov, "not measured by this experiment", "n/a"))
            continue
        iv = g.interval(COV)
        out.append((name, paper_cov, _level(iv, 1), st.level_verdict(iv, *PAPER_COVERAGE)))
    beyond = [
        (c, m)
        for c in grp.values()
        if c.method == "cmad" and _uavs(agg, c.point) > 8
        for m in [grp.get((c.point, "maddpg"))]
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
        iv = st.compare(m, c, BITS)  # MADDPG / CMAD-DDQN: the paper says above 1
        out.append(
            (
                f"bits per UAV per step: CMAD-DDQN below MADDPG at {c.point}",
                "fewer",
                f"MADDPG / CMAD-DDQN {st.gain_text(iv)}",
                st.verdict(iv),
            )
        )
    mine = [a for a in agg if a["method"] == "cmad"]
    if mine:
        worst = max(mine, key=lambda a: a[BITS] / max(a["overhead_bound_bits_per_uav_step"], 1))
        within = all(
            a[f"{BITS}_hi"] <= a["overhead_bound_bits_per_uav_step"]
            if math.isfinite(a[f"{BITS}_hi"])
            else a[BITS] <= a["overhead_bound_bits_per_uav_step"]
            for a in mine
        )
        out.append(
            (
                "CMAD-DDQN's bits per UAV per step within its bound (U_L - 1) E at every point",
                "within",
                f"highest {worst[BITS]:,.0f} of {worst['overhead_bound_bits_per_uav_step']:,.0f} "
                f"({worst['point']})",
                st.CONSISTENT if within else f"{st.CONTRADICTS}: above the bound",
            )
        )
    return out


def _uavs(agg: list[dict[str, Any]], point: str) -> int:
    return next((int(a["uavs"]) for a in agg if str(a["point"]) == point), 0)


def _level(iv: st.Interval, digits: int) -> str:
    if not math.isfinite(iv.value):
        return "n/a"
    if not iv.has:
        return f"{iv.value:,.{digits}f} (no interval)"  # the verdict beside it says why
    return f"{iv.value:,.{digits}f} ({iv.lo:,.{digits}f} to {iv.hi:,.{digits}f})"


def side_words(iv: st.Interval, a: str, b: str) -> str:
    """A pair's verdict: which is settled higher, or not settled (and why)."""
    side = iv.side(1.0)
    if side > 0:
        return f"settled: {a} higher"
    if side < 0:
        return f"settled: {b} higher"
    return "not settled" + ("" if iv.has else f" ({iv.why})")


def floors(grp: Groups) -> list[str]:
    """Table rows: every learner against hover and spread at every point (EE)."""
    rows = []
    for point in _points(grp):
        for learner in spec.LEARNERS:
            g = grp.get((point, learner))
            if g is None:
                continue
            for floor in ("hover", "spread"):
                f = grp.get((point, floor))
                if f is None:
                    continue
                iv = st.compare(g, f, EE)
                side = iv.side(1.0)
                word = ("clears it" if side > 0 else "below it") if side else "not settled"
                if not iv.has:
                    word += f" ({iv.why})"
                rows.append(f"| {point} | {LABEL[learner]} vs {LABEL[floor]} | "
                            f"{st.gain_text(iv)} | {word} |")  # fmt: skip
    return rows


def seed_rows(grp: Groups) -> list[str]:
    """Table rows: every learner's EE per training seed at every point, and how many seeds
    clear each floor. Below MIN_SAMPLES seeds no interval is drawn, and these values are the
    evidence itself: a reader sees whether three seeds agree, not only their mean."""
    rows = []
    for point in _points(grp):
        x_refs = [grp[point, f].interval(EE).value if (point, f) in grp else None
                  for f in ("hover", "spread")]  # fmt: skip
        for learner in spec.LEARNERS:
            g = grp.get((point, learner))
            if g is None:
                continue
            x = g.values(EE)
            above = ["" if r is None else f"{sum(v > r for v in x)} of {len(x)}" for r in x_refs]
            rows.append(
                f"| {point} | {LABEL[learner]} | {', '.join(str(k) for k in sorted(g.seeds))} | "
                f"{'; '.join(f'{v:,.0f}' for v in x)} | {np.mean(x):,.0f} | "
                f"{' | '.join(above)} |"
            )
    return rows


def reward_pairs(exp: spec.Experiment, grp: Groups) -> list[str]:
    """With a reward axis: per learner and per value of the other axes, the first reward set's
    EE and coverage over the others', paired by training seed on the same evaluation runs (a
    point's runs and training worlds do not depend on the reward)."""
    axis = next((a for a in exp.axes if a.reward), None)
    if axis is None:
        return []
    coords = {p.label: p.coords for p in exp.points()}
    rows = []
    for label, c in coords.items():
        if str(c[axis.name]) != str(axis.values[0]):
            continue
        for value in axis.values[1:]:
            other = next(
                (q for q, d in coords.items() if d == {**c, axis.name: value}), None
            )  # fmt: skip
            for method in spec.LEARNERS:
                a, b = grp.get((label, method)), grp.get((other, method))
                if a is None or b is None:
                    continue
                where = "-".join(str(v) for k, v in c.items() if k != axis.name) or "all"
                cells = [where, f"{LABEL[method]}: {axis.values[0]} / {value}"]
                for key in (EE, COV):
                    iv = st.compare(a, b, key)
                    cells += [st.gain_text(iv), side_words(iv, str(axis.values[0]), str(value))]
                rows.append("| " + " | ".join(cells) + " |")
    return rows


def _ranked(grp: Groups, point: str, key: str) -> list[st.Group]:
    here = [g for g in grp.values() if g.point == point]
    return sorted(here, key=lambda g: -g.interval(key).value)


def chain(grp: Groups, point: str, key: str = EE) -> tuple[str, list[tuple[Any, ...]]]:
    """The methods at `point` by mean `key`, best first, as groups: ">" between two groups
    only when every pair across them is settled that way, "≈" inside one only when none of its
    pairs is settled, parentheses around a group that holds a settled pair; and every pair
    (better by mean, worse, the interval of better / worse) for the table beneath."""
    here = _ranked(grp, point, key)
    if not here:
        return "", []
    n = len(here)
    ivs = {(i, j): st.compare(here[i], here[j], key) for i in range(n) for j in range(i + 1, n)}
    side = {k: iv.side(1.0) for k, iv in ivs.items()}
    cuts = [k for k in range(1, n) if all(side[i, j] > 0 for i in range(k) for j in range(k, n))]
    bounds = [0, *cuts, n]
    parts = []
    for lo, hi in zip(bounds, bounds[1:], strict=False):
        names = [LABEL[g.method] for g in here[lo:hi]]
        if len(names) == 1:
            parts.append(names[0])
        elif all(side[i, j] == 0 for i in range(lo, hi) for j in range(i + 1, hi)):
            parts.append(" ≈ ".join(names))
        else:
            parts.append("(" + ", ".join(names) + ")")
    return " > ".join(parts), [(here[i], here[j], iv) for (i, j), iv in ivs.items()]


def order(grp: Groups, point: str, key: str = EE) -> str:
    return chain(grp, point, key)[0]


CHAIN_LEGEND = (
    '">" joins two groups of methods only when every pair across them is settled (the 95 % '
    'interval of the paired ratio of means lies above 1); "≈" joins methods of which no pair '
    "is settled; parentheses hold methods, in order of mean, among which some pair is settled "
    "but no chain can be cut. Every pair's verdict is in the table beneath."
)


def rankings(grp: Groups) -> tuple[list[str], list[str], str]:
    """Chain rows (point, by EE, by coverage), every pair's rows (EE and coverage) and one
    sentence: is the order by mean EE the same at every point?"""
    rows, pair_rows, by_mean = [], [], {}
    for p in _points(grp):
        by_ee, pairs_ee = chain(grp, p, EE)
        rows.append(f"| {p} | {by_ee} | {chain(grp, p, COV)[0]} |")
        for ga, gb, iv in pairs_ee:
            a, b = LABEL[ga.method], LABEL[gb.method]
            cov = st.compare(ga, gb, COV)
            pair_rows.append(f"| {p} | {a} / {b} | {st.gain_text(iv)} | {side_words(iv, a, b)} "
                             f"| {st.gain_text(cov)} | {side_words(cov, a, b)} |")  # fmt: skip
        by_mean[p] = ", ".join(LABEL[g.method] for g in _ranked(grp, p, EE))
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
    return rows, pair_rows, verdict


def curve_state(entry: dict[str, Any]) -> tuple[int, int, float, float, float] | None:
    """(episode at the start of the last third, last episode, mean greedy EE at each, change
    relative to the first) on the mean over seeds; None with fewer than 3 greedy points."""
    eps = entry["greedy_episode"]
    if len(eps) < 3:
        return None
    m = entry[f"greedy_{EE}"][0]
    k = int(np.searchsorted(eps, eps[-1] - (eps[-1] - eps[0]) / 3))
    k = min(k, len(eps) - 2)
    change = float((m[-1] - m[k]) / abs(m[k])) if m[k] else math.nan
    return int(eps[k]), int(eps[-1]), float(m[k]), float(m[-1]), change


def learning_rows(learning: dict[str, dict[str, dict[str, Any]]]) -> list[str]:
    rows = []
    for point, by_method in learning.items():
        for method, entry in by_method.items():
            s = curve_state(entry)
            if s is None:
                rows.append(f"| {point} | {LABEL[method]} | {entry['seeds']} | fewer than 3 "
                            "greedy evaluations | | | |")  # fmt: skip
                continue
            k, last, a, b, change = s
            state = (
                f"> {100 * MOVING:.0f} %: still moving, train longer"
                if abs(change) > MOVING
                else "flat"
            )
            rows.append(
                f"| {point} | {LABEL[method]} | {entry['seeds']} | {a:,.0f} (episode {k}) | "
                f"{b:,.0f} (episode {last}) | {100 * change:+.1f} % | {state} |"
            )
    return rows


def compute_lines(rows: list[dict[str, Any]]) -> list[str]:
    """Cell wall time summed by method, and every provenance (commit, CPU, torch, device)."""
    by: dict[str, list[float]] = {}
    for r in rows:
        by.setdefault(str(r["method"]), []).append(float(r["cell_wall_s"]))
    total = sum(sum(v) for v in by.values())
    out = ["| method | cells | wall time (s) | hours |", "| --- | --- | --- | --- |"]
    for m, v in by.items():
        out.append(f"| {LABEL.get(m, m)} | {len(v)} | {sum(v):,.0f} | {sum(v) / 3600:.2f} |")
    out.append(f"| all | {len(rows)} | {total:,.0f} | {total / 3600:.2f} |")
    reused = [r for r in rows if r.get("reused_from")]
    if reused:
        wall = sum(float(r["cell_wall_s"]) for r in reused)
        where = sorted({str(r["reused_from"]).split("/", 1)[0] for r in reused})
        out += ["", f"{len(reused)} of these cells were computed once, by {', '.join(where)}, "
                f"and reused here (`--reuse-from`; cells.csv's `reused_from`): {wall:,.0f} s "
                f"of the wall time above ({wall / 3600:.2f} h) was spent there, so this "
                f"campaign computed {(total - wall) / 3600:.2f} h itself."]  # fmt: skip
    prov: dict[tuple[str, ...], int] = {}
    for r in rows:
        k = tuple(str(r.get(f, "")) for f in ("commit", "cpu", "torch", "device", "python"))
        prov[k] = prov.get(k, 0) + 1
    out += ["", "| commit | CPU | torch | device | Python | cells |",
            "| --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    out += [f"| {' | '.join(k)} | {n} |" for k, n in sorted(prov.items())]
    return out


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
    for point in claim_points(exp, list(learning)):
        for method, entry in learning.get(point, {}).items():
            m, lo, hi = entry[f"greedy_{EE}"]
            if len(m) >= 2 and hi[-1] < lo[0]:
                out.append(
                    f"{LABEL[method]} at {point}: the trained agents' greedy EE "
                    f"({m[-1]:,.0f} bit/J) is below the untrained ones' ({m[0]:,.0f}, episode "
                    "0), beyond both intervals: training traded EE for something else the "
                    "reward pays for (connected users), or has not yet learnt what it pays for; "
                    "an untrained network's argmax can repeat one cheap move."
                )
    seeds = [a["seeds"] for a in agg if a["method"] in spec.LEARNERS]
    if seeds:
        out.append(
            f"Training seeds: {_span(seeds)} finished per learner and point; the "
            "intervals over them are wide when seeds disagree, which is itself the finding "
            "that one training run cannot rank the methods."
        )
    cov = [a for a in agg if a["method"] == "cmad" and int(a["uavs"]) == 8]
    top = [a[f"{COV}_hi"] if math.isfinite(a[f"{COV}_hi"]) else a[COV] for a in cov]
    if cov and min(top) < PAPER_COVERAGE[0]:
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


def _span(x: list[int]) -> str:
    return f"{min(x)}" if min(x) == max(x) else f"{min(x)} to {max(x)}"


def _val(r: dict[str, Any], key: str, digits: int = 1) -> str:
    m, lo, hi = r[key], r[f"{key}_lo"], r[f"{key}_hi"]
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return f"{m:,.{digits}f} (no interval)"
    return f"{m:,.{digits}f} ({lo:,.{digits}f} to {hi:,.{digits}f})"


def point_rows(agg: list[dict[str, Any]]) -> list[str]:
    rows = []
    for a in agg:
        if math.isnan(a["ee_normalised"]):
            norm = ""
        elif math.isfinite(a["ee_normalised_lo"]):
            norm = f"{a['ee_normalised']:.3f} ({a['ee_normalised_lo']:.3f} to " \
                   f"{a['ee_normalised_hi']:.3f})"  # fmt: skip
        else:
            norm = f"{a['ee_normalised']:.3f} (no interval)"
        rows.append(
            f"| {a['point']} | {LABEL[a['method']]} | {a['seeds']} | {a['interval_over']} | "
            f"{_val(a, EE, 0)} | {a[f'{EE}_iqm']:,.0f} | {norm} | {_val(a, COV)} | "
            f"{_val(a, 'total_energy_j', 0)} | {_val(a, 'fairness_users', 3)} | "
            f"{_val(a, 'fairness_load', 3)} | {_val(a, BITS, 0)} | "
            f"{a['overhead_bound_bits_per_uav_step']:,.0f} |"
        )
    return rows


def report_markdown(
    exp: spec.Experiment,
    sched: spec.Schedule,
    rows: list[dict[str, Any]],
    agg: list[dict[str, Any]],
    grp: Groups,
    learning: dict[str, dict[str, dict[str, Any]]],
    figures: list[Path],
    out: Path,
) -> str:
    commits = sorted({str(r["commit"]) for r in rows})
    lines = [
        f"# Experiment `{exp.name}`, schedule `{sched_name(rows)}`",
        "",
        f"{exp.description} (paper: {exp.paper}). Computed from `cells.csv` ({len(rows)} cells; "
        f"commit {', '.join(commits)}) and the reference policies' `eval.json`.",
        "",
        f"Schedule: {sched.episodes} episodes x {sched.steps} steps of training, "
        f"{sched.runs} evaluation runs per cell (seeds never used in training), "
        f"{sched.seeds} training seed(s) per learner; {sched.note}.",
        "",
        "Intervals: " + st.METHOD_TEXT + ". A learner's is over its training seeds (per seed, "
        "the mean over the point's evaluation runs), "
        f"with no interval below {st.MIN_SAMPLES} finished seeds (a bootstrap over fewer is "
        "about their range, and at 5 to 9 it is still somewhat narrow); "
        "a reference policy's is over its evaluation runs. Comparisons are paired (the same "
        "evaluation runs on both sides; two learners also by training seed) and their ratio "
        "intervals are bootstrapped on the log scale, so no gain goes below -100 %.",
        "",
        st.RULE,
        "",
        "## The paper's claims",
        "",
        "| claim | paper | measured (95 % interval) | verdict |",
        "| --- | --- | --- | --- |",
    ]
    lines += [f"| {c} | {p} | {m} | {v} |" for c, p, m, v in claims(exp, agg, grp)]
    floor = floors(grp)
    if floor:
        lines += [
            "",
            "## The floors: every learner against hover and spread",
            "",
            "Not claims of the paper: a learner that does not clear hovering, or a fixed grid "
            "placement, has not learnt what a trajectory adds (docs/MODEL.md, Reference "
            "policies).",
            "",
            "| point | pair | EE gain (95 % interval) | verdict |",
            "| --- | --- | --- | --- |",
            *floor,
        ]
    rewards = reward_pairs(exp, grp)
    if rewards:
        lines += [
            "",
            "## The reward sets compared",
            "",
            "Paired by training seed on the same evaluation runs (a point's runs and training "
            "worlds do not depend on the reward set).",
            "",
            "| where | method: reward sets | EE ratio (95 % interval) | EE | coverage ratio | "
            "coverage |",
            "| --- | --- | --- | --- | --- | --- |",
            *rewards,
        ]
    table, pair_rows, verdict = rankings(grp)
    lines += [
        "",
        "## The ranking at each point",
        "",
        verdict + " " + CHAIN_LEGEND,
        "",
        "| point | by EE | by coverage |",
        "| --- | --- | --- |",
        *table,
        "",
        "Every pair, the higher by mean EE first:",
        "",
        "| point | pair | EE ratio (95 % interval) | EE | coverage ratio | coverage |",
        "| --- | --- | --- | --- | --- | --- |",
        *pair_rows,
    ]
    refs = [LABEL[m] for m in spec.REFERENCES if any(a["method"] == m for a in agg)]
    if refs:
        lines += [
            "",
            f"{', '.join(refs)}: reference policies (docs/MODEL.md, Reference policies), "
            "untrained, one cell per point; a learner ranked below one has not cleared that "
            "floor.",
        ]
    per_seed = seed_rows(grp)
    if per_seed:
        lines += [
            "",
            "## Every training seed",
            "",
            "Each learner's EE per training seed (the mean over the point's evaluation runs, in "
            "seed order, separated by semicolons), their mean, and how many of the seeds are "
            "above hovering's and the spread grid's EE at the point: with fewer than "
            f"{st.MIN_SAMPLES} seeds no interval is drawn and these values are the evidence.",
            "",
            "| point | method | seeds | EE per seed (bit/J) | mean | above hover | above spread |",
            "| --- | --- | --- | --- | --- | --- | --- |",
            *per_seed,
        ]
    curve = learning_rows(learning)
    if curve:
        lines += [
            "",
            "## Where the learning curves stand",
            "",
            f"Greedy EE (every {sched.greedy_every} episodes on {sched.greedy_runs} runs), mean "
            f"over the training seeds, from the start of the last third of training to its end; "
            f"a change beyond {100 * MOVING:.0f} % means the curve is still moving.",
            "",
            "| point | method | seeds | start of the last third | end | change | state |",
            "| --- | --- | --- | --- | --- | --- | --- |",
            *curve,
        ]
    lines += ["", "## What may explain it", ""]
    lines += [f"- {e}" for e in explanations(exp, sched, agg, learning)]
    lines += [
        "",
        "## Every point",
        "",
        "Mean (95 % interval); IQM: the interquartile mean over the same values; EE / "
        "CMAD-DDQN: the paired ratio to CMAD-DDQN at the point (CMAD-DDQN's row: its own "
        "interval over its mean).",
        "",
        "| point | method | seeds | interval over | EE (bit/J) | EE IQM | EE / CMAD-DDQN | "
        "coverage (%) | energy (J) | fairness users | fairness load | bits/UAV/step | bound |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        *point_rows(agg),
        "",
        "## Compute",
        "",
        "Wall time of the cells (training, greedy and final evaluations), summed; where they ran:",
        "",
        *compute_lines(rows),
    ]
    lines += ["", "## Figures", ""]
    lines += [f"- `{p.relative_to(out)}`" for p in figures]
    lines += [
        "",
        "Tables: `cells.csv` (one row per cell, so per training seed: mean and CI over its "
        "evaluation runs), `summary.csv` (per point and method: seeds finished, mean, IQM and "
        "95 % interval of every metric, what the interval is over and how it was made); per "
        "cell, `cells/POINT/METHOD/seed-K/` holds the checkpoint, `curves.csv` (training "
        "episodes), `greedy.csv` and `eval.json` (every metric run by run, the provenance).",
        "",
    ]
    return "\n".join(lines)


def sched_name(rows: list[dict[str, Any]]) -> str:
    return str(rows[0]["schedule"]) if rows else "?"
