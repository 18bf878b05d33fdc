"""A fixed seeded run's summary, recorded before the layout work of issue 12, must hold after
it bit for bit, on both transports: moving code is not allowed to move a single number.

tests/data/golden_up_cmad.json was written by the command below (in-process) at commit
03b3535, world model v2; the Zenoh run of the same seed gave the very same summary. Only the
wall-clock keys are left out. Regenerate it only when the model itself changes, and say so.
The learners' reward became a choice later (agent.reward); the run names the paper's, the one
the file was made with, and must still give it bit for bit.

Floats are compared to 1e-6 relative, everything else exactly: numpy's vectorised log and exp
kernels round differently by CPU (AVX-512 or AVX2), and an AMD EPYC reproduces the file's
total bits to 2e-8 relative, with the same coverage, energy and overhead to the bit. A change
of the model or of a draw moves numbers by far more.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

GOLDEN = Path(__file__).parent / "data" / "golden_up_cmad.json"
ARGS = [
    "up",
    "--agents",
    "4",
    "--method",
    "cmad",
    "--steps",
    "40",
    "--episodes",
    "2",
    "--seed",
    "7",
    "--set",
    "users.0.count=100",
    "--set",
    "users.1.count=100",
    "--set",
    "ddqn.batch_size=32",
    "--set",
    "ddqn.learning_starts=32",
    "--set",
    "reward=paper",  # the reward the file was made with (issue 18 made "ee" the default)
    "--set",
    "state.neighbours=distance",  # and the state (the bearing form became the default)
    "--learn",
    "--no-log",
    "--quiet",
]
WALL_CLOCK = {"steps_per_second", "wall_s", "transport"}


@pytest.mark.parametrize("transport", ["local", "zenoh"])
def test_seeded_run_summary_is_what_it_was(transport, tmp_path):
    out = tmp_path / "s.json"
    cmd = [sys.executable, "-m", "skycell.tools.cli", *ARGS, "--transport", transport]
    res = subprocess.run(
        [*cmd, "--summary-json", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    got = json.loads(out.read_text())
    want = json.loads(GOLDEN.read_text())
    assert not set(want) & WALL_CLOCK
    # every key of the in-process summary (Zenoh's adds its own timing and session keys)
    assert_same({k: got.get(k) for k in want}, want)


def assert_same(got, want, where: str = "summary") -> None:
    """Equal, floats to 1e-6 relative (the module docstring says why)."""
    if isinstance(want, float) and isinstance(got, float):
        assert got == pytest.approx(want, rel=1e-6), where
    elif isinstance(want, dict) and isinstance(got, dict):
        assert got.keys() == want.keys(), where
        for k in want:
            assert_same(got[k], want[k], f"{where}.{k}")
    elif isinstance(want, list) and isinstance(got, list):
        assert len(got) == len(want), where
        for i, (g, w) in enumerate(zip(got, want, strict=True)):
            assert_same(g, w, f"{where}[{i}]")
    else:
        assert got == want, where
