"""The committed campaign (results/study-study, issue 19) rebuilds from its own files: the
tables and report a clone regenerates with `--report-only` are the committed ones to the
byte, its cells.sha256.json lists every committed cell file and matches it, and
docs/RESULTS.md's table of the study quotes those cells."""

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
STUDY = ROOT / "results" / "study-study"
pytestmark = pytest.mark.skipif(not (STUDY / "experiment.json").is_file(), reason="no campaign")


def test_the_committed_report_rebuilds_from_the_committed_cells(tmp_path):
    copy = tmp_path / "study-study"
    shutil.copytree(STUDY, copy)
    for name in TABLES:
        (copy / name).unlink()
    res = run_experiment("study", "study", out=copy, progress=False, report_only=True)
    assert res["computed"] == 0 and res["cells"] == 66
    for name in TABLES:
        assert (copy / name).read_text() == (STUDY / name).read_text(), name


def test_the_committed_manifest_lists_and_matches_every_committed_cell_file():
    """A silently edited eval.json would change the rebuilt report with it: the manifest is
    what the rebuild checks, so it must cover every file under cells/ and nothing else."""
    sums = json.loads((STUDY / files.CELLS_MANIFEST).read_text())
    assert sums["format"] == files.CELLS_FORMAT
    done = files.finished(STUDY)
    assert len(done) >= 1
    cells = (STUDY / "cells").rglob("*.*")
    on_disk = {
        p.relative_to(STUDY).as_posix() for p in cells if p.suffix != ".png"
    }  # plots: ignored
    assert sorted(sums["sha256"]) == sorted({files.MANIFEST, *on_disk})
    assert sorted(sums["sha256"]) == sorted(files.campaign_files(STUDY, done))
    assert files.check(STUDY, done, allow=False) is True  # every hash as the file is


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
