"""Zenoh key expressions of the protocol, built in one place.

Zenoh puts the whole key on the wire with every unbatched put (wire bytes = payload + key length +
7: docs/ZENOH.md, "Wire bytes"), and telemetry is the control overhead the paper measures, so keys
are a short prefix plus one-letter channels. Building them only through these functions keeps hub,
agents, tests and the byte accounting agreeing on the exact strings.

    hub -> agent j       observation   {prefix}/o/{j}
    agent j -> hub       action        {prefix}/a/{j}
    any -> agent k       telemetry     {prefix}/t/{k}   (the sender is inside the payload)
    agent j -> agent k   telemetry     {prefix}/t/{k}/{j}  (secure swarms: the key names the
                                                         sender too, so access control binds
                                                         it to agent-j's certificate)
    agent -> hub         join          {prefix}/j
    agent j -> hub       join, leave   {prefix}/j/{j}   (secure swarms: the id is the
                                                         certificate's; protocol/security.py)
    hub -> joiner        welcome       {prefix}/w/{session}  (secure swarms: {prefix}/w/{j})
    hub -> all           end           {prefix}/e
    agent j              liveliness    {prefix}/l/{j}
    the hub              liveliness    {prefix}/h       (agents leave when it is gone)
    agent j -> hub       reports       {prefix}/x/{j}   (telemetry rows, end-of-run report:
                                                         protocol/reports.py; Zenoh only)
"""

from __future__ import annotations

import re
from dataclasses import dataclass

DEFAULT_PREFIX = "sc"

# A session id goes into a key, so it must not contain "/" or Zenoh's wildcard and verbatim
# characters; Zenoh's own ids (hex) and uuids fit.
SESSION_RE = re.compile(r"[A-Za-z0-9_.\-]{1,64}")
_PREFIX_RE = re.compile(r"[A-Za-z0-9_.\-]+(/[A-Za-z0-9_.\-]+)*")


def _check_id(j: int) -> int:
    if type(j) is not int or j < 0:
        raise ValueError(f"agent id must be an int >= 0, got {j!r}")
    return j


def check_session(session: str) -> str:
    """Refuses a session id that would break or widen a key expression."""
    if type(session) is not str or SESSION_RE.fullmatch(session) is None:
        raise ValueError(f"session id must match {SESSION_RE.pattern}, got {session!r}")
    return session


@dataclass(frozen=True, slots=True)
class Keys:
    """The key expressions under one prefix; the prefix lets several swarms share a router."""

    prefix: str = DEFAULT_PREFIX

    def __post_init__(self) -> None:
        if type(self.prefix) is not str or _PREFIX_RE.fullmatch(self.prefix) is None:
            raise ValueError(
                f"key prefix must be non-empty chunks of [A-Za-z0-9_.-] joined by '/', "
                f"got {self.prefix!r}"
            )

    def obs(self, j: int) -> str:
        return f"{self.prefix}/o/{_check_id(j)}"

    def action(self, j: int) -> str:
        return f"{self.prefix}/a/{_check_id(j)}"

    def telemetry(self, k: int) -> str:
        return f"{self.prefix}/t/{_check_id(k)}"

    def telemetry_from(self, k: int, j: int) -> str:
        """Telemetry for k from j (secure swarms: the sender is in the key as well)."""
        return f"{self.prefix}/t/{_check_id(k)}/{_check_id(j)}"

    def telemetry_for(self, k: int) -> str:
        """What agent k subscribes to in a secure swarm: its telemetry from every sender."""
        return f"{self.prefix}/t/{_check_id(k)}/*"

    def sender_of(self, key: str, k: int) -> int | None:
        """j in a key `telemetry_from(k, j)`, else None."""
        head = f"{self.prefix}/t/{k}/"
        if not key.startswith(head):
            return None
        return _parse_id(key[len(head) :])

    def join(self) -> str:
        return f"{self.prefix}/j"

    def join_as(self, j: int) -> str:
        """Agent j's join and leave key in a secure swarm (only agent-j's certificate may
        put on it)."""
        return f"{self.prefix}/j/{_check_id(j)}"

    def all_joins(self) -> str:
        return f"{self.prefix}/j/*"

    def welcome(self, session: str) -> str:
        return f"{self.prefix}/w/{check_session(session)}"

    def end(self) -> str:
        return f"{self.prefix}/e"

    def live(self, j: int) -> str:
        return f"{self.prefix}/l/{_check_id(j)}"

    def hub_live(self) -> str:
        return f"{self.prefix}/h"

    def report(self, j: int) -> str:
        return f"{self.prefix}/x/{_check_id(j)}"

    # Subscriptions that cover every agent (the hub's side); "/**" is the one wildcard form the
    # in-process bus supports, and it means the same in Zenoh.
    def all_obs(self) -> str:
        return f"{self.prefix}/o/**"

    def all_actions(self) -> str:
        return f"{self.prefix}/a/**"

    def all_telemetry(self) -> str:
        return f"{self.prefix}/t/**"

    def all_live(self) -> str:
        return f"{self.prefix}/l/**"

    def all_reports(self) -> str:
        return f"{self.prefix}/x/**"

    def agent_of(self, key: str, channel: str) -> int | None:
        """The agent id in a per-agent key of `channel` ("o", "a", "t", "l", "x", "j"), or
        None.

        Receivers cross-check it against the id inside the payload, so one agent cannot speak
        on another's key unnoticed."""
        head = f"{self.prefix}/{channel}/"
        if not key.startswith(head):
            return None
        return _parse_id(key[len(head) :])


def _parse_id(tail: str) -> int | None:
    if not tail.isdigit() or not tail.isascii() or (len(tail) > 1 and tail[0] == "0"):
        return None
    return int(tail)


DEFAULT_KEYS = Keys()


def obs(j: int, prefix: str = DEFAULT_PREFIX) -> str:
    return Keys(prefix).obs(j) if prefix != DEFAULT_PREFIX else DEFAULT_KEYS.obs(j)


def action(j: int, prefix: str = DEFAULT_PREFIX) -> str:
    return Keys(prefix).action(j) if prefix != DEFAULT_PREFIX else DEFAULT_KEYS.action(j)


def telemetry(k: int, prefix: str = DEFAULT_PREFIX) -> str:
    return Keys(prefix).telemetry(k) if prefix != DEFAULT_PREFIX else DEFAULT_KEYS.telemetry(k)


def join(prefix: str = DEFAULT_PREFIX) -> str:
    return Keys(prefix).join()


def welcome(session: str, prefix: str = DEFAULT_PREFIX) -> str:
    return Keys(prefix).welcome(session)


def end(prefix: str = DEFAULT_PREFIX) -> str:
    return Keys(prefix).end()


def live(j: int, prefix: str = DEFAULT_PREFIX) -> str:
    return Keys(prefix).live(j)
