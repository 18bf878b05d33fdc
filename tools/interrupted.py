"""A run stopped by a signal, with what it had done so far.

`skycell up` stopped by SIGTERM or SIGINT stops its swarm, takes the hub's summary of the steps
run so far (marked "interrupted": the signal's name) and raises `Interrupted`; the command line
writes that summary to --summary-json and exits 128 + the signal's number (130 for SIGINT, 143
for SIGTERM), as a shell reports a process the signal ended. A KeyboardInterrupt, so code that
already cleans up on Ctrl-C does the same here.
"""

from __future__ import annotations

import json
import signal
from pathlib import Path
from typing import Any


class Interrupted(KeyboardInterrupt):
    """The run was stopped by `signum`; `summary` is its summary so far."""

    def __init__(self, signum: int, summary: dict[str, Any]):
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)
        self.summary = summary

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name

    @property
    def exit_status(self) -> int:
        return 128 + self.signum


def summary_so_far(path: Path, signum: int) -> dict[str, Any]:
    """The summary the stopped hub wrote at `path`, marked with the signal that stopped the
    run; a stub saying so where the hub had none yet (stopped before step 0)."""
    name = signal.Signals(signum).name
    try:
        out = json.loads(path.read_text())
    except (OSError, ValueError):
        out = {"steps": 0}
    if not isinstance(out, dict):
        out = {"steps": 0}
    out["interrupted"] = name
    return out
