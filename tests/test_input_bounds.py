"""Unbounded inputs (issue 23, item 9): each count a user gives has a range, and a value outside
it ends in one line naming the field and the range, exit status 2, at once and before any
memory or file is spent on it. Before: `simulate --runs 1000000000` died of MemoryError after
4.6 GB, `--steps 10**12` was accepted, `credentials init --agents 1000000` wrote 130k files
(scenarios stop at 1,000 UAVs) and a 100,000-deep TOML array gave a RecursionError 3,000 lines
long. Every test runs the real CLI as a subprocess, as tests/test_cli_errors.py does."""

from __future__ import annotations

import sys
import time

import pytest
from test_cli_errors import refused, run

from skycell.protocol.config import MAX_TOML_DEPTH, ConfigError, parse_override
from skycell.tools import scenario as sc


def quick(*args: str) -> str:
    t0 = time.monotonic()
    r = run(*args, timeout=60)
    assert time.monotonic() - t0 < 30, "not refused at once"
    return r


def test_runs_has_a_ceiling():
    refused(quick("simulate", "--runs", "1000000000"), "--runs", "1..10000")
    refused(quick("eval", "--method", "hover", "--runs", "10001"), "--runs", "1..10000")
    refused(quick("model-facts", "--runs", "1000000000"), "--runs", "1..10000")
    refused(quick("model-facts", "--steps", str(10**12)), "--steps", "1..1000000")


def test_steps_and_episodes_have_a_ceiling():
    refused(quick("simulate", "--steps", str(10**12)), "steps", "1..1000000")
    refused(quick("simulate", "--set", "episodes=1000000"), "episodes", "1..100000")


def test_credentials_stop_at_a_scenarios_largest_fleet(tmp_path):
    d = tmp_path / "creds"
    refused(quick("credentials", "init", str(d), "--agents", "1000000"), "--agents", "1..1000")
    refused(quick("credentials", "init", str(d), "--days", "100000"), "--days", "1..3650")
    assert not d.exists()  # nothing written


def test_a_deeply_nested_toml_file_is_one_line(tmp_path):
    f = tmp_path / "deep.toml"
    f.write_text("x = " + "[" * 100_000 + "]" * 100_000 + "\n")
    line = refused(quick("simulate", "--scenario", str(f)), "--scenario", str(f), "0..32")
    assert len(line) < 300
    # under Python's recursion limit but past the bound: the same line
    f.write_text("x = " + "[" * 100 + "]" * 100 + "\n")
    refused(quick("simulate", "--scenario", str(f)), "--scenario", "0..32")


def test_nesting_bound_in_process():
    """The scenario loader and --set refuse past MAX_TOML_DEPTH and take what reaches it."""
    deep = "[" * (MAX_TOML_DEPTH + 1) + "]" * (MAX_TOML_DEPTH + 1)
    with pytest.raises(ConfigError, match="--set"):
        parse_override(f"seed={deep}")
    ok = "[" * MAX_TOML_DEPTH + "]" * MAX_TOML_DEPTH
    assert parse_override(f"x={ok}")[0] == ["x"]
    with pytest.raises(ConfigError, match="--set"):
        parse_override("x=" + "[" * 50_000 + "]" * 50_000)
    assert sc.load("paper-gmm").world.steps >= 1  # every shipped scenario is well inside


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q", "-n", "0"]))
