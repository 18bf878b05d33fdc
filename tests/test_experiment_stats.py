"""The statistics of `skycell experiment` (tools/experiment/stats.py) on made-up cells: ratio
intervals above -100 %, positive bands above zero, a chain that never hides a settled pair,
the verdict rule, no interval below 5 seeds, a deterministic report; and the study's smoke
schedule end to end, its report rebuilt identically from the files a campaign commits."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from skycell.protocol.config import ConfigError
from skycell.tools.cli import main
from skycell.tools.experiment import spec
from skycell.tools.experiment import stats as st
from skycell.tools.experiment.claims import (
    chain,
    claims,
    point_rows,
    rankings,
    report_markdown,
    seed_rows,
)
from skycell.tools.experiment.report import EE, METRICS, aggregate, groups
from skycell.tools.experiment.runner import COMMITTED, export_cells, run_experiment

VERDICTS = (st.CONSISTENT, st.CONTRADICTS, st.NOT_SETTLED)


def _cells(point, method, per_seed, runs=None, uavs=8):
    """cells.csv-like rows of made-up cells: `per_seed` maps a training seed to its EE (the
    other metrics follow it); `runs` (a reference) its EE run by run."""
    rows = []
    for seed, ee in per_seed.items():
        row = {"point": point, "method": method, "seed": seed, "uavs": uavs, "runs": 4,
               "cell_wall_s": 10.0, "overhead_bound_bits_per_uav_step": 0.0, "schedule": "t",
               "commit": "c0ffee", "cpu": "cpu", "torch": "2", "device": "cpu",
               "python": "3"}  # fmt: skip
        for key in METRICS:
            row[key] = ee if key == EE else (50.0 + ee / 1e4 if key == "coverage_pct" else 1.0)
            row[f"{key}_ci95"] = 0.0 if key != EE else 1.0
        rows.append(row)
    per_run = {}
    if runs is not None:
        per_run[point, method, 0] = {EE: list(runs), "coverage_pct": [50.0 + r / 1e4 for r in runs]}
    return rows, per_run


def _world(spec_by_method, point="8"):
    rows, per_run = [], {}
    for method, (per_seed, runs) in spec_by_method.items():
        r, p = _cells(point, method, per_seed, runs)
        rows += r
        per_run.update(p)
    return rows, groups(rows, per_run)


def test_a_ratio_interval_stays_above_minus_100_percent_even_for_a_huge_drop():
    # seeds that disagree wildly: the old delta method's interval reached far below -100 %
    a = [1e3, 5e5, 2e3, 8e4, 1.5e3]
    b = [1e6, 1.1e6, 0.9e6, 1.05e6, 0.95e6]
    iv = st.ratio_interval(a, b, "training seeds", ("test",))
    assert iv.has and 0 < iv.lo <= iv.value <= iv.hi < 1
    lo_pct = float(st.gain_text(iv).split("(")[1].split(" to ")[0])
    assert -100 < lo_pct < -80
    # and through the groups: a learner against a reference on the same runs
    rows, grp = _world({"cmad": (dict(enumerate(a)), None),
                        "hover": ({0: 1e6}, [0.9e6, 1.1e6, 1.0e6, 1.0e6])})  # fmt: skip
    iv = st.compare(grp["8", "cmad"], grp["8", "hover"], EE)
    assert iv.has and iv.lo > 0


def test_a_positive_metric_s_band_stays_above_zero():
    # five seeds, one far off: mean - t * s / sqrt(n) is below zero here
    x = [1.0, 2.0, 3.0, 4.0, 3_000.0]
    assert np.mean(x) - 2.776 * np.std(x, ddof=1) / math.sqrt(5) < 0
    iv = st.mean_interval(x, "training seeds", ("test",))
    assert iv.has and 0 < iv.lo <= iv.value <= iv.hi
    mad = {k: 5.0 + k for k in range(5)}
    rows, grp = _world({"cmad": (dict(enumerate(x)), None), "mad": (mad, None)})
    agg = aggregate(rows, [], grp)
    for a in agg:
        for key in (EE, "coverage_pct"):
            assert 0 < a[f"{key}_lo"] <= a[key] <= a[f"{key}_hi"]
        assert 0 < a["ee_normalised_lo"] <= a["ee_normalised"] <= a["ee_normalised_hi"]


def _parse_chain(text: str) -> list[tuple[list[str], str]]:
    """[(names, joiner)] of a chain: joiner "≈", "()" or "" (one method)."""
    out = []
    for part in text.split(" > "):
        if part.startswith("("):
            out.append((part.strip("()").split(", "), "()"))
        elif " ≈ " in part:
            out.append((part.split(" ≈ "), "≈"))
        else:
            out.append(([part], ""))
    return out


def test_a_settled_pair_is_never_hidden_by_the_chain():
    # A vs C settled (C is A less 10 % seed by seed), B wide: A ≈ B and B ≈ C alone
    a = np.array([100.0, 120.0, 90.0, 110.0, 95.0, 105.0])
    b = np.array([40.0, 160.0, 60.0, 150.0, 70.0, 140.0])
    rows, grp = _world({"cmad": (dict(enumerate(a)), None), "mad": (dict(enumerate(b)), None),
                        "maddpg": (dict(enumerate(0.9 * a)), None)})  # fmt: skip
    text, pairs = chain(grp, "8")
    assert "≈" not in text  # "CMAD-DDQN ≈ MAD-DDQN ≈ MADDPG" would hide CMAD-DDQN > MADDPG
    settled = {(x.method, y.method): iv.side(1.0) for x, y, iv in pairs}
    assert settled["cmad", "maddpg"] == 1
    assert settled.get(("cmad", "mad"), settled.get(("mad", "cmad"))) == 0
    table = rankings(grp)[1]
    assert any("| CMAD-DDQN / MADDPG |" in r and "| settled: CMAD-DDQN higher |" in r
               for r in table)  # fmt: skip
    # and on random worlds: ">" only where every pair across is settled, "≈" only where
    # no pair inside is, and every pair listed
    gen = np.random.default_rng(7)
    for trial in range(12):
        spec_by = {}
        for m in ("cmad", "mad", "maddpg"):
            base = gen.uniform(80, 120)
            spec_by[m] = (dict(enumerate(base * gen.lognormal(0, gen.uniform(0.01, 0.3), 5))),
                          None)  # fmt: skip
        runs = gen.uniform(80, 120) * gen.lognormal(0, 0.05, 6)
        spec_by["spread"] = ({0: float(runs.mean())}, runs)
        rows, grp = _world(spec_by, point=f"p{trial}")
        text, pairs = chain(grp, f"p{trial}")
        side = {}
        for x, y, iv in pairs:
            side[st.LABELS[x.method], st.LABELS[y.method]] = iv.side(1.0)
            side[st.LABELS[y.method], st.LABELS[x.method]] = -iv.side(1.0)
        assert len(pairs) == 6
        parts = _parse_chain(text)
        for i, (names, joiner) in enumerate(parts):
            if joiner == "≈":
                assert all(side[p, q] == 0 for p in names for q in names if p != q), text
            for later, _ in parts[i + 1 :]:
                assert all(side[p, q] == 1 for p in names for q in later), text


def test_the_verdict_words_follow_the_rule():
    above = st.Interval(1.3, 1.1, 1.5, "training seeds", "BCa", 10)
    v = st.verdict(above, 1.15)
    assert v == "consistent with the paper; the paper's +15.0 % is inside the interval"
    assert st.verdict(above, 1.65).endswith("+65.0 % is above the interval")
    assert st.verdict(above, 1.05).endswith("+5.0 % is below the interval")
    below = st.verdict(st.Interval(0.8, 0.7, 0.9, "training seeds", "BCa", 10), 1.15)
    assert below.startswith("contradicts it")
    spans = st.verdict(st.Interval(1.05, 0.95, 1.2, "training seeds", "BCa", 10), 1.15)
    assert spans.startswith("not settled")
    none = st.verdict(st.Interval(1.3, why="1 training seed: no interval (needs 5)"), 1.15)
    assert none.startswith("not settled") and "1 training seed" in none
    # a level: inside the paper's range, outside it, across its edge
    lv = st.level_verdict
    assert lv(st.Interval(93, 92.5, 94.5, method="BCa"), 92, 95).startswith(st.CONSISTENT)
    assert lv(st.Interval(60, 55, 65, method="BCa"), 92, 95).startswith(st.CONTRADICTS)
    assert lv(st.Interval(97, 96, 98, method="BCa"), 92, 95).startswith(st.CONTRADICTS)
    assert lv(st.Interval(91, 89, 93, method="BCa"), 92, 95).startswith(st.NOT_SETTLED)
    for text in (v, below, spans, none):
        assert sum(text.startswith(w) for w in VERDICTS) == 1
    # on made-up cells, through the claims table: each of the three cases, exactly one word
    rows, grp = _world({
        "cmad": ({k: 130.0 + k for k in range(5)}, None),
        "mad": ({k: 100.0 + k for k in range(5)}, None),  # CMAD-DDQN +30 %: consistent
        "maddpg": ({k: 200.0 - 3 * k for k in range(5)}, None),  # behind: contradicts
        "random": ({0: 132.0}, [62.0, 202.0, 92.0, 172.0]),  # amid the seeds: not settled
    })  # fmt: skip
    exp = spec.Experiment(name="t", reference="8", axes=[spec.Axis("uavs", values=[8])])
    exp.axes[0].key = "uavs.count"
    got = {c: v for c, _, _, v in claims(exp, aggregate(rows, [], grp), grp)}
    assert got["EE of CMAD-DDQN vs MAD-DDQN at 8"].startswith(st.CONSISTENT)
    assert "the paper's +15.0 % is below the interval" in got["EE of CMAD-DDQN vs MAD-DDQN at 8"]
    assert got["EE of CMAD-DDQN vs MADDPG at 8"].startswith(st.CONTRADICTS)
    assert got["EE of CMAD-DDQN vs Random at 8"].startswith(st.NOT_SETTLED)
    for v in got.values():
        assert sum(v.startswith(w) for w in VERDICTS) == 1 or v == "n/a"


def test_fewer_than_five_seeds_gives_no_interval_and_says_so():
    # four seeds far apart from a fifth-seed learner: a bootstrap over four would settle it
    cmad = {k: 100.0 + k for k in range(4)}
    mad = {k: 50.0 + k for k in range(6)}
    rows, grp = _world({"cmad": (cmad, None), "mad": (mad, None),
                        "hover": ({0: 80.0}, [70.0, 90.0, 80.0, 80.0, 81.0])})  # fmt: skip
    iv = grp["8", "cmad"].interval(EE)
    assert not iv.has and iv.value == 101.5 and iv.n == 4
    assert iv.why == "4 training seeds: no interval (needs 5)"
    assert st.mean_interval(list(cmad.values()) + [104.0], "training seeds", ("t",)).has
    for other in ("mad", "hover"):
        iv = st.compare(grp["8", "cmad"], grp["8", other], EE)
        assert not iv.has and "no interval (needs 5)" in iv.why
        assert "no interval" in st.gain_text(iv)
    # mad's seeds 4 and 5 have no cmad partner: paired by training seed, four pairs are left
    assert st.compare(grp["8", "mad"], grp["8", "cmad"], EE).n == 4
    agg = {a["method"]: a for a in aggregate(rows, [], grp)}
    assert agg["cmad"]["interval_over"] == "none: 4 training seeds"
    assert math.isnan(agg["cmad"][f"{EE}_lo"]) and agg["mad"]["interval_over"] == "training seeds"
    assert agg["hover"]["interval_over"] == "evaluation runs"
    line = next(r for r in point_rows(list(agg.values())) if "| CMAD-DDQN |" in r)
    assert "102 (no interval)" in line or "101 (no interval)" in line
    exp = spec.Experiment(name="t", reference="8", axes=[spec.Axis("uavs", values=[8])])
    got = {c: v for c, _, _, v in claims(exp, list(agg.values()), grp)}
    assert got["EE of CMAD-DDQN vs MAD-DDQN at 8"].startswith("not settled (4 paired training")
    # the learning-curve band: the mean itself below five seeds, a band from five
    stack = np.array([[1.0, 2.0], [3.0, 5.0], [2.0, 4.0], [4.0, 1.0]])
    m, lo, hi = st.band(stack, ("t",))
    assert np.array_equal(lo, m) and np.array_equal(hi, m)
    m, lo, hi = st.band(np.vstack([stack, [[2.5, 3.0]]]), ("t",))
    assert np.all(lo < m) and np.all(m < hi)


def test_every_training_seed_is_listed_and_counted_against_the_floors():
    """Below five seeds the report draws no interval, so it lists the seeds themselves and
    counts those above hovering and spread (by the references' mean over their runs)."""
    rows, grp = _world({"cmad": ({2: 90.0, 0: 120.0, 1: 70.0}, None),
                        "mad": ({0: 60.0, 1: 65.0}, None),
                        "hover": ({0: 80.0}, [70.0, 90.0, 80.0, 80.0, 80.0]),
                        "spread": ({0: 100.0}, [100.0, 99.0, 101.0, 100.0, 100.0])})  # fmt: skip
    got = {r.split(" | ")[1]: r for r in seed_rows(grp)}
    assert set(got) == {"CMAD-DDQN", "MAD-DDQN"}  # learners only
    assert got["CMAD-DDQN"] == "| 8 | CMAD-DDQN | 0, 1, 2 | 120; 70; 90 | 93 | 2 of 3 | 1 of 3 |"
    assert got["MAD-DDQN"] == "| 8 | MAD-DDQN | 0, 1 | 60; 65 | 62 | 0 of 2 | 0 of 2 |"
    rows, grp = _world({"cmad": ({0: 90.0}, None), "spread": ({0: 85.0}, [85.0] * 5)})
    assert seed_rows(grp) == ["| 8 | CMAD-DDQN | 0 | 90 | 90 |  | 1 of 1 |"]  # no hover cell


def test_the_report_is_the_same_when_rebuilt_twice(tmp_path):
    gen = np.random.default_rng(3)

    def build():
        rows, grp = _world({
            "cmad": (dict(enumerate(gen_vals[0])), None),
            "mad": (dict(enumerate(gen_vals[1])), None),
            "spread": ({0: float(gen_vals[2].mean())}, gen_vals[2]),
        })  # fmt: skip
        agg = aggregate(rows, [], grp)
        exp = spec.Experiment(name="t", reference="8", axes=[spec.Axis("uavs", values=[8])])
        sched = spec.Schedule(seeds=5)
        return report_markdown(exp, sched, rows, agg, grp, {}, [], tmp_path), agg

    gen_vals = [gen.lognormal(11, 0.2, 5), gen.lognormal(11, 0.2, 5), gen.lognormal(11, 0.1, 8)]
    first, agg1 = build()
    second, agg2 = build()
    assert first == second and repr(agg1) == repr(agg2)
    assert "(no interval)" not in first and "BCa" in agg1[0]["interval_method"]


@pytest.mark.slow
def test_the_study_smoke_runs_end_to_end_and_rebuilds_from_the_committed_files(tmp_path):
    out = tmp_path / "study-smoke"
    res = run_experiment("study", "smoke", out=out, workers=2, progress=False)
    assert res["cells"] == res["computed"] == 18  # 2 reward sets x (3 learners x 2 + 3)
    report = (out / "report.md").read_text()
    assert "| EE of CMAD-DDQN vs MADDPG at ee |" in report
    assert "| EE of CMAD-DDQN vs MADDPG at paper |" in report
    assert st.RULE in report and "## Where the learning curves stand" in report
    assert "## Compute" in report and "## The reward sets compared" in report
    # a copy holding only what a campaign commits (no checkpoints, no figures, no tables)
    copy = tmp_path / "committed"
    assert main(["experiment", "study", "--schedule", "smoke", "--out", str(out),
                 "--report-only", "--export", str(copy), "--quiet"]) == 0  # fmt: skip
    kept = {p.name for p in copy.rglob("*") if p.is_file()}
    assert kept == {*COMMITTED, "experiment.json", "cells.csv", "summary.csv", "report.md",
                    "cells.sha256.json"}  # fmt: skip
    assert len(list(copy.glob("cells/*/*/seed-*/eval.json"))) == 18
    for name in ("cells.csv", "summary.csv", "report.md"):
        (copy / name).unlink()  # rebuilt below from the cells alone
    # a folder of another experiment is not exported into
    other = tmp_path / "other"
    other.mkdir()
    (other / "experiment.json").write_text('{"experiment": "uav-count", "schedule": "smoke"}')
    with pytest.raises(ConfigError, match="--export.*holds experiment 'uav-count'"):
        export_cells(out, other)
    for _ in range(2):  # and again: the bootstrap is seeded, the rebuild is the same
        again = run_experiment("study", "smoke", out=copy, progress=False, report_only=True)
        assert again["computed"] == 0 and again["missing"] == 0
        for name in ("report.md", "summary.csv", "cells.csv"):
            assert (copy / name).read_text() == (out / name).read_text(), name
    # partial seeds: a learner left with one finished seed has no interval and says so
    shutil.rmtree(copy / "cells" / "paper" / "cmad" / "seed-1")
    part = run_experiment("study", "smoke", out=copy, progress=False, report_only=True)
    assert part["missing"] == 1
    text = (copy / "report.md").read_text()
    assert "| paper | CMAD-DDQN | 1 | none: 1 training seed |" in text
    assert "| EE of CMAD-DDQN vs MAD-DDQN at paper | +15 % |" in text
    line = next(ln for ln in text.splitlines() if "CMAD-DDQN vs MAD-DDQN at paper" in ln)
    assert "not settled (1 paired training seed: no interval (needs 5))" in line
    assert Path(part["report"]) == copy / "report.md"
