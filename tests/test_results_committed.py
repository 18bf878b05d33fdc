"""The committed campaigns (results/*/, issue 19) rebuild from their own files: the tables
and report a clone regenerates with `--report-only` are the committed ones to the byte, each
folder's cells.sha256.json lists every committed cell file and matches it, and docs/RESULTS.md
quotes those cells and reports."""

from __future__ import annotations

import csv
import json
import re
import shutil
from pathlib import Path

import pytest

from skycell.tools.experiment import files
from skycell.tools.experiment.runner import TABLES, run_experiment

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results"
STUDY = RESULTS / "study-study"
CAMPAIGNS = sorted(p.parent for p in RESULTS.glob("*/experiment.json"))
pytestmark = pytest.mark.skipif(not CAMPAIGNS, reason="no campaign committed")


@pytest.mark.parametrize("folder", CAMPAIGNS, ids=lambda p: p.name)
def test_the_committed_report_rebuilds_from_the_committed_cells(tmp_path, folder):
    manifest = json.loads((folder / "experiment.json").read_text())
    assert folder.name == f"{manifest['experiment']}-{manifest['schedule']}"
    copy = tmp_path / folder.name
    shutil.copytree(folder, copy)
    for name in TABLES:
        (copy / name).unlink()
    res = run_experiment(
        manifest["experiment"], manifest["schedule"], out=copy, progress=False, report_only=True
    )
    assert res["computed"] == 0
    assert res["cells"] - res["missing"] == len(files.finished(folder))
    if folder == STUDY:
        assert res["missing"] == 0 and res["cells"] == 66  # the study is complete
    for name in TABLES:
        assert (copy / name).read_text() == (folder / name).read_text(), name


@pytest.mark.parametrize("folder", CAMPAIGNS, ids=lambda p: p.name)
def test_the_committed_manifest_lists_and_matches_every_committed_cell_file(folder):
    """A silently edited eval.json would change the rebuilt report with it: the manifest is
    what the rebuild checks, so it must cover every file under cells/ and nothing else."""
    sums = json.loads((folder / files.CELLS_MANIFEST).read_text())
    assert sums["format"] == files.CELLS_FORMAT
    done = files.finished(folder)
    assert len(done) >= 1
    cells = (folder / "cells").rglob("*.*")
    on_disk = {
        p.relative_to(folder).as_posix() for p in cells if p.suffix != ".png"
    }  # plots: ignored
    assert sorted(sums["sha256"]) == sorted({files.MANIFEST, *on_disk})
    assert sorted(sums["sha256"]) == sorted(files.campaign_files(folder, done))
    assert files.check(folder, done, allow=False) is True  # every hash as the file is


def test_results_md_quotes_the_committed_cells():
    rows = {
        (r["point"], r["method"], r["seed"]): r
        for r in csv.DictReader((STUDY / "cells.csv").open())
    }
    text = (ROOT / "docs" / "RESULTS.md").read_text()
    section = text[: text.index("# World v2")]
    quoted = re.findall(
        r"^\| (ee|paper|\(both\)) \| ([^|]+) \| (\d+) \| ([\d,]+) ± ([\d,]+) \| ([\d.]+) \|",
        section,
        flags=re.M,
    )
    names = {"CMAD-DDQN": "cmad", "MAD-DDQN": "mad", "MADDPG": "maddpg"}
    refs = {k for k in rows if k[1] in ("random", "hover", "spread") and k[0] == "ee"}
    assert len(quoted) == len(rows) - len(refs)  # every cell, the references once
    for point, method, seed, ee, ci, cov in quoted:
        r = rows[
            "ee" if point == "(both)" else point, names.get(method.strip(), method.strip()), seed
        ]
        assert int(ee.replace(",", "")) == round(float(r["energy_efficiency_bits_per_joule"]))
        ci95 = float(r["energy_efficiency_bits_per_joule_ci95"])
        assert int(ci.replace(",", "")) == round(ci95)
        assert float(cov) == round(float(r["coverage_pct"]), 1)


def test_results_md_quotes_every_other_campaign_s_report_as_committed():
    """The sections on the other campaigns quote their report.md's tables, each table after
    a marker naming the report: every row quoted must be a row of that report as committed,
    and every committed campaign is quoted somewhere."""
    text = (ROOT / "docs" / "RESULTS.md").read_text()
    quotes = re.findall(
        r"^<!-- quoted from (results/[\w.-]+)/report\.md -->\n((?:\|.*\n)+)", text, flags=re.M
    )
    for folder, rows in quotes:
        report = set((ROOT / folder / "report.md").read_text().splitlines())
        for row in rows.splitlines():
            assert row in report, (folder, row)
    quoted = {folder for folder, _ in quotes}
    others = {f"results/{p.name}" for p in CAMPAIGNS if p != STUDY}
    assert quoted == others
