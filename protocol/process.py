"""What the hub and agent processes do alike as OS processes: their `ps` title, their exit."""

from __future__ import annotations

import logging
import os
import sys


def set_title(title: str) -> None:
    """Name this process in `ps` and /proc/<pid>/cmdline ("skycell hub", "skycell agent 3")
    instead of N identical `python -m ...` lines.

    SPT_NOENV keeps setproctitle to the argv area: without it the title grows over the
    environment block, and /proc/<pid>/environ (where tools and tests find a swarm's processes
    by a variable they set) reads garbage. Every title here fits the argv it replaces."""
    os.environ.setdefault("SPT_NOENV", "1")
    from setproctitle import setproctitle

    setproctitle(title)


def fast_exit(rc: int) -> None:
    """End the process now, its bus closed and its files written: the interpreter's own
    teardown (torch, the Zenoh runtime) costs about a second per process."""
    sys.stdout.flush()
    sys.stderr.flush()
    logging.shutdown()
    os._exit(rc)


def open_failure(who: str, exc: BaseException, listen: list[str] | None) -> str:
    """One line for a Zenoh session that would not open (a port already bound is the usual
    one), instead of Zenoh's error with its Rust source locations."""
    text = str(exc)
    if "Address already in use" in text or "os error 98" in text:
        where = next((e for e in listen or [] if e.split("/")[-1] in text), None) or text
        return (
            f"skycell {who}: error: --listen {where}: address already in use (another hub or "
            "swarm on that port?); give a free port"
        )
    first = text.split(" at /")[0].strip()  # Zenoh appends where in its source it failed
    return f"skycell {who}: error: cannot open the Zenoh session: {first}"
