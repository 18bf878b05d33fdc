"""How often an id may be bound to a new session, and how much of it the hub records.

The hub gives an id to a new session when its holder's liveliness token is gone (a restarted
agent rejoins with its id; docs/ZENOH.md, "Membership"). The session a Join names is the
sender's claim, so one process holding agent j's certificate could bind j to a new "session"
with every put while agent j was gone: issue 23 measured 5,000 binds in 5 s, a summary.json of
3.1 MB and 9,999 log lines. Two bounds stop that:

- `RebindLimit`: each id has a bucket of `REBIND_BURST` binds that refills one every
  `REBIND_EVERY_S` seconds. A Join that finds the bucket empty is refused (counted, the
  `Join/rebind_rate` rejection, logged at the RejectLog's rate); the real agent's own Join,
  repeated every 0.5 s, gets in as soon as the bucket refills. A restart costs one bind.
- `EventBudget`: the `join` and `report_lost` events (in the summary's `events`, the
  recording and the log) are kept for at most `EVENTS_PER_ID` sessions of each id; the rest are
  counted in the summary's `suppressed_events` (kind -> id -> count), so the summary and the log
  grow by a bounded amount per id whatever a member does.

What each bind still costs is one entry per session (the hub's session table and its report
fence), at most one per `REBIND_EVERY_S` seconds per id once the burst is spent: an hour of a
sustained attack on one id is 1,800 entries of about 200 bytes.
"""

from __future__ import annotations

import time
from collections.abc import Callable

REBIND_BURST = 4  # binds of one id in a row: the first join and three quick restarts
REBIND_EVERY_S = 2.0  # then one more every this many seconds
EVENTS_PER_ID = 16  # join / report_lost events kept per id; the rest are counted


class RebindLimit:
    """A bucket of binds per id (see the module's docstring)."""

    def __init__(
        self,
        burst: int = REBIND_BURST,
        every_s: float = REBIND_EVERY_S,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.burst = float(burst)
        self.every_s = every_s
        self.clock = clock
        self._tokens: dict[int, float] = {}
        self._stamp: dict[int, float] = {}
        self.refused: dict[int, int] = {}  # id -> Joins refused for binding too often

    def allow(self, j: int) -> bool:
        """Whether id `j` may be bound to a new session now (a yes takes one bind)."""
        now = self.clock()
        last = self._stamp.get(j, now)
        tokens = min(self.burst, self._tokens.get(j, self.burst) + (now - last) / self.every_s)
        self._stamp[j] = now
        if tokens < 1.0:
            self._tokens[j] = tokens
            self.refused[j] = self.refused.get(j, 0) + 1
            return False
        self._tokens[j] = tokens - 1.0
        return True


class EventBudget:
    """At most `per_id` events of each kind per id are recorded; the rest counted."""

    def __init__(self, per_id: int = EVENTS_PER_ID):
        self.per_id = per_id
        self._kept: dict[tuple[str, int], int] = {}
        self.suppressed: dict[str, dict[int, int]] = {}

    def take(self, kind: str, j: int) -> bool:
        """True if this event of `kind` for id `j` is to be recorded, else counts it."""
        n = self._kept.get((kind, j), 0)
        if n < self.per_id:
            self._kept[(kind, j)] = n + 1
            return True
        by_id = self.suppressed.setdefault(kind, {})
        by_id[j] = by_id.get(j, 0) + 1
        return False
