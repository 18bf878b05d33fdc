"""`skycell experiment NAME --schedule S`: the smoke schedule end to end, resumable cells,
report numbers recomputed from the CSV, the overhead bound, and refused input."""

from __future__ import annotations

import csv
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from skycell.agent.shipped import reward_overrides
from skycell.protocol.config import ConfigError
from skycell.protocol.sizes import telemetry_sizes
from skycell.tools.cli import main
from skycell.tools.experiment import spec
from skycell.tools.experiment import stats as st
from skycell.tools.experiment.claims import order, rankings
from skycell.tools.experiment.report import EE, _seed_values, errors, write_csv
from skycell.tools.experiment.runner import run_cell, run_experiment
from skycell.tools.learn.train import train
from skycell.tools.scenario import SCENARIO_DIR

DUBLIN_CSV = (SCENARIO_DIR / "../../shared/data/drumcondra_bins_126.csv").resolve()


def _snapshot(folder: Path) -> dict[str, tuple[int, int]]:
    return {str(p): (p.stat().st_mtime_ns, p.stat().st_size) for p in folder.rglob("*")}


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """uav-count at the smoke schedule (points 2-ee, 8-ee, 8-paper, 10-ee: UAVs and reward
    set; 2 training seeds), two workers."""
    out = tmp_path_factory.mktemp("exp") / "uav-count-smoke"
    result = run_experiment("uav-count", "smoke", out=out, workers=2, progress=True)
    return out, result


def test_smoke_writes_the_csv_every_figure_and_the_report_and_a_rerun_recomputes_nothing(
    smoke, capsys
):
    out, result = smoke
    exp = spec.load_experiment("uav-count")
    rows = _rows(out / "cells.csv")
    # 4 points x (3 learners x 2 training seeds + random, hover and spread once each)
    points = ("2-ee", "8-ee", "8-paper", "10-ee")
    assert result["cells"] == result["computed"] == len(rows) == 36
    assert {r["point"] for r in rows} == set(points)
    assert {(r["point"], r["reward"]) for r in rows} == {(p, p.split("-")[1]) for p in points}
    for r in rows:
        assert r["schedule"] == "smoke" and r["commit"] and int(r["runs"]) == 4
        assert int(r["eval_seed_first"]) == 1_000_000 and int(r["eval_seed_last"]) == 1_000_003
        assert float(r["energy_efficiency_bits_per_joule"]) > 0
    seeds = sorted((r["point"], r["method"], r["seed"]) for r in rows if r["method"] == "cmad")
    assert seeds == sorted((p, "cmad", k) for p in points for k in ("0", "1"))
    summary = _rows(out / "summary.csv")
    assert len(summary) == 24 and {s["seeds"] for s in summary} == {"1", "2"}
    # 2 training seeds and 4 evaluation runs: too few for any interval (tools/experiment/stats.py
    # MIN_SAMPLES), and the summary says so rather than printing their range as one
    assert {(s["method"] in spec.LEARNERS, s["interval_over"]) for s in summary} == {
        (True, "none: 2 training seeds"),
        (False, "none: 4 evaluation runs: no interval (needs 5)")}  # fmt: skip
    for s in summary:
        assert math.isnan(float(s[f"{EE}_lo"])) and math.isnan(float(s[f"{EE}_hi"]))
        assert float(s[EE]) > 0
    # the reference policies: untrained, one cell per point, in the summary beside the learners
    refs = [r for r in rows if r["method"] in ("random", "hover", "spread")]
    assert len(refs) == 12
    assert {(r["seed"], r["episodes"], r["train_seed"]) for r in refs} == {("0", "0", "")}
    assert {(s["point"], s["method"]) for s in summary if s["method"] in ("hover", "spread")} == {
        (p, m) for p in points for m in ("hover", "spread")
    }
    assert all(float(s["ee_normalised"]) == 1.0 for s in summary if s["method"] == "cmad")
    stems = {
        "ee_normalised": "fig-ee-normalised",
        "ee": "fig-ee",
        "coverage": "fig-coverage",
        "energy": "fig-energy",
        "fairness_users": "fig-fairness-users",
        "fairness_load": "fig-fairness-load",
        "bits": "fig-bits",
    }
    for name in exp.figures:
        if name != "curves":
            assert (out / f"{stems[name]}.png").stat().st_size > 5_000, name
    for point in points:
        assert (out / "curves" / f"{point}.png").stat().st_size > 5_000
    report = (out / "report.md").read_text()
    assert (
        "## The paper's claims" in report
        and "| EE of CMAD-DDQN vs MADDPG at 8-ee | +65 % |" in report
        and "| EE of CMAD-DDQN vs MADDPG at 8-paper | +65 % |" in report  # each reward set
    )
    ranking = report.split("## The ranking at each point")[1].split("\n## ")[0]
    per_seed = report.split("## Every training seed")[1].split("\n## ")[0]
    for point in points:  # each learner's two seeds, listed
        listed = [ln for ln in per_seed.splitlines() if ln.startswith(f"| {point} | ")]
        assert len(listed) == 3 and all(" | 0, 1 | " in ln for ln in listed)
    chains, pairs = ranking.split("Every pair, the higher")
    for point in points:
        assert sum(ln.startswith(f"| {point} | ") for ln in chains.splitlines()) == 1
        line = next(ln for ln in chains.splitlines() if ln.startswith(f"| {point} | "))
        assert "Hover" in line.split(" | ")[1] and "Spread" in line.split(" | ")[1]  # by EE
        assert sum(ln.startswith(f"| {point} | ") for ln in pairs.splitlines()) == 15  # 6 C 2
    assert "Random, Hover, Spread: reference policies" in ranking
    assert "| 8 | CMAD-DDQN: ee / paper |" in report  # the reward sets, paired
    assert "| 2-ee | CMAD-DDQN vs Hover |" in report  # the floors
    cell = out / "cells" / "8-ee" / "maddpg" / "seed-1"
    greedy = _rows(cell / "greedy.csv")
    assert [int(float(g["episode"])) for g in greedy] == [0, 1, 2, 3]
    assert int(float(greedy[0]["seed"])) == 2_000_000  # greedy runs: neither training nor eval
    assert len(_rows(cell / "curves.csv")) == 3
    # the rerun: every cell is done, nothing in cells/ is touched
    before = _snapshot(out / "cells")
    capsys.readouterr()
    again = run_experiment("uav-count", "smoke", out=out, workers=2, progress=True)
    assert again["computed"] == 0
    assert _snapshot(out / "cells") == before
    assert "36 cells, 36 done, nothing to compute" in capsys.readouterr().err
    assert _rows(out / "cells.csv") == rows


def test_the_report_s_gain_is_the_csv_s(smoke):
    out, _ = smoke
    rows = _rows(out / "cells.csv")

    def ee(method):
        return np.mean(
            [
                float(r["energy_efficiency_bits_per_joule"])
                for r in rows
                if r["point"] == "8-ee" and r["method"] == method
            ]  # fmt: skip
        )

    gain = 100 * (ee("cmad") / ee("mad") - 1)
    line = next(ln for ln in (out / "report.md").read_text().splitlines()
                if ln.startswith("| EE of CMAD-DDQN vs MAD-DDQN at 8-ee |"))  # fmt: skip
    assert line.split("|")[3].strip().startswith(f"{gain:+.1f} % (")


def _group(point, method, ee, coverage=50.0):
    """A made-up method at a point: a learner's values by training seed, a reference's by
    evaluation run (its one cell's mean as its seed-0 value)."""
    learner = method in spec.LEARNERS
    vals = [{EE: e, "coverage_pct": c} for e, c in zip(ee, np.broadcast_to(coverage, len(ee)),
                                                          strict=True)]  # fmt: skip
    if learner:
        return st.Group(point, method, True, dict(enumerate(vals)), {})
    mean = {k: float(np.mean([v[k] for v in vals])) for k in (EE, "coverage_pct")}
    runs = {k: [v[k] for v in vals] for k in (EE, "coverage_pct")}
    return st.Group(point, method, False, {0: mean}, runs)


def test_the_ranking_joins_only_settled_pairs_with_a_strict_sign_and_says_when_it_changes():
    jitter = np.array([1.0, 1.02, 0.98, 1.01, 0.99])
    gs = [
        _group("a2g", "cmad", 100.0 * jitter, coverage=60.0 * jitter),
        _group("a2g", "mad", 100.0 * jitter[::-1], coverage=40.0 * jitter),  # not settled
        _group("a2g", "maddpg", 300.0 * jitter, coverage=45.0 * jitter),
        _group("a2g", "random", 50.0 * jitter, coverage=30.0 * jitter),
        _group("disk", "cmad", 200.0 * jitter),
        _group("disk", "mad", 100.0 * jitter),
        _group("disk", "maddpg", 150.0 * jitter),
        _group("disk", "random", 50.0 * jitter),
    ]
    grp = {(g.point, g.method): g for g in gs}
    assert order(grp, "a2g") in ("MADDPG > CMAD-DDQN ≈ MAD-DDQN > Random",
                                 "MADDPG > MAD-DDQN ≈ CMAD-DDQN > Random")  # fmt: skip
    assert order(grp, "a2g", "coverage_pct") == "CMAD-DDQN > MADDPG > MAD-DDQN > Random"
    rows, pairs, verdict = rankings(grp)
    assert [r.split(" | ")[0] for r in rows] == ["| a2g", "| disk"]
    assert len(pairs) == 12  # 4 C 2 at each point
    assert any(p.startswith("| a2g | MADDPG / CMAD-DDQN | +200.0 % (") for p in pairs)
    assert any(p.startswith("| disk | CMAD-DDQN / MAD-DDQN | +100.0 % (") for p in pairs)
    assert verdict.startswith("The order by mean EE changes between points: ")
    assert "CMAD-DDQN, MADDPG, MAD-DDQN, Random at disk." in verdict
    same = {**{k: v for k, v in grp.items() if k[0] == "a2g"},
            **{("los", m): _group("los", m, v.values(EE)) for (p, m), v in grp.items()
               if p == "a2g"}}  # fmt: skip
    assert rankings(same)[2].startswith("The order by mean EE is the same at every point: ")


def test_cmad_overhead_within_its_bound_while_maddpg_s_grows_with_the_fleet(smoke):
    """From the evaluated runs: a CMAD-DDQN UAV sends to at most K = 6 neighbours, so its bits
    per step stay under K E whatever the fleet; a MADDPG UAV sends to all U - 1 others."""
    out, _ = smoke
    rows = _rows(out / "cells.csv")
    n_users, steps = 80, 10  # the smoke world

    def bits(method, u):
        return [float(r["overhead_bits_per_uav_step"]) for r in rows
                if r["method"] == method and int(r["uavs"]) == u]  # fmt: skip

    for u in (2, 8, 10):
        e_max = 8 * int(telemetry_sizes(u - 1, 0, steps, n_users))
        assert 0 < max(bits("cmad", u)) <= min(6, u - 1) * e_max
        assert set(bits("mad", u)) == {0.0} and set(bits("random", u)) == {0.0}
    maddpg = [np.mean(bits("maddpg", u)) for u in (2, 8, 10)]
    assert maddpg[0] < maddpg[1] < maddpg[2]
    e_min = 8 * int(telemetry_sizes(0, 0, 0, 0, n_last_action=0))
    assert maddpg[2] >= 9 * e_min  # every step, to each of the 9 others
    assert max(bits("cmad", 10)) < min(bits("maddpg", 10))


def test_a_half_trained_cell_resumes_to_the_uninterrupted_result(tmp_path):
    exp = spec.load_experiment("uav-count")
    cell = next(c for c in spec.cells(exp, "smoke", ["cmad"]) if c.point == "2-ee" and c.seed == 1)
    whole = run_cell(cell.recipe(), str(tmp_path / "a"), "test")
    folder = tmp_path / "b" / cell.folder
    train(cell.load(), folder, progress=False, command="test", stop_after=2)  # killed here
    resumed = run_cell(cell.recipe(), str(tmp_path / "b"), "test")
    assert json.loads((folder / "progress.json").read_text())["episodes_done"] == 3
    for key in ("energy_efficiency_bits_per_joule", "coverage_pct", "overhead_bits_per_uav_step"):
        assert resumed[key] == whole[key]
    # the compute counts the stopped run's training episodes too, not this run's alone
    curves = list(csv.DictReader((folder / "curves.csv").open()))
    before = sum(float(r["wall_s"]) for r in curves if int(r["episode"]) < 2)
    assert (resumed["resumed_at_episode"], whole["resumed_at_episode"]) == (2, 0)
    assert before > 0 and whole["cell_wall_s"] == whole["run_wall_s"]
    assert resumed["cell_wall_s"] == pytest.approx(resumed["run_wall_s"] + before, rel=1e-12)


def test_every_shipped_experiment_reads_and_its_cells_match_the_paper_s_design():
    assert spec.available() == [
        "channel", "cmad-mobility", "dublin", "mobility", "study", "uav-count"]  # fmt: skip
    uav = spec.load_experiment("uav-count")
    rewards = ("ee", "paper")  # the second axis of uav-count, mobility and channel
    assert [p.label for p in uav.points()] == [f"{u}-{r}" for u in (2, 4, 6, 8, 10, 12)
                                               for r in rewards]  # fmt: skip
    assert uav.methods == ["cmad", "mad", "maddpg", "random", "hover", "spread"]
    mob = spec.load_experiment("mobility")
    assert [p.scenario for p in mob.points()] == [
        f"paper-{m}" for m in ("static", "gmm", "rw", "rwp") for _ in rewards]  # fmt: skip
    ch = spec.load_experiment("channel")
    assert [p.overrides for p in ch.points()] == [
        [f"channel.model={m}", *reward_overrides(r)] for m in ("a2g", "los", "disk")
        for r in rewards]  # fmt: skip
    cm = spec.load_experiment("cmad-mobility")
    assert cm.methods == ["cmad", "hover", "spread"] and len(cm.points()) == 24
    paper = uav.schedule("paper")
    assert (paper.episodes, paper.steps, paper.runs, paper.set) == (250, 1500, 2000, [])
    for name in spec.available():
        exp = spec.load_experiment(name)
        for sched in ("cpu", "paper"):
            assert exp.schedule(sched).seeds >= 3  # at least 3 training seeds at 8 UAVs
        assert exp.schedule("study").seeds >= 10 and exp.schedule("study").eval_steps == 1500
        if name == "dublin" and not DUBLIN_CSV.is_file():
            continue
        cells = spec.cells(exp, "cpu")
        assert {c.point for c in cells} >= {exp.reference}
        scenarios = {c.point: c.load() for c in cells if c.seed == 0}
        for c in cells:
            s = scenarios[c.point]
            assert s.episodes == 36 and s.world.steps == 200 and s.agent.ddqn.batch_size == 128
    # the same point's training seeds differ, their evaluation runs do not
    a, b = [c for c in spec.cells(uav, "smoke", ["mad"]) if c.point == "8-ee"]
    sa, sb = a.load(), b.load()
    assert sa.seed != sb.seed and a.eval_seed(sa) == b.eval_seed(sb) == 1_000_000


@pytest.mark.skipif(not DUBLIN_CSV.is_file(), reason="the Drumcondra CSV is not at hand")
def test_dublin_cells_read_the_user_positions_from_the_csv(tmp_path):
    exp = spec.load_experiment("dublin")
    cell = spec.cells(exp, "smoke", ["random"])[0]
    group = cell.load().world.users[0]
    assert group.placement == "csv" and Path(group.csv_path) == DUBLIN_CSV
    other = tmp_path / "bins.csv"
    shutil.copy(DUBLIN_CSV, other)
    moved = spec.cells(exp, "smoke", ["random"], csv=str(other))[0]
    assert Path(moved.load().world.users[0].csv_path) == other.resolve()


def test_a_missing_csv_is_refused_naming_the_flag(tmp_path):
    exp = spec.load_experiment("dublin")
    with pytest.raises(ConfigError, match="--csv"):
        spec.cells(exp, "smoke", csv=str(tmp_path / "absent.csv"))


@pytest.mark.parametrize(
    "argv, field, allowed",
    [
        (["teleport"], "experiment", "uav-count"),
        (["uav-count", "--schedule", "fast"], "--schedule", "smoke, cpu, study, paper"),
        (["uav-count", "--methods", "cmad,ppo"], "--methods", "cmad, mad, maddpg, random"),
        (["cmad-mobility", "--methods", "mad"], "--methods", "has only: cmad"),
        (["uav-count", "--workers", "0"], "--workers", ">= 1"),
    ],
)
def test_bad_input_is_refused_naming_the_field_and_nothing_is_written(
    tmp_path, capsys, argv, field, allowed
):
    out = tmp_path / "out"
    assert main(["experiment", *argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert field in err and allowed in err
    assert not out.exists()


def test_a_folder_of_another_experiment_or_schedule_is_refused_untouched(smoke, capsys):
    out, _ = smoke
    before = _snapshot(out)
    assert main(["experiment", "mobility", "--schedule", "smoke", "--out", str(out)]) == 2
    assert (
        "holds the cells of experiment 'uav-count' at schedule 'smoke'" in capsys.readouterr().err
    )
    assert main(["experiment", "uav-count", "--schedule", "cpu", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--out" in err and "not 'uav-count' at 'cpu'" in err
    assert _snapshot(out) == before


def test_a_foreign_folder_or_cell_is_refused_untouched(tmp_path, capsys):
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep")
    before = _snapshot(other)
    assert main(["experiment", "uav-count", "--out", str(other)]) == 2
    assert "not an experiment's folder" in capsys.readouterr().err
    assert _snapshot(other) == before
    # a cell folder made by another recipe (here: more evaluation runs) is not resumed
    out = tmp_path / "exp"
    exp = spec.load_experiment("uav-count")
    cell = spec.cells(exp, "smoke", ["random"])[0]
    (out / cell.folder).mkdir(parents=True)
    manifest = {"experiment": "uav-count", "schedule": "smoke", "schema": spec.SCHEMA}
    (out / "experiment.json").write_text(json.dumps(manifest))
    (out / cell.folder / "cell.json").write_text(json.dumps({**cell.recipe(), "runs": 99}))
    before = _snapshot(out)
    assert main(["experiment", "uav-count", "--methods", "random", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "holds a cell made with other runs" in err
    assert _snapshot(out) == before
    # a campaign folder of another schema (an older commit's layout) is refused, untouched,
    # even when asked only to rebuild its report
    (out / "experiment.json").write_text(json.dumps({**manifest, "schema": 1, "commit": "abc"}))
    before = _snapshot(out)
    for extra in ([], ["--report-only"]):
        assert main(["experiment", "uav-count", "--out", str(out), *extra]) == 2
        err = capsys.readouterr().err
        assert "campaign schema 1 (commit abc)" in err and f"schema {spec.SCHEMA}" in err
    assert _snapshot(out) == before


def test_an_experiment_file_with_an_unknown_method_or_key_is_refused_by_name(tmp_path):
    path = tmp_path / "mine.toml"
    base = 'name = "mine"\n[[axes]]\nname = "uavs"\nkey = "uavs.count"\nvalues = [2]\n'
    path.write_text('methods = ["cmad", "ppo"]\n' + base)
    with pytest.raises(ConfigError, match=r"methods\[1\] = 'ppo'.*'cmad', 'mad'"):
        spec.load_experiment(str(path))
    path.write_text("colour = 1\n" + base)
    with pytest.raises(ConfigError, match="colour.*allowed keys here"):
        spec.load_experiment(str(path))
    path.write_text('reference = "9"\n' + base)
    with pytest.raises(ConfigError, match="reference.*points: 2"):
        spec.load_experiment(str(path))
    # an interval over training seeds needs two: a schedule of one is refused by name
    path.write_text(base + "[schedules.smoke]\nseeds = 1\n")
    with pytest.raises(ConfigError, match="seeds = 1.*>= 2: an interval"):
        spec.load_experiment(str(path)).schedule("smoke")
    path.write_text(base + "deep = " + "[" * 100_000 + "]" * 100_000 + "\n")
    with pytest.raises(ConfigError, match="nest more than"):  # one line, no RecursionError
        spec.load_experiment(str(path))
    rewards = 'name = "mine"\n[[axes]]\nname = "r"\nreward = true\nvalues = ["ee", "joy"]\n'
    path.write_text(rewards)
    with pytest.raises(ConfigError, match=r"values.*'joy'.*reward sets are ee, paper"):
        spec.load_experiment(str(path))
    path.write_text(rewards.replace(', "joy"', "") + 'key = "uavs.count"\n')
    with pytest.raises(ConfigError, match="exactly one of key"):
        spec.load_experiment(str(path))


def test_a_reward_axis_trains_each_point_with_its_reward_set():
    exp = spec.load_experiment("study")
    by_point = {c.point: c for c in spec.cells(exp, "smoke", ["cmad"]) if c.seed == 0}
    ee, paper = by_point["ee"].load(), by_point["paper"].load()
    assert (ee.agent.reward, ee.agent.maddpg.reward) == ("ee", "coverage-range")
    assert (paper.agent.reward, paper.agent.maddpg.reward) == ("paper", "interference-free")
    study = [c for c in spec.cells(exp, "study") if c.method == "cmad"]
    assert len(study) == 20 and study[0].run_steps == 1500 and study[0].load().world.steps == 500
    assert study[0].load_eval().world.steps == 1500


def test_overhead_from_recordings_cmad_within_its_bound_maddpg_grows(tmp_path):
    """Issue 11's overhead claim read from real MCAP recordings (`skycell overhead`), not from
    the evaluator's count: CMAD-DDQN's mean bits per UAV per step stay within the paper's
    bound (U_L - 1) E at every fleet size, while MADDPG's, which sends to every other UAV,
    grow with the number of UAVs."""
    from skycell.tools import scenario as sc
    from skycell.tools.recording.overhead import report
    from skycell.tools.swarm.up import run_up

    got = {}
    for method in ("cmad", "maddpg"):
        for n in (2, 4, 8):
            s = sc.load(
                "paper-gmm",
                [f"method={method}", f"uavs.count={n}", "steps=15", "episodes=1",
                 "users.0.count=60", "users.1.count=60"],
            )  # fmt: skip
            path = tmp_path / f"{method}-{n}.mcap"
            out = run_up(s, transport="local", progress=False, log=str(path))
            r = report(path)
            assert r["complete"] and r["overhead_payload_bits"] == out["overhead_payload_bits"]
            got[method, n] = r
    for n in (2, 4, 8):
        c = got["cmad", n]
        assert 0 < c["overhead_bits_per_uav_step"] <= c["paper_bound_bits_per_uav_step"]
    m = [got["maddpg", n]["overhead_bits_per_uav_step"] for n in (2, 4, 8)]
    assert m[0] < m[1] < m[2]
    assert got["cmad", 8]["overhead_bits_per_uav_step"] < m[2]


def test_a_damaged_campaign_file_is_named_in_one_line_not_a_traceback(smoke, tmp_path, capsys):
    """A cell's eval.json cut short, a greedy.csv with garbage, a progress.json whose
    episodes_done is negative: each refused naming the file, the folder left as it was."""
    import shutil

    out, _ = smoke
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    cell = next(copy.glob("cells/8-ee/cmad/seed-0"))
    damage = [
        (cell / "eval.json", lambda p: p.write_text(p.read_text()[:40]), "is damaged"),
        (cell / "greedy.csv", lambda p: p.write_text(p.read_text() + "x,y\n"), "is damaged"),
    ]
    for path, spoil, words in damage:
        keep = path.read_bytes()
        spoil(path)
        before = _snapshot(copy)
        argv = ["experiment", "uav-count", "--out", str(copy), "--methods", "cmad", "--quiet"]
        if path.name == "greedy.csv":  # read on resume: the cell must be unfinished
            (cell / "eval.json").rename(cell / "eval.json.keep")
            before = _snapshot(copy)
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert str(path) in err and words in err and err.count("\n") == 1, err
        assert "Traceback" not in err and _snapshot(copy) == before
        path.write_bytes(keep)
        if (cell / "eval.json.keep").exists():
            (cell / "eval.json.keep").rename(cell / "eval.json")
    from skycell.tools.experiment.runner import _episodes_done

    (tmp_path / "progress.json").write_text('{"episodes_done": -5}')
    from skycell.agent.checkpoint import CheckpointError

    with pytest.raises(CheckpointError, match=r"episodes_done = -5: must be an int in 0..3"):
        _episodes_done(tmp_path, 3)


def test_summary_digits_absorb_a_last_bit_and_keep_the_rest(tmp_path):
    """summary.csv's floats go to 12 significant digits, so a bound summed in another order on
    another CPU (a difference in the 16th digit) writes the same file; cells.csv's, which the
    report reads back, are written whole."""
    bound = 0.651720961387738
    other = np.nextafter(bound, 1.0)  # one ulp away, as the EPYC and Xeon builds differ
    assert other != bound
    rows = [{"point": "8", "lo": bound, "n": 3, "inf": math.inf}]
    write_csv(tmp_path / "a.csv", rows, digits=12)
    write_csv(tmp_path / "b.csv", [dict(rows[0], lo=float(other))], digits=12)
    assert (tmp_path / "a.csv").read_text() == (tmp_path / "b.csv").read_text()
    got = next(csv.DictReader((tmp_path / "a.csv").open()))
    assert got == {"point": "8", "lo": "0.651720961388", "n": "3", "inf": "inf"}
    write_csv(tmp_path / "c.csv", rows)
    assert next(csv.DictReader((tmp_path / "c.csv").open()))["lo"] == repr(bound)


def test_a_bar_without_an_interval_shows_its_seeds_and_no_whisker():
    """Below 5 seeds a learner's bar gets no whisker (NaN, not a zero-length cap that reads
    as a certain value) and its seeds as dots; a reference's and a settled learner's, none."""
    rows = [{"point": "8-ee", "method": "cmad", EE: v} for v in (1.0, 2.0, 4.0)]
    rows += [{"point": "8-paper", "method": "cmad", EE: 9.0}]
    few = {"point": "8-ee", "method": "cmad", EE: 7 / 3, f"{EE}_lo": math.nan, f"{EE}_hi": math.nan}
    many = dict(few, **{f"{EE}_lo": 2.0, f"{EE}_hi": 3.0})
    ref = dict(few, method="hover")
    assert _seed_values(rows, few, EE) == [1.0, 2.0, 4.0]
    assert _seed_values(rows, many, EE) == [] and _seed_values(rows, ref, EE) == []
    assert _seed_values(rows, few, "ee_normalised") == []  # not in cells.csv
    bars = errors([few, many, None], EE)
    assert np.isnan(bars[:, 0]).all() and np.isnan(bars[:, 2]).all()
    assert np.allclose(bars[:, 1], [7 / 3 - 2.0, 3.0 - 7 / 3])
