"""The hub's checks of what a member reports against what the hub saw itself.

A member's report (protocol/reports.py) is decoded and typed like any message (`decode_report`:
a string where a count goes refuses it). What types cannot tell is whether a figure is true:
an agent holding a member's certificate could claim a trillion missed telemetry messages, a
negative rejection count, 2**31 bytes per telemetry message or 1e300 s of compute, and every
one of those would be summed into the run's headline figures. `ReportFence` holds each figure
against what the hub knows without trusting anyone:

- **Telemetry rows** (the overhead figures are built from them): every row is at a step the
  hub published to that session (after it joined, no later than the hub's last step), after
  the rows the session reported before (no step is reported twice), at most one message per
  receiver per step, to a receiver the hub's own observation of that step told the sender to
  send to (its `audience`, for the last `WINDOW` steps; the whole fleet for a global method),
  a payload between the smallest and the largest Telemetry the codec can encode for the fleet,
  and exactly the wire bytes the accounting's model gives for that payload on that receiver's
  key (protocol/accounting.py). So the most a session can add is what an honest agent sends
  at most: one largest message per receiver per step it was sent an observation of.
- **Final figures**: `counters.missed_telemetry` and `counters.late_telemetry` at most the
  neighbours' telemetry the hub's observations told that agent to wait for since it joined;
  `counters.steps` and `timing.steps` at most the observations published since it joined;
  `rejected` at most `REJECTS_PER_S_MAX` a second since it joined, equal to the sum of
  `rejected_by_cause`; every `timing` value in seconds at most the wall time since it joined
  times the machine's CPU count (plus `SLACK_S`). Nothing negative.

A row set that fails is refused whole (the caller records none of it); a final figure that
fails is left out of the run's totals, alone. Either way the caller flags the session (its
share of the figures is incomplete) with the `ProtocolError` this returns, which names the
field, the value and the bound (reason "implausible", kind "Report").
"""

from __future__ import annotations

import os
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .accounting import LONG_PAYLOAD, ZENOH_PUT_OVERHEAD
from .codec import max_size
from .errors import ProtocolError
from .keys import Keys
from .messages import Observation, Telemetry
from .sizes import telemetry_sizes

__all__ = ["REJECTS_PER_S_MAX", "SLACK_S", "WINDOW", "ReportFence"]

WINDOW = 256  # steps whose audiences are kept to check rows against (batches span ~21)
# No agent refuses more than this many messages a second: each refusal is a Zenoh callback,
# a queue hand-over and a decode on its main thread, several microseconds in Python.
REJECTS_PER_S_MAX = 1_000_000
SLACK_S = 2.0  # on wall-time bounds: clocks of two processes, a report in flight
_STEP = 2**31  # (episode, step) -> one ordered int, as protocol/reports.py orders rows


def _key(episode: int, step: int) -> int:
    return episode * _STEP + step


def _at(key: int) -> str:
    return f"(episode {key // _STEP}, step {key % _STEP})" if key >= 0 else "(none)"


def _implausible(field: str, detail: str, value: Any = None) -> ProtocolError:
    return ProtocolError("Report", field, detail, reason="implausible", value=value)


@dataclass
class _Seen:
    """What the hub had done when a session joined, and what that session has reported."""

    agent: int
    joined_key: int  # the last step published before its Welcome: it never saw that one
    exchanges: int  # steps published by then
    waits: int  # neighbours listed to it by then
    t: float  # monotonic time of its Welcome
    last: int  # the (episode, step) key its accepted reports went through


class ReportFence:
    """The hub's account of what it published (steps, each agent's neighbours and audience),
    and the checks of its members' reports against it (module docstring).

    `on_step` after every published step, `joined` when a session is welcomed, then
    `check_rows` for every decoded report and `check_final` for a final one."""

    def __init__(self, n_agents: int, prefix: str = "sc", sends: str = "neighbours",
                 window: int = WINDOW):  # fmt: skip
        """`sends`: whom the run's method sends telemetry to (protocol/methods.py): "all"
        (every other UAV, whatever the audience), "none" (no rows at all) or another value
        (its observation's audience)."""
        self.n = n_agents
        self.sends = sends
        keys = Keys(prefix)
        # the accounting's framing of a short payload on each receiver's (insecure-layout) key
        self.frame = np.array(
            [len(keys.telemetry(r)) + ZENOH_PUT_OVERHEAD for r in range(n_agents)], np.int64
        )
        self.payload_min = int(telemetry_sizes(0, 0, 0, 0))
        self.payload_max = int(max_size(Telemetry, n_agents))
        self.global_audience = sends == "all"
        self.window = window
        self.now = -1  # the key of the last step published
        self.exchanges = 0
        self.waits = np.zeros(n_agents, dtype=np.int64)  # neighbours listed, per agent
        self._audience: dict[int, np.ndarray] = {}  # step key -> sorted sender * n + receiver
        self._order: deque[int] = deque()
        self.sessions: dict[str, _Seen] = {}
        self.cpus = os.cpu_count() or 1

    # ---- what the hub saw --------------------------------------------------------------
    def on_step(self, episode: int, step: int, observations: Sequence[Observation]) -> None:
        """The step (episode, step) was published with these observations, one per agent."""
        key = _key(episode, step)
        self.now = max(self.now, key)
        self.exchanges += 1
        n = self.n
        codes: list[int] = []
        waits = self.waits
        for o in observations:
            if o.neighbours:
                waits[o.agent] += len(o.neighbours)
            if o.audience and not self.global_audience:
                base = o.agent * n
                codes.extend(base + k for k in o.audience)
        if self.global_audience:
            return
        self._audience[key] = np.sort(np.asarray(codes, dtype=np.int64))
        self._order.append(key)
        while len(self._order) > self.window:
            self._audience.pop(self._order.popleft(), None)

    def joined(self, session: str, agent: int) -> None:
        """`session` was welcomed as `agent` now (a repeated Join changes nothing)."""
        if session not in self.sessions:
            self.sessions[session] = _Seen(
                agent, self.now, self.exchanges, int(self.waits[agent]), time.monotonic(), self.now
            )

    def _seen(self, session: str, agent: int) -> _Seen:
        s = self.sessions.get(session)
        if s is None:  # not welcomed through `joined` (a caller without membership): from now
            self.joined(session, agent)
            s = self.sessions[session]
        return s

    # ---- the checks -------------------------------------------------------------------
    def check_rows(self, session: str, rep: dict[str, Any]) -> ProtocolError | None:
        """None if the report's rows (and its `through`) fit what the hub published to
        `session`, else the first thing wrong; the rows are then to be refused whole. On
        success the session's reported position moves to the report's `through`."""
        j = int(rep["agent"])
        s = self._seen(session, j)
        through = _key(*rep["through"])
        if through > self.now:
            return _implausible(
                "through",
                f"{list(rep['through'])}: the hub has published steps up to {_at(self.now)} only",
                list(rep["through"]),
            )
        rows = rep["rows"]
        if len(rows):
            err = self._rows(s, rows)
            if err is not None:
                return err
        s.last = max(s.last, through)
        return None

    def _rows(self, s: _Seen, rows: np.ndarray) -> ProtocolError | None:
        ep, st, _snd, rcv, pay, wire = rows.T
        key = ep * _STEP + st
        if self.sends == "none":
            return _implausible(
                "rows", f"{len(rows)} rows: this run's method sends no telemetry", len(rows)
            )
        if key[0] <= s.last:
            why = "before it joined" if s.last == s.joined_key else "already reported"
            return _implausible(
                "rows.step",
                f"row 0 is at {_at(int(key[0]))}, {why}: this session's rows must come after "
                f"{_at(s.last)}",
                int(st[0]),
            )
        if key[-1] > self.now:
            return _implausible(
                "rows.step",
                f"a row at {_at(int(key[-1]))}: the hub has published up to {_at(self.now)} only",
                int(st[-1]),
            )
        want = pay + self.frame[rcv] + (pay >= LONG_PAYLOAD)
        link = key * self.n + rcv
        if (  # the usual batch: a few whole-array checks, the slow ones only to name a fault
            self.payload_min <= pay.min()
            and pay.max() <= self.payload_max
            and (wire == want).all()
            and (link[1:] > link[:-1]).all()  # in step order, receivers in increasing order
        ):
            return self._audiences(s, key, rcv)
        bad = np.flatnonzero((pay < self.payload_min) | (pay > self.payload_max))
        if len(bad):
            i = int(bad[0])
            return _implausible(
                "rows.payload_bytes",
                f"row {i}: {pay[i]} bytes; a Telemetry message of this fleet is "
                f"{self.payload_min}..{self.payload_max} bytes",
                int(pay[i]),
            )
        bad = np.flatnonzero(wire != want)
        if len(bad):
            i = int(bad[0])
            return _implausible(
                "rows.wire_bytes",
                f"row {i}: {wire[i]} wire bytes for {pay[i]} payload bytes to agent {rcv[i]}; "
                f"the accounting gives {want[i]}",
                int(wire[i]),
            )
        order = np.sort(link)
        dup = np.flatnonzero(order[1:] == order[:-1])
        if len(dup):
            c = int(order[dup[0]])
            return _implausible(
                "rows.receiver",
                f"two messages to agent {c % self.n} at {_at(c // self.n)}: one per receiver "
                "per step",
                c % self.n,
            )
        return self._audiences(s, key, rcv)

    def _audiences(self, s: _Seen, key: np.ndarray, rcv: np.ndarray) -> ProtocolError | None:
        """Every row's receiver in its step's audience, as the hub published it."""
        if self.global_audience:
            return None
        # one search for all rows: the audiences of the batch's steps, each offset by its
        # place among them, make one sorted array (a row of a step past the window passes)
        nn = self.n * self.n
        starts = np.flatnonzero(np.concatenate(([True], key[1:] != key[:-1])))
        parts, unknown = [], []
        for i, k in enumerate(key[starts].tolist()):
            aud = self._audience.get(k)
            if aud is None:
                unknown.append(i)
            else:
                parts.append(aud + i * nn)
        seg = np.repeat(np.arange(len(starts)), np.diff(np.append(starts, len(key))))
        q = seg * nn + s.agent * self.n + rcv
        allowed = np.concatenate(parts) if parts else np.zeros(0, np.int64)
        at = np.minimum(np.searchsorted(allowed, q), max(len(allowed) - 1, 0))
        ok = allowed[at] == q if len(allowed) else np.zeros(len(q), bool)
        if unknown:
            ok |= np.isin(seg, unknown)
        if not ok.all():
            i = int(np.flatnonzero(~ok)[0])
            return _implausible(
                "rows.receiver",
                f"row {i}: to agent {rcv[i]} at {_at(int(key[i]))}, which the hub's "
                "observation of that step did not list in its audience",
                int(rcv[i]),
            )
        return None

    def check_final(
        self, session: str, rep: dict[str, Any]
    ) -> tuple[dict[str, Any], list[ProtocolError]]:
        """The final report's figures that fit what the hub saw, and a ProtocolError for
        each that does not (missing, negative, or past its bound: module docstring).

        The figures: "missed_telemetry", "late_telemetry", "rejected" (ints),
        "rejected_by_cause" and "timing" (maps), holding only what passed."""
        j = int(rep["agent"])
        s = self._seen(session, j)
        steps = self.exchanges - s.exchanges  # observations it can have had
        waits = int(self.waits[j]) - s.waits  # neighbours' telemetry it can have waited for
        wall = time.monotonic() - s.t + SLACK_S
        out: dict[str, Any] = {}
        bad: list[ProtocolError] = []

        def within(field: str, v: Any, hi: float, what: str) -> bool:
            if 0 <= v <= hi:
                return True
            bad.append(_implausible(field, f"{v!r}; allowed 0..{hi:.6g} ({what})", v))
            return False

        counters = rep.get("counters")
        if counters is None:
            bad.append(_implausible("counters", "missing from the final report"))
            counters = {}
        for name in ("missed_telemetry", "late_telemetry"):
            if name not in counters and "counters" in rep:
                bad.append(_implausible(f"counters.{name}", "missing from the final report"))
            elif name in counters and within(
                f"counters.{name}", counters[name], waits,
                "the neighbours' telemetry the hub's observations listed to it since it joined",
            ):  # fmt: skip
                out[name] = counters[name]
        for name, v in counters.items():
            if name not in ("missed_telemetry", "late_telemetry"):  # not summed: sign, steps
                hi = steps if name == "steps" else float("inf")
                within(f"counters.{name}", v, hi, "the steps published since it joined")
        rejected = rep.get("rejected")
        if rejected is None:
            bad.append(_implausible("rejected", "missing from the final report"))
        elif within(
            "rejected", rejected, REJECTS_PER_S_MAX * wall,
            f"{REJECTS_PER_S_MAX:,} a second over the {wall:.1f} s since it joined",
        ):  # fmt: skip
            out["rejected"] = rejected
        causes = rep.get("rejected_by_cause")
        if causes is not None:
            ok = {k: v for k, v in causes.items() if within(f"rejected_by_cause.{k}", v,
                  REJECTS_PER_S_MAX * wall, "as rejected")}  # fmt: skip
            total = sum(causes.values())
            if len(ok) == len(causes) and "rejected" in out and total != out["rejected"]:
                bad.append(_implausible(
                    "rejected_by_cause",
                    f"sums to {total}, its rejected says {out['rejected']}", total,
                ))  # fmt: skip
                out.pop("rejected")
            elif len(ok) == len(causes):
                out["rejected_by_cause"] = ok
        timing = rep.get("timing")
        if timing is None:
            bad.append(_implausible("timing", "missing from the final report"))
        else:
            out["timing"] = {}
            for k, v in timing.items():
                if k == "steps" or not k.endswith("_s"):
                    fits = within(f"timing.{k}", v, steps, "the steps published since it joined")
                else:
                    fits = within(
                        f"timing.{k}", v, self.cpus * wall,
                        f"{self.cpus} CPUs over the {wall:.1f} s since it joined",
                    )  # fmt: skip
                if fits:
                    out["timing"][k] = v
        return out, bad
