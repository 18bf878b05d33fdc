"""No command accepts a flag it ignores (issue 20): the common flags (`--summary-json`,
`--quiet`, `--steps`, `--seed`, `--scenario`, `--set`, `--csv`) walked over every subcommand
the parser has, each pair with a check of its own below, and the ones that write or silence
something run for real on tiny runs.

A new subcommand, or a common flag added to one, fails `test_every_common_flag_has_a_check`
until a check says what the flag does there.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from skycell.tools.cli import COMMANDS, build_parser

COMMON = ("--summary-json", "--quiet", "--steps", "--seed", "--scenario", "--set", "--csv")
SKYCELL = [sys.executable, "-m", "skycell.tools.cli"]
TINY = ["--set", "uavs.count=2", "--set", "users.0.count=10", "--set", "users.1.count=10"]
PROGRESS = re.compile(r"\d+% \d+(\.\d+)?/\d+")  # a line of tools/progress.py


def _flags() -> dict[str, set[str]]:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return {
        name: {o for a in p._actions for o in a.option_strings if o in COMMON}
        for name, p in sub.choices.items()
    }


# Where each common flag's effect is checked: "run" below (a real run, the file written or the
# progress silenced), or the test (elsewhere in the suite) that holds it. --scenario, --set,
# --csv, --seed and --steps go through tools/args.load_scenario for every command that takes
# them (test_scenario.py, test_cli_errors.py); --steps is also checked in the runs below.
SHARED = {"--scenario", "--set", "--csv", "--seed"}
CHECKED: dict[str, set[str]] = {
    "simulate": {"--summary-json", "--quiet", "--steps", *SHARED},
    "up": {"--summary-json", "--quiet", "--steps", *SHARED},
    "train": {"--summary-json", "--quiet", "--steps", *SHARED},
    "eval": {"--summary-json", "--quiet", "--steps", *SHARED},
    "compare": {"--summary-json", "--quiet", "--steps", *SHARED},
    "hub": {"--summary-json", "--quiet", "--steps", *SHARED},
    "ship": {"--steps", "--quiet"},  # test_shipped.py ships with --steps, quietly
    "experiment": {"--csv", "--quiet"},  # test_experiment.py
    "channel-map": {"--scenario", "--set", "--csv", "--seed"},  # test_channel_map.py
    "model-facts": {"--scenario", "--set", "--steps"},  # test_config_promises.py / model_facts
}


def test_every_common_flag_has_a_check():
    found = _flags()
    assert set(found) == set(COMMANDS)
    for name, flags in found.items():
        assert flags == CHECKED.get(name, set()), (name, flags ^ CHECKED.get(name, set()))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


RUNS = {
    "simulate": ["simulate", "--runs", "2", *TINY],
    "up": [
        "up",
        "--transport",
        "local",
        "--agents",
        "2",
        "--method",
        "hover",
        "--no-log",
        *TINY[2:],
    ],  # fmt: skip
    "train": ["train", "--method", "mad", "--episodes", "1", *TINY],
    "eval": ["eval", "--scenario", "paper-gmm", "--method", "hover", "--runs", "2", *TINY],
    "compare": ["compare", "--runs", "2", *TINY],
}


def _run(args: list[str], env: dict[str, str], tmp_path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([*SKYCELL, *args], capture_output=True, text=True, timeout=300,
                          env=env, cwd=tmp_path)  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("command", sorted(RUNS))
def test_summary_json_quiet_and_steps_do_what_they_say(command, tmp_path):
    """--summary-json writes the summary it printed, --steps sets the run length, --quiet
    silences the progress lines that the same run prints without it."""
    env = {**os.environ, "SKYCELL_PROGRESS": "lines"}
    out = tmp_path / "s.json"
    args = [*RUNS[command], "--steps", "12"]
    if command == "train":
        args += ["--out", str(tmp_path / "train")]
    r = _run([*args, "--summary-json", str(out), "--quiet"], env, tmp_path)
    assert r.returncode == 0, r.stderr
    assert not [ln for ln in r.stderr.splitlines() if PROGRESS.search(ln)], r.stderr
    data = json.loads(out.read_text())
    if command == "compare":  # every method's metrics with their CIs
        assert {row["method"] for row in data["rows"]} >= {"random", "hover", "spread"}
        for row in data["rows"]:
            assert row["steps"] == 12 and "energy_efficiency_bits_per_joule_ci95" in row
    elif command == "train":  # the last episode's metrics
        assert data["energy_efficiency_bits_per_joule"] > 0 and "reward_mean" in data
    else:
        assert data["steps"] in (12, 13), data["steps"]  # 13: with the step-0 record
    if command in ("simulate", "eval"):  # without --quiet, the progress is there
        out.unlink()
        loud = _run(args, env, tmp_path)
        assert loud.returncode == 0, loud.stderr
        assert [ln for ln in loud.stderr.splitlines() if PROGRESS.search(ln)], loud.stderr
        assert not out.exists()  # and no file without --summary-json


@pytest.mark.slow
@pytest.mark.parametrize("quiet", [True, False])
def test_the_hub_writes_its_summary_json_and_ends_its_log_with_the_table(quiet, tmp_path):
    """--summary-json written; --quiet: nothing on stdout; else the log ends with the table
    `skycell up` prints (tools/summary.format_table of that very summary). The agent's log of
    a normal end holds no warning (it used to say `hub token gone`)."""
    from skycell.tools.summary import format_table

    port = _free_port()
    out = tmp_path / "hub.json"
    hub = subprocess.Popen(
        [*SKYCELL, "hub", "--insecure", "--agents", "1", "--method", "hover", "--steps", "12",
         "--listen", f"tcp/127.0.0.1:{port}", "--summary-json", str(out),
         *(["--quiet"] if quiet else []), *TINY[2:]],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    agent = subprocess.run(
        [*SKYCELL, "agent", "--insecure", "--mode", "client", "--listen", "none",
         "--connect", f"tcp/127.0.0.1:{port}", "--join-timeout", "60"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    stdout, stderr = hub.communicate(timeout=120)
    assert hub.returncode == 0 and agent.returncode == 0, stderr + agent.stderr
    data = json.loads(out.read_text())
    assert data["steps"] in (12, 13) and data["agents"] == 1
    if quiet:
        assert stdout.strip() == ""  # neither the JSON line nor the table
    else:
        table = format_table(data, "hub paper-gmm: 1 agents, hover")
        assert stdout.rstrip("\n").endswith(table), stdout
    # (but the one loud line --insecure always prints)
    warnings = [
        ln for ln in agent.stderr.splitlines() if "WARNING" in ln and "--insecure" not in ln
    ]
    assert warnings == [], agent.stderr
