"""Agents' reports of the telemetry they sent, and the hub's tally of them (docs/RECORDING.md).

Over Zenoh, telemetry goes agent to agent and never reaches the hub, yet the hub's recording
must hold every telemetry message sent (`/telemetry`), so `skycell overhead` of a recording
gives what the run's summary gives. Each agent counts what it puts where it puts it
(`Ledger.record`, with `Ledger.rows` switched on: one tuple appended per message) and ships
those rows to the hub on its report key ``{prefix}/x/{j}``:

- every `REPORT_EVERY_STEPS` steps (at the same steps on every agent, so one step's rows of
  all agents usually land in one `/telemetry` record), at each episode's last step and at
  least every `REPORT_EVERY_S` seconds, just before the action of that step: a batch
  ``{"kind": "telemetry", "agent", "session", "seq", "through", "rows"}``;
- at the end, in its end-of-run report (``"kind": "final"``), the rows not yet shipped,
  beside its `Ledger` (which the hub holds the rows against: an exact cross-check).

Why batches rather than a report per step or per episode: per step would add N messages to
every step on the hub's main thread (as many as the actions); per episode would lose a
whole episode of a killed agent's accounting. A batch costs the hub one small message per
agent every 20 steps, and a killed agent loses at most its last 20 steps (or 1 s), which the
recording then says (`report_lost`, with the step the agent had reported through).

Rows are little-endian int32, six columns (`ROW_COLUMNS`), 24 bytes a row: a batch decodes
with one `numpy.frombuffer` and is checked column by column. These bytes go agent -> hub
only, never on an agent-agent link: they are not telemetry and are counted nowhere as such.

`TelemetryTally` is the hub's side: it checks each batch (its sender, its sequence number),
keeps per-session sums per link (not the rows: a long run's rows stay in the recording only)
and gives the run's `Ledger` of telemetry sent built from exactly the rows recorded.
"""

from __future__ import annotations

import math
import sys
from array import array
from collections.abc import Iterable, Sequence
from typing import Any

import msgpack
import numpy as np

from .accounting import Ledger
from .errors import ProtocolError

REPORT_EVERY_STEPS = 20  # a batch after the action of every step t with (t + 1) % 20 == 0
REPORT_EVERY_S = 1.0  # and at least this often in slow (paced) runs
ROW_COLUMNS = ("episode", "step", "sender", "receiver", "payload_bytes", "wire_bytes")
_NCOL = len(ROW_COLUMNS)
_ROW_BYTES = 4 * _NCOL
_INT32_MAX = 2**31 - 1
_LITTLE = sys.byteorder == "little"
KINDS = ("telemetry", "final")


def pack_rows(rows: Iterable[Sequence[int]]) -> bytes:
    """Rows (episode, step, sender, receiver, payload bytes, wire bytes) as little-endian
    int32, row after row: what `Ledger.rows` holds, in one C loop."""
    a = array("i")
    if a.itemsize != 4:  # pragma: no cover - every platform this runs on has a 4-byte int
        return np.asarray(list(rows), dtype="<i4").reshape(-1, _NCOL).tobytes()
    for r in rows:
        a.extend(r)
    if not _LITTLE:  # pragma: no cover
        a.byteswap()
    return a.tobytes()


def _err(field: str, detail: str, value: Any = None, reason: str = "invalid") -> ProtocolError:
    return ProtocolError("Report", field, detail, reason=reason, value=value)


def unpack_rows(data: Any, agent: int, n_agents: int) -> np.ndarray:
    """The rows of a report from `agent` as an (m, 6) int64 array, checked: the sender is the
    agent, receivers are other agents of the swarm, counts are not negative, the wire bytes
    hold at least the payload, and the rows come in step order."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise _err("rows", f"must be bytes (msgpack bin), got {type(data).__name__}", reason="type")
    if len(data) % _ROW_BYTES:
        raise _err(
            "rows",
            f"{len(data)} bytes is not a whole number of {_ROW_BYTES}-byte rows "
            f"({', '.join(ROW_COLUMNS)} as int32)",
            len(data),
            reason="malformed",
        )
    rows = np.frombuffer(data, dtype="<i4").reshape(-1, _NCOL)
    if not len(rows):
        return rows.astype(np.int64)
    # the hub does this for every batch: a few whole-array reductions, and only when one
    # fails the column-by-column search for the first bad row, to name it
    lo, hi = rows.min(axis=0), rows.max(axis=0)
    ep, st, snd, rcv, pay, wire = rows.T
    if (
        lo[0] >= 0 and lo[1] >= 0 and lo[2] == hi[2] == agent and lo[3] >= 0
        and hi[3] < n_agents and lo[4] >= 0 and not (rcv == agent).any()
        and not (wire < pay).any() and _in_order(ep, st)
    ):  # fmt: skip
        return rows.astype(np.int64)
    rows = rows.astype(np.int64)
    ep, st, snd, rcv, pay, wire = rows.T
    bad = np.flatnonzero(snd != agent)
    if len(bad):
        raise _err("rows.sender", f"row {bad[0]}: sender {snd[bad[0]]}, the report is agent "
                   f"{agent}'s", int(snd[bad[0]]), reason="impostor")  # fmt: skip
    for name, col, lo in (("episode", ep, 0), ("step", st, 0), ("payload_bytes", pay, 0)):
        bad = np.flatnonzero(col < lo)
        if len(bad):
            raise _err(f"rows.{name}", f"row {bad[0]}: {col[bad[0]]} < {lo}", int(col[bad[0]]),
                       reason="range")  # fmt: skip
    bad = np.flatnonzero((rcv < 0) | (rcv >= n_agents) | (rcv == agent))
    if len(bad):
        raise _err("rows.receiver", f"row {bad[0]}: {rcv[bad[0]]}; allowed: another agent "
                   f"of 0..{n_agents - 1}", int(rcv[bad[0]]), reason="range")  # fmt: skip
    bad = np.flatnonzero(wire < pay)
    if len(bad):
        raise _err("rows.wire_bytes", f"row {bad[0]}: {wire[bad[0]]} wire bytes for "
                   f"{pay[bad[0]]} payload bytes", int(wire[bad[0]]), reason="range")  # fmt: skip
    key = ep * (_INT32_MAX + 1) + st
    bad = np.flatnonzero(key[1:] < key[:-1])
    if len(bad):
        i = int(bad[0]) + 1
        raise _err("rows.step", f"row {i}: (episode, step) ({ep[i]}, {st[i]}) before the row "
                   f"above it: rows must come in step order", int(st[i]))  # fmt: skip
    return rows


def _in_order(ep: np.ndarray, st: np.ndarray) -> bool:
    """Rows in (episode, step) order (one episode, the usual batch: steps not decreasing)."""
    if ep[0] == ep[-1]:
        return len(st) < 2 or bool((st[1:] >= st[:-1]).all())
    key = ep.astype(np.int64) * (_INT32_MAX + 1) + st
    return bool((key[1:] >= key[:-1]).all())


def encode_report(
    kind: str,
    agent: int,
    session: str,
    seq: int,
    through: tuple[int, int],
    rows: Iterable[Sequence[int]],
    **extra: Any,
) -> bytes:
    """A report as msgpack: `kind` "telemetry" (a batch) or "final" (the end-of-run report,
    with `extra`: ledger, counters, rejected, timing). `through`: the (episode, step) up to
    which this agent's telemetry has now been reported, (-1, -1) before any step."""
    if kind not in KINDS:
        raise ValueError(f"report kind {kind!r}; allowed: {', '.join(KINDS)}")
    rep = {
        "kind": kind,
        "agent": agent,
        "session": session,
        "seq": seq,
        "through": [int(through[0]), int(through[1])],
        "rows": pack_rows(rows),
        **extra,
    }
    return msgpack.packb(rep, use_bin_type=True)


def rejections_by_cause(reports: Iterable[dict[str, Any]]) -> dict[str, int]:
    """The agents' rejections by "kind/reason", summed over their final reports (an entry
    that is not a count is ignored: the total in "rejected" still holds it)."""
    out: dict[str, int] = {}
    for r in reports:
        causes = r.get("rejected_by_cause")
        if not isinstance(causes, dict):
            continue
        for k, n in causes.items():
            if isinstance(k, str) and len(k) <= 128 and type(n) is int and n >= 0:
                out[k] = out.get(k, 0) + n
    return dict(sorted(out.items()))


def batch_rows_max(n_agents: int) -> int:
    """The most rows one report holds: an agent ships a batch once it holds
    `REPORT_EVERY_STEPS` steps' worth (agent/process.py), and a step adds at most one row per
    other agent."""
    return (REPORT_EVERY_STEPS + 1) * max(n_agents - 1, 1)


def report_max_bytes(n_agents: int, episodes: int, steps: int) -> int:
    """The largest legal report of a run of this size, in bytes, bounding every field at
    msgpack's widest encoding: a batch's rows, and a final report's ledger (per link and per
    agent sums, and three per-step counters for every step of every episode), counters and
    timings. The hub refuses a longer payload unread."""
    rows = 5 + _ROW_BYTES * batch_rows_max(n_agents)
    ledger = 4096 + 4 * n_agents * 60 + episodes * (32 + 3 * (5 + 9 * (steps + 1)))
    return 4096 + rows + ledger


def _unpack_limits(max_bytes: int) -> dict[str, int]:
    return {
        "max_bin_len": max_bytes,
        "max_str_len": 1024,
        "max_array_len": max_bytes // 2 + 16,
        "max_map_len": 256,
        "max_ext_len": 0,
    }


def decode_report(
    payload: bytes, agent: int | None, n_agents: int, max_bytes: int | None = None
) -> dict[str, Any]:
    """A report from the key of `agent`, checked field by field (a ProtocolError of kind
    "Report" names the field); its "rows" become an (m, 6) int64 array. A final report's
    ledger must load (`Ledger.from_dict`). With `max_bytes` (`report_max_bytes` of the run)
    a longer payload is refused before msgpack reads it, and msgpack reads with limits."""
    kw: dict[str, int] = {}
    if max_bytes is not None:
        if len(payload) > max_bytes:
            raise _err(
                "bytes",
                f"got {len(payload)} bytes; at most {max_bytes} allowed (the largest legal report)",
                len(payload),
                reason="too_big",
            )
        kw = _unpack_limits(max_bytes)
    try:
        rep = msgpack.unpackb(payload, raw=False, strict_map_key=False, **kw)
    except Exception as exc:  # noqa: BLE001 - any undecodable report is one rejection
        raise _err("bytes", f"not msgpack: {exc}", reason="malformed") from None
    if not isinstance(rep, dict):
        raise _err("bytes", f"must be a msgpack map, got {type(rep).__name__}", reason="malformed")
    if agent is None or rep.get("agent") != agent:
        raise _err("agent", f"{rep.get('agent')!r} on the report key of agent {agent}",
                   rep.get("agent"), reason="malformed")  # fmt: skip
    kind = rep.get("kind", "final")  # an end-of-run report without rows: no batches either
    if kind not in KINDS:
        raise _err("kind", f"{kind!r}; allowed: {', '.join(KINDS)}", kind, reason="malformed")
    seq = rep.get("seq", 0)
    if type(seq) is not int or seq < 0:
        raise _err("seq", f"must be an int >= 0, got {seq!r}", seq, reason="type")
    through = rep.get("through", [-1, -1])
    if (
        not isinstance(through, list | tuple)
        or len(through) != 2
        or not all(type(x) is int and x >= -1 for x in through)
    ):
        raise _err("through", f"must be [episode, step] ints >= -1, got {through!r}", through)
    rows = unpack_rows(rep.get("rows", b""), agent, n_agents)
    if len(rows) and (int(rows[-1, 0]), int(rows[-1, 1])) > tuple(through):
        raise _err("through", f"{list(through)} before its last row's step "
                   f"({rows[-1, 0]}, {rows[-1, 1]})", list(through))  # fmt: skip
    rep["kind"], rep["seq"], rep["through"], rep["rows"] = kind, seq, tuple(through), rows
    if kind == "final":
        _check_final(rep)
    return rep


# the figures of a final report, by type (the hub's ReportFence checks their ranges against
# what it saw itself: protocol/report_fence.py); each is optional here, missing is the fence's
_FINAL_COUNTS = ("rejected",)
_FINAL_COUNT_MAPS = ("counters", "rejected_by_cause")
_FINAL_NUMBER_MAPS = ("timing",)
_COUNT_MAX = 2**53  # a count past this is no run's (and would overflow the hub's int64 sums)


def _check_final(rep: dict[str, Any]) -> None:
    """A final report's ledger loads and its link rows are counts; `counters`,
    `rejected_by_cause` are maps of names to ints, `rejected` an int, `timing` a map of names
    to finite numbers. A value of another type refuses the report (the field named): the hub's
    summary sums these, and a string or a list where a number goes must not reach it."""
    try:
        led = rep["ledger"]
        Ledger.from_dict(led)
    except Exception as exc:  # noqa: BLE001
        raise _err("ledger", f"does not load: {exc!r}", reason="malformed") from None
    for i, link in enumerate(led.get("links", ())):
        if not (isinstance(link, list | tuple) and len(link) == 5 and all(map(_is_count, link))):
            raise _err(
                "ledger.links",
                f"entry {i}: {_short(link)}; each must be [sender, receiver, messages, "
                "payload, wire], ints in 0..2**53",
                reason="type",
            )
    for name in _FINAL_COUNTS:
        if name in rep and type(rep[name]) is not int:
            raise _err(name, f"must be an int, got {_short(rep[name])}", rep[name], reason="type")
    for name in (*_FINAL_COUNT_MAPS, *_FINAL_NUMBER_MAPS):
        if name not in rep:
            continue
        m = rep[name]
        if not isinstance(m, dict):
            raise _err(name, f"must be a map of names to numbers, got {_short(m)}", reason="type")
        ints = name in _FINAL_COUNT_MAPS
        for k, v in m.items():
            if not isinstance(k, str) or len(k) > 128:
                raise _err(name, f"key {_short(k)}: keys are names (str, <= 128 chars)",
                           reason="type")  # fmt: skip
            if ints and type(v) is not int:
                raise _err(f"{name}.{k}", f"must be an int, got {_short(v)}", reason="type")
            if not ints and not (type(v) in (int, float) and math.isfinite(v)):
                raise _err(f"{name}.{k}", f"must be a finite number, got {_short(v)}",
                           reason="type")  # fmt: skip


def _is_count(v: Any) -> bool:
    return type(v) is int and 0 <= v < _COUNT_MAX


def _short(v: Any) -> str:
    """`v` for an error line: its type and at most 40 characters of it."""
    text = repr(v)
    return f"{type(v).__name__} {text[:40]}{'...' if len(text) > 40 else ''}"


class _Session:
    __slots__ = ("agent", "seq", "through", "links", "final")

    def __init__(self, agent: int, n: int):
        self.agent = agent
        self.seq = 0  # the next batch expected
        self.through: tuple[int, int] = (-1, -1)
        self.links = np.zeros((n, 3), dtype=np.int64)  # per receiver: messages, payload, wire
        self.final = False


class TelemetryTally:
    """The hub's account of the telemetry its agents reported sending, session by session.

    `add` takes a decoded report and returns the events it calls for (a batch missing in
    the sequence); `missing` the sessions whose end-of-run report never came; `ledger` the
    run's telemetry, built from the very rows handed to the recording (links, per agent,
    totals: what the summary uses). Only sums are kept, a few integers per link."""

    def __init__(self, n_agents: int):
        self.n = n_agents
        self.sessions: dict[str, _Session] = {}

    def add(self, session: str, rep: dict[str, Any]) -> list[dict[str, Any]]:
        j = int(rep["agent"])
        s = self.sessions.get(session)
        if s is None:
            s = self.sessions[session] = _Session(j, self.n)
        events: list[dict[str, Any]] = []
        if rep["seq"] != s.seq:
            events.append(
                {
                    "kind": "report_gap",
                    "agent": j,
                    "session": session,
                    "expected_seq": s.seq,
                    "got_seq": rep["seq"],
                    "after": list(s.through),
                }
            )
        s.seq = rep["seq"] + 1
        s.through = max(s.through, tuple(rep["through"]))
        rows = rep["rows"]
        if len(rows):
            r, n = rows[:, 3], self.n  # per receiver: messages, payload and wire bytes
            s.links[:, 0] += np.bincount(r, minlength=n)
            # float sums, exact: a batch's bytes are far below 2**53
            s.links[:, 1] += np.bincount(r, rows[:, 4], minlength=n).astype(np.int64)
            s.links[:, 2] += np.bincount(r, rows[:, 5], minlength=n).astype(np.int64)
        if rep["kind"] == "final":
            s.final = True
            events += self._check(session, s, rep["ledger"])
        return events

    def _check(self, session: str, s: _Session, ledger: dict[str, Any]) -> list[dict[str, Any]]:
        """The rows reported against the agent's own ledger: equal, link by link."""
        theirs = np.zeros_like(s.links)
        for snd, rcv, n, p, w in ledger.get("links", ()):
            if snd == s.agent and 0 <= rcv < self.n:
                theirs[rcv] += (n, p, w)
        if np.array_equal(theirs, s.links):
            return []
        return [
            {
                "kind": "report_mismatch",
                "agent": s.agent,
                "session": session,
                "rows": s.links.sum(axis=0).tolist(),
                "ledger": theirs.sum(axis=0).tolist(),
            }
        ]

    def missing(self, bound: dict[str, int]) -> list[dict[str, Any]]:
        """A `report_lost` event for each session in `bound` (session -> agent id) whose
        end-of-run report never came: the telemetry it sent after `reported_through` is not
        in the recording (what came before is)."""
        out = []
        for session, j in bound.items():
            s = self.sessions.get(session)
            if s is not None and s.final:
                continue
            msgs, pay, wire = s.links.sum(axis=0).tolist() if s is not None else (0, 0, 0)
            out.append(
                {
                    "kind": "report_lost",
                    "agent": j,
                    "session": session,
                    "reported_through": list(s.through) if s is not None else [-1, -1],
                    "recorded_messages": msgs,
                    "recorded_payload_bits": 8 * pay,
                    "recorded_wire_bits": 8 * wire,
                }
            )
        return out

    def ledger(self) -> Ledger:
        """Telemetry sent, as a Ledger of links, per-agent and total counts (no per-step
        arrays: the recording's /telemetry holds those)."""
        links: dict[tuple[int, int], list[int]] = {}
        for s in self.sessions.values():
            for r in np.flatnonzero(s.links[:, 0]).tolist():
                cell = links.setdefault((s.agent, r), [0, 0, 0])
                for i in range(3):
                    cell[i] += int(s.links[r, i])
        sent: dict[int, list[int]] = {}
        recv: dict[int, list[int]] = {}
        total = [0, 0, 0]
        for (a, b), c in links.items():
            for side, who in ((sent, a), (recv, b)):
                cell = side.setdefault(who, [0, 0, 0])
                for i in range(3):
                    cell[i] += c[i]
            for i in range(3):
                total[i] += c[i]
        return Ledger.from_dict(
            {
                "links": [[a, b, *c] for (a, b), c in sorted(links.items())],
                "sent": [[a, *c] for a, c in sorted(sent.items())],
                "received": [[a, *c] for a, c in sorted(recv.items())],
                "total": total,
                "steps": [],
                "peak": [],
            }
        )
