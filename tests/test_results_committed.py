"""The committed campaign (results/study-study, issue 19) rebuilds from its own files: the
tables and report a clone regenerates with `--report-only` are the committed ones to the
byte, and docs/RESULTS.md's table of the study quotes those cells."""

from __future__ import annotations

import csv
import re
import shutil
from pathlib import Path

import pytest

from skycell.tools.experiment import TABLES, run_experiment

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
