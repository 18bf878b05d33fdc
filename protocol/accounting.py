"""Control-overhead accounting: the bits of every telemetry message actually sent (docs/MODEL.md,
Control overhead).

Two figures per message: the payload (the codec's bytes, what the paper's E measures) and the
bytes on the wire, payload plus Zenoh's framing of one unbatched put as measured with the
kernel's TCP counters (docs/ZENOH.md, "Wire bytes"): ``payload + len(key) + 7``, one more byte
from 128 payload bytes up, and ``attachment + 2`` when an attachment is sent. The Zenoh Python
wheel has no byte counters of its own, so the application counts, and a test checks the count
against `ss`.

Each agent process keeps a `Ledger` of what it *sent* (counting at the sender is exact and
local: a lost message was still paid for); the hub merges them. Recording runs on the per-step
hot path of every agent, so a Ledger keeps counters, never a list of message objects, and per
step it keeps three integer arrays per episode rather than a dict entry per step.
"""

from __future__ import annotations

import threading
from array import array
from collections.abc import Iterable
from typing import Any

# Bytes of framing of one unbatched express put, besides the key. First modelled as 9; the
# kernel's TCP counters on these machines (tests/test_zenoh_swarm.py, eclipse-zenoh 1.10.2,
# declared express publishers and session.put alike) show exactly 7. docs/ZENOH.md.
ZENOH_PUT_OVERHEAD = 7
LONG_PAYLOAD = 128  # from this payload size on, the length field takes one more byte


def wire_bytes(payload_len: int, key: str, attachment_len: int = 0) -> int:
    """Bytes one unbatched Zenoh put of `payload_len` bytes on `key` costs on the wire."""
    return (
        payload_len
        + len(key)
        + ZENOH_PUT_OVERHEAD
        + (1 if payload_len >= LONG_PAYLOAD else 0)
        + (attachment_len + 2 if attachment_len else 0)
    )


def paper_bound_bits(n_neighbours_or_agents: int, message_bits: int | float) -> float:
    """The paper's overhead bound per UAV per step, ``(U - 1) * E``.

    Pass U = U_L (the UAV and its neighbours, CMAD-DDQN) or U = U_G (every UAV, MADDPG) and E
    the bits of one message; 0 messages for MAD-DDQN and random."""
    if n_neighbours_or_agents < 1:
        raise ValueError(f"U must be >= 1, got {n_neighbours_or_agents!r}")
    return float((n_neighbours_or_agents - 1) * message_bits)


class _Cell:
    """messages, payload bytes, wire bytes of one link or one agent."""

    __slots__ = ("messages", "payload", "wire")

    def __init__(self, messages: int = 0, payload: int = 0, wire: int = 0) -> None:
        self.messages = messages
        self.payload = payload
        self.wire = wire

    def add(self, messages: int, payload: int, wire: int) -> None:
        self.messages += messages
        self.payload += payload
        self.wire += wire

    def bits(self) -> dict[str, int]:
        return {
            "messages": self.messages,
            "payload_bits": 8 * self.payload,
            "wire_bits": 8 * self.wire,
        }


class Ledger:
    """Counts of telemetry sent, per link, per agent (sent and received), per step, per run.

    Bytes are counted, bits reported (x 8). Safe to record from several threads (Zenoh runs
    callbacks on its own); the lock costs well under a microsecond.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        # When a list, every record() also appends its message as (episode, step, sender,
        # receiver, payload bytes, wire bytes): how a recorder (Recorder.tap) or an agent
        # process's reports to the hub (protocol/reports.py) see each message without a
        # wrapper call per message.
        self.rows: list[tuple[int, int, int, int, int, int]] | None = None
        self._links: dict[tuple[int, int], _Cell] = {}
        self._sent: dict[int, _Cell] = {}
        self._recv: dict[int, _Cell] = {}
        # episode -> (messages, payload bytes, wire bytes), each indexed by step
        self._steps: dict[int, tuple[array, array, array]] = {}
        self._total = _Cell()
        self._key_cache: dict[str, int] = {}  # key -> its framing bytes for a short payload
        # (sender, receiver) -> the cells a message on that link adds to (see `_cells_of`)
        self._cells: dict[tuple[int, int], tuple[_Cell, _Cell, _Cell, _Cell]] = {}
        # Peak bytes one sender sent in one step, to check the paper's per-UAV-per-step bound:
        # sender -> [episode, step, payload bytes so far in that step, peak payload, peak wire,
        #            wire bytes so far]
        self._peak: dict[int, list[int]] = {}

    # ---- recording -----------------------------------------------------------------------

    def record(
        self,
        episode: int,
        step: int,
        sender: int,
        receiver: int,
        payload_bytes: int,
        key: str,
        attachment_len: int = 0,
    ) -> None:
        """One telemetry message of `payload_bytes` put on `key` by `sender` for `receiver`.

        The hot path of every agent (once per link per step): `_add` for one message, inlined,
        with the link's and the agents' cells looked up once per (sender, receiver)."""
        if payload_bytes < 0 or episode < 0 or step < 0:
            raise ValueError(f"negative count: episode={episode} step={step} bytes={payload_bytes}")
        frame = self._key_cache.get(key)
        if frame is None:
            frame = self._key_cache[key] = len(key) + ZENOH_PUT_OVERHEAD
        wire = payload_bytes + frame + (1 if payload_bytes >= LONG_PAYLOAD else 0)
        if attachment_len:
            wire += attachment_len + 2
        if self.rows is not None:
            self.rows.append((episode, step, sender, receiver, payload_bytes, wire))
        with self._lock:
            cells = self._cells.get((sender, receiver))
            if cells is None:
                cells = self._cells_of(sender, receiver)
            for c in cells:
                c.messages += 1
                c.payload += payload_bytes
                c.wire += wire
            arrs = self._steps.get(episode)
            if arrs is None or step >= len(arrs[0]):
                self._add_steps(episode, step, 1, payload_bytes, wire)
            else:
                arrs[0][step] += 1
                arrs[1][step] += payload_bytes
                arrs[2][step] += wire
            peak = self._peak.get(sender)
            if peak is None or peak[0] != episode or peak[1] != step:
                self._add_peak(sender, episode, step, payload_bytes, wire)
            else:
                peak[2] += payload_bytes
                peak[5] += wire
                if peak[2] > peak[3]:
                    peak[3] = peak[2]
                if peak[5] > peak[4]:
                    peak[4] = peak[5]

    def _cells_of(self, sender: int, receiver: int) -> tuple[_Cell, _Cell, _Cell, _Cell]:
        """The cells one message from `sender` to `receiver` adds to: link, sent, received,
        total (created as needed; cached, they are the very objects the reports read)."""
        link = self._links.get((sender, receiver))
        if link is None:
            link = self._links[(sender, receiver)] = _Cell()
        sent = self._sent.get(sender)
        if sent is None:
            sent = self._sent[sender] = _Cell()
        recv = self._recv.get(receiver)
        if recv is None:
            recv = self._recv[receiver] = _Cell()
        cells = self._cells[(sender, receiver)] = (link, sent, recv, self._total)
        return cells

    def _add_steps(self, episode: int, step: int, n: int, payload: int, wire: int) -> None:
        arrs = self._steps.get(episode)
        if arrs is None:
            arrs = self._steps[episode] = (array("q"), array("q"), array("q"))
        if step >= len(arrs[0]):
            zeros = array("q", bytes(8 * (step + 1 - len(arrs[0]))))
            for a in arrs:
                a.extend(zeros)
        arrs[0][step] += n
        arrs[1][step] += payload
        arrs[2][step] += wire

    def _add_peak(self, sender: int, episode: int, step: int, payload: int, wire: int) -> None:
        peak = self._peak.get(sender)
        if peak is None:
            self._peak[sender] = [episode, step, payload, payload, wire, wire]
            return
        if peak[0] != episode or peak[1] != step:
            peak[0], peak[1], peak[2], peak[5] = episode, step, 0, 0
        peak[2] += payload
        peak[5] += wire
        if peak[2] > peak[3]:
            peak[3] = peak[2]
        if peak[5] > peak[4]:
            peak[4] = peak[5]

    def _add(
        self, episode: int, step: int, sender: int, receiver: int, n: int, payload: int, wire: int
    ) -> None:
        cells = self._cells.get((sender, receiver))
        if cells is None:
            cells = self._cells_of(sender, receiver)
        for c in cells:
            c.add(n, payload, wire)
        self._add_steps(episode, step, n, payload, wire)
        self._add_peak(sender, episode, step, payload, wire)

    def merge(self, other: Ledger) -> Ledger:
        """Adds `other`'s counts into this one (the hub merging its agents' ledgers)."""
        if other is self:
            raise ValueError("cannot merge a ledger into itself")
        with other._lock:
            state = other.to_dict()
        self._merge_state(state)
        return self

    def _merge_state(self, state: dict[str, Any]) -> None:
        with self._lock:
            for s, r, n, p, w in state["links"]:
                link = self._links.get((s, r))
                if link is None:
                    link = self._links[(s, r)] = _Cell()
                link.add(n, p, w)
            for mine, theirs in ((self._sent, state["sent"]), (self._recv, state["received"])):
                for a, n, p, w in theirs:
                    cell = mine.get(a)
                    if cell is None:
                        cell = mine[a] = _Cell()
                    cell.add(n, p, w)
            self._total.add(*state["total"])
            for ep, ns, ps, ws in state["steps"]:
                arrs = self._steps.get(ep)
                if arrs is None:
                    arrs = self._steps[ep] = (array("q"), array("q"), array("q"))
                for a, b in zip(arrs, (ns, ps, ws), strict=True):
                    if len(b) > len(a):
                        a.extend(array("q", bytes(8 * (len(b) - len(a)))))
                    for i, x in enumerate(b):
                        if x:
                            a[i] += x
            for s, pp, pw in state["peak"]:
                mine = self._peak.get(s)
                if mine is None:
                    self._peak[s] = [-1, -1, 0, pp, pw, 0]
                else:
                    mine[3] = max(mine[3], pp)
                    mine[4] = max(mine[4], pw)

    # ---- reports -------------------------------------------------------------------------

    def totals(self) -> dict[str, int]:
        """The whole run: payload bits, wire bits, messages."""
        return self._total.bits()

    def per_link(self) -> dict[tuple[int, int], dict[str, int]]:
        """(sender, receiver) -> messages, payload bits, wire bits."""
        return {k: c.bits() for k, c in sorted(self._links.items())}

    def per_agent(self) -> dict[int, dict[str, int]]:
        """agent -> what it sent and what was sent to it (``sent_*`` and ``received_*``)."""
        out: dict[int, dict[str, int]] = {}
        for a in sorted(set(self._sent) | set(self._recv)):
            row: dict[str, int] = {}
            for side, cells in (("sent", self._sent), ("received", self._recv)):
                for k, v in cells.get(a, _Cell()).bits().items():
                    row[f"{side}_{k}"] = v
            out[a] = row
        return out

    def per_step(self) -> list[dict[str, int]]:
        """One row per (episode, step) that carried any message, in order."""
        rows = []
        for ep in sorted(self._steps):
            ns, ps, ws = self._steps[ep]
            for t, n in enumerate(ns):
                if n:
                    rows.append(
                        {
                            "episode": ep,
                            "step": t,
                            "messages": n,
                            "payload_bits": 8 * ps[t],
                            "wire_bits": 8 * ws[t],
                        }
                    )
        return rows

    def per_episode(self) -> dict[int, dict[str, int]]:
        """episode -> messages, payload bits, wire bits."""
        return {
            ep: {"messages": sum(ns), "payload_bits": 8 * sum(ps), "wire_bits": 8 * sum(ws)}
            for ep, (ns, ps, ws) in sorted(self._steps.items())
        }

    def n_steps(self) -> int:
        """Steps that carried at least one message."""
        return sum(sum(1 for n in ns if n) for ns, _, _ in self._steps.values())

    def bits_per_uav_per_step(
        self, n_agents: int | None = None, n_steps: int | None = None
    ) -> dict[str, float]:
        """Mean bits one UAV sent per step: the quantity the paper bounds by (U - 1) E.

        A Ledger sees only steps on which something was sent, so pass the run's real
        `n_agents` and `n_steps` when some UAVs or steps were silent; the defaults (senders
        seen, steps with traffic) give the mean over active ones."""
        agents = len(self._sent) if n_agents is None else n_agents
        steps = self.n_steps() if n_steps is None else n_steps
        if agents <= 0 or steps <= 0:
            return {"payload_bits": 0.0, "wire_bits": 0.0}
        d = agents * steps
        return {"payload_bits": 8 * self._total.payload / d, "wire_bits": 8 * self._total.wire / d}

    def peak_bits_per_uav_step(self) -> dict[int, dict[str, int]]:
        """sender -> the most bits it sent in any one step (payload and wire), to hold against
        the paper's bound. Exact as long as a sender's messages of one step are recorded in one
        ledger and steps are recorded in order, which the lockstep protocol guarantees."""
        return {
            s: {"payload_bits": 8 * p[3], "wire_bits": 8 * p[4]}
            for s, p in sorted(self._peak.items())
        }

    # ---- transport between processes ------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """Plain lists and ints (msgpack- and JSON-able), for an agent to ship to the hub."""
        return {
            "links": [[s, r, c.messages, c.payload, c.wire] for (s, r), c in self._links.items()],
            "sent": [[a, c.messages, c.payload, c.wire] for a, c in self._sent.items()],
            "received": [[a, c.messages, c.payload, c.wire] for a, c in self._recv.items()],
            "total": [self._total.messages, self._total.payload, self._total.wire],
            "steps": [
                [ep, a.tolist(), b.tolist(), c.tolist()] for ep, (a, b, c) in self._steps.items()
            ],
            "peak": [[s, p[3], p[4]] for s, p in self._peak.items()],
        }

    @classmethod
    def from_dict(cls, state: dict[str, Any]) -> Ledger:
        led = cls()
        led._merge_state(state)
        return led

    @classmethod
    def merged(cls, ledgers: Iterable[Ledger]) -> Ledger:
        out = cls()
        for led in ledgers:
            out.merge(led)
        return out
