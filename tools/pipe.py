"""A command whose output is piped into one that stops reading early (`skycell overhead RUN.mcap
| head`): the next write to stdout raises BrokenPipeError, and so would Python's own flush of
stdout at exit. `stdout_gone()` points stdout at /dev/null so that exit is quiet, and gives the
exit status a process ended by SIGPIPE reports, 141, which is what the shell shows for
`yes | head`."""

from __future__ import annotations

import os
import signal
import sys


def stdout_gone() -> int:
    """Call in `except BrokenPipeError`: stdout goes to /dev/null; returns 128 + SIGPIPE."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):  # no stdout to point anywhere
        pass
    return 128 + signal.SIGPIPE
