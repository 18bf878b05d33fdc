"""`skycell experiment`: a tiny sweep trains, evaluates, tabulates and plots every point."""

from __future__ import annotations

import csv

import pytest

from skycell.protocol.config import ConfigError
from skycell.tools.cli import main
from skycell.tools.experiment import sweep_points

TINY = [
    "--episodes",
    "2",
    "--steps",
    "10",
    "--runs",
    "5",
    "--quiet",
    "--set",
    "users.0.count=40",
    "--set",
    "users.1.count=40",
    "--set",
    "ddqn.batch_size=8",
    "--set",
    "ddqn.learning_starts=8",
]


def test_uav_sweep_writes_results_and_figures_and_skips_done_points(tmp_path):
    out = tmp_path / "exp"
    args = [
        "experiment",
        "--sweep",
        "uavs",
        "--values",
        "2,3",
        "--methods",
        "cmad,random",
        "--out",
        str(out),
        *TINY,
    ]
    assert main(args) == 0
    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["point"], r["method"]) for r in rows] == [
        ("2", "cmad"),
        ("2", "random"),
        ("3", "cmad"),
        ("3", "random"),
    ]
    for r in rows:
        if r["method"] == "cmad":
            assert float(r["ee_normalised"]) == 1.0
            assert float(r["overhead_bits_per_uav_step"]) > 0
        else:
            assert float(r["overhead_bits_per_uav_step"]) == 0.0
        assert float(r["energy_efficiency_bits_per_joule_ci95"]) >= 0
    for name in (
        "ee_normalised",
        "energy_efficiency_bits_per_joule",
        "coverage_pct",
        "total_energy_j",
        "fairness_users",
        "overhead_bits_per_uav_step",
    ):
        assert (out / f"uavs-{name}.png").stat().st_size > 5_000
    assert (out / "uavs-2" / "cmad" / "checkpoint").is_dir()
    # a second run reuses every finished point: same table, nothing retrained
    stamp = (out / "uavs-2" / "cmad" / "eval.json").stat().st_mtime_ns
    assert main(args) == 0
    assert (out / "uavs-2" / "cmad" / "eval.json").stat().st_mtime_ns == stamp
    with open(out / "results.csv") as f:
        assert list(csv.DictReader(f)) == rows


def test_mobility_sweep_maps_models_to_scenarios_and_refuses_unknown_ones():
    pts = sweep_points("mobility", ["static", "gmm"], "paper-gmm")
    assert [(p.label, p.scenario) for p in pts] == [
        ("static", "paper-static"),
        ("gmm", "paper-gmm"),
    ]
    with pytest.raises(ConfigError, match="mobility models are"):
        sweep_points("mobility", ["teleport"], "paper-gmm")
