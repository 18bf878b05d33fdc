"""What the hub and agent processes do alike as OS processes: their `ps` title, how they open
their Zenoh session (`open_member`), how they are stopped (`Stop`, `StopReason`, the signals)
and how they exit."""

from __future__ import annotations

import enum
import logging
import os
import signal
import sys
from collections.abc import Callable
from typing import Any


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


class StopReason(enum.Enum):
    """Why a hub or an agent process ends before its run does; the value is what its log, its
    exit and the summary's `interrupted` say."""

    SIGTERM = "SIGTERM"
    SIGINT = "SIGINT"
    PARENT_GONE = "parent gone"  # the hub's parent (`skycell up`) died (--exit-with-parent)
    HUB_GONE = "hub gone"  # an agent's hub vanished for longer than its grace
    FORGED_END = "forged End"  # an End this hub did not send arrived (--insecure)

    @property
    def signalled(self) -> bool:
        return self in (StopReason.SIGTERM, StopReason.SIGINT)


class Stop(Exception):
    """Raised out of a process's loop to end it for `reason`."""

    def __init__(self, reason: StopReason) -> None:
        super().__init__(reason.value)
        self.reason = reason


def on_stop_signals(stop: Callable[[StopReason], None]) -> None:
    """SIGTERM and SIGINT call `stop(reason)`. It runs in a signal handler between two
    bytecodes of the loop, so it only records the reason and wakes the bus; the loop raises
    `Stop` at its next check."""

    def handler(signum: int, _frame: Any) -> None:
        stop(StopReason(signal.Signals(signum).name))

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def open_member(
    who: str,
    creds: Any,
    mode: str,
    listen: list[str],
    connect: list[str],
    *,
    n_agents: int,
    prefix: str,
    lease_s: float,
    router: bool,
    connect_timeout_ms: int | None = None,
    retry_s: float = 0.0,
    max_message_bytes: int | None = None,
) -> Any:
    """A swarm member's open Zenoh session (a `ZenohBus`), the same way for the hub and an
    agent: the endpoints checked against the transport (tls/ with credentials, tcp/ without),
    the access control of `creds` (protocol/security.Credentials, or None: --insecure) for
    `n_agents` in the router layout or not, the session configuration, the session. One that
    will not open (a port in use, a bad endpoint) ends the process: one line, status 2."""
    from skycell.protocol.keys import Keys
    from skycell.protocol.security import check_endpoints, session_security
    from skycell.protocol.zenoh_bus import ZenohBus, zenoh_config

    secure = creds is not None
    check_endpoints(listen, secure, "--listen")
    check_endpoints(connect, secure, "--connect")
    sec = session_security(creds, Keys(prefix), n_agents, router) if secure else None
    cfg = zenoh_config(
        mode, listen=listen, connect=connect, lease_s=lease_s,
        connect_timeout_ms=connect_timeout_ms, security=sec, max_message_bytes=max_message_bytes,
    )  # fmt: skip
    try:
        return ZenohBus.open(cfg, retry_s=retry_s)
    except Exception as exc:  # noqa: BLE001 - zenoh.ZError: a port in use, a bad endpoint
        print(open_failure(who, exc, listen), file=sys.stderr)
        fast_exit(2)
