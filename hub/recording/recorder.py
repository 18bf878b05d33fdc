"""The hub's side of a run's MCAP recording: `Recorder` (docs/RECORDING.md has every channel).

One `Recorder` per run, used the same way by the in-process swarm and the Zenoh hub:

    rec = Recorder(path, scenario.to_dict(), {"method": "cmad", "transport": "zenoh"})
    rec.install_signal_handlers()            # SIGTERM/SIGINT close the file properly
    hub = Coordinator(..., on_step=rec.on_step)
    rec.message(key, payload)                # every observation/action the hub sends or gets
    rec.telemetry(ep, step, sender, receiver, payload_bytes, wire_bytes)  # accounting
    rec.telemetry_block(rows)                # many rows at once (a Zenoh agent's report)
    rec.event("join", agent=3, session="...")
    rec.close(summary)                       # idempotent; also run by the signal handler

Why it only queues: the swarm's thread is the budget (recording within 10 % of an unrecorded
run, docs/BENCHMARKS.md). `message()`/`messages()` append an entry (key, bytes, wall time; a
step's batch as one entry with its payloads joined); `on_step` copies the world's StepInfo
arrays and its running metrics (hub/metrics.py) into one of two sets of per-chunk buffers in
shared memory and queues placeholders for the step's /world (with its /viz messages) and
/metrics records and a marker for its telemetry rows. Every `flush_steps` steps, `flush_s`
seconds or about `chunk_size` bytes the chunk is handed to the writer (hub/recording/sinks.py,
a child process by default), which builds and writes it through mcap's Writer
(hub/recording/writer.py). The hub knows no learning: nothing here depends on agent/.
"""

from __future__ import annotations

import json
import signal
import threading
import time
from array import array
from collections.abc import Iterable, Mapping
from itertools import chain
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from skycell.hub.recording.identity import plain, run_identity
from skycell.hub.recording.layout import STEP_ARRAYS, world_layout
from skycell.hub.recording.records import copy_running, running_fields
from skycell.hub.recording.sinks import InlineSink, ProcessSink
from skycell.hub.recording.writer import TEL
from skycell.protocol.accounting import Ledger, wire_bytes
from skycell.protocol.recording import EPISODE, EVENTS, METRICS, SUMMARY, WORLD

MAX_PENDING = 1 << 15  # queued messages: the chunk is finished even without a step
COUNTERS = ("missed_actions", "stale_actions", "impostor_actions", "duplicate_actions")
COUNTER_EVENTS = ("missed_action", "stale_action", "impostor_action", "duplicate_action")


class Recorder:
    """Records one run to `path` (see the module docstring for the calls and what they add).

    The hub's side of the recording: every message of the chunk in progress, raw or the
    hub's own, is one entry (topic, bytes, wall time, world index) of a list in call order
    (a step's batch of messages is one entry); per step the world's arrays are copied into
    per-chunk numpy buffers and a placeholder entry stands for the step's /world and
    /metrics records. A finished chunk is handed to the file's writer (writer.py `RunFile`),
    in a process of its own by default (`writer="process"`) or in this thread
    (`writer="inline"`)."""

    def __init__(
        self,
        path: str | Path,
        scenario: Mapping[str, Any] | None = None,
        metadata: Mapping[str, Any] | None = None,
        *,
        flush_steps: int = 200,
        flush_s: float = 2.0,
        chunk_size: int = 1 << 20,
        dt: float | None = None,
        writer: str = "process",
    ):
        if writer not in ("process", "inline"):
            raise ValueError(f"recorder: writer={writer!r}; allowed: 'process', 'inline'")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        open(self.path, "wb").close()  # a path that cannot be written fails here, by name
        self.scenario = dict(scenario or {})
        world = self.scenario.get("world", {}) or {}
        self.dt = float(dt if dt is not None else world.get("dt", 1.0))
        self.steps_per_episode = int(world.get("steps", 0) or 0)
        self.flush_steps = max(1, int(flush_steps))
        self.flush_s = float(flush_s)
        self._lock = threading.RLock()  # Zenoh callbacks may call message()/telemetry()
        self._busy = False
        self._owner = 0
        self._signalled: int | None = None
        self._stopped_by: int | None = None  # a signal its owner handled (stopped_by)
        self.closed = False
        self.writer_cpu_s = 0.0  # the writer process's CPU, known once closed
        self._chunk_size = int(chunk_size)
        # the chunk in progress: (topic, bytes or None, wall time ns, world index), call order
        self._pending: list[tuple[str | None, Any, int, int]] = []
        self._pack64 = msgpack.Packer(default=plain).pack
        self._pack = msgpack.Packer(use_single_float=True, default=plain).pack
        self._key_sets: dict[tuple[str, ...], tuple[str, ...]] = {}
        ident = run_identity(self.scenario, **dict(metadata or {}))
        self.identity = ident
        init = {
            "path": str(self.path),
            "identity": ident,
            "scenario_json": json.dumps(self.scenario, indent=1, default=plain).encode(),
            "dt": self.dt,
            "steps": self.steps_per_episode,
        }
        self._sink: InlineSink | ProcessSink = (
            ProcessSink(init) if writer == "process" else InlineSink(init)
        )
        # step state
        self._hub: Any = None
        self._episode = -1
        self._step = 0
        self._global = -1  # world records written, across episodes (sim-time axis)
        self._episodes_seen = 0
        self._counters_seen: dict[str, int] = {}
        self._counters_key: tuple[int, ...] = (0, 0, 0, 0)
        self._rejects_seen: dict[tuple[str, str], int] = {}
        self._rejects_total = 0
        self._tel_rows: list[tuple[int, int, int, int, int, int]] = []  # telemetry() calls
        self._tel_taken = 0  # rows of the chunk in progress that a _TEL entry stands for
        self._tel_any = False
        # the chunk's world arrays (allocated at the first step)
        self._sig: tuple | None = None
        self._bufs: dict[str, np.ndarray] = {}
        self._slots: list[dict[str, np.ndarray]] = []
        self._slot = 0
        self._b_ep = np.zeros(0, dtype=np.int64)
        self._b_step = np.zeros(0, dtype=np.int64)
        self._rows = 0
        self._cap = 0
        self._has_died = True
        self._prev_alive: np.ndarray | None = None
        self._since_flush = 0
        self._last_flush = time.monotonic()
        self._event_nolock("run_start", path=str(self.path))
        self._flush_nolock()  # header, schemas, identity and scenario are on disk at once

    # -- handing chunks over ----------------------------------------------------------------
    @property
    def counts(self) -> dict[str, int]:
        """Messages recorded so far per topic: the chunk in progress is handed over first,
        so the writer's counts are exact (telemetry records are made by the writer)."""
        with self._lock:
            if self.closed:
                return {}
            self._finalize(wait=True)
            return self._sink.counts()

    def _write(self, topic: str, data: Any, world: int | None = None) -> None:
        """One message of the hub's own channels, queued in call order."""
        self._pending.append(
            (topic, data, time.time_ns(), self._global if world is None else world)
        )

    def _finalize(self, wait: bool = False) -> None:
        """Hands the chunk in progress to the writer. `wait`: return once it is written and
        flushed to the OS."""
        pending = self._pending
        n = len(pending)
        if n:
            items = pending[:n]
            del pending[:n]  # what other threads appended meanwhile goes in the next chunk
            tel = None
            m = self._tel_taken
            if m:
                rows = self._tel_rows[:m]
                del self._tel_rows[:m]  # rows appended meanwhile go in the next chunk
                self._tel_taken = 0
                tel = np.fromiter(chain.from_iterable(rows), np.int64, 6 * m).reshape(m, 6)
            k = self._rows
            slot = self._slot if k else -1
            self._rows = 0
            self._sink.send((items, (slot, k) if k else None, tel))
            if k:
                self._use_slot(1 - slot)
        if wait:
            self._sink.sync()

    def _enter(self) -> bool:
        self._lock.acquire()
        if self.closed:
            self._lock.release()
            return False
        self._busy = True
        self._owner = threading.get_ident()
        return True

    def _leave(self) -> None:
        self._busy = False
        self._lock.release()
        if self._signalled is not None and threading.current_thread() is threading.main_thread():
            self._finish_on_signal()

    # -- public API -------------------------------------------------------------------------
    def message(self, key: str, payload: bytes, log_time_ns: int | None = None) -> None:
        """One protocol message the hub sent or received on Zenoh key `key`, byte for byte.

        Queued with its wall time and world index (list.append is atomic, so no lock); its
        Message record is made with the rest of its chunk."""
        if self.closed:
            return
        self._pending.append(
            (
                key,
                payload,
                time.time_ns() if log_time_ns is None else int(log_time_ns),
                self._global,
            )
        )
        if len(self._pending) >= MAX_PENDING:  # no step for a long while: write them now
            if self._enter():
                try:
                    self._flush_nolock(wait=False)
                finally:
                    self._leave()

    def messages(self, items: list[tuple[str, bytes]], log_time_ns: int | None = None) -> None:
        """`message()` for a whole batch (the hub's step: the actions it got, then the
        observations it sent), stamped with one wall time: one call instead of one per
        message. The hub's Coordinator keeps such a batch in `Coordinator.log`. Queued as
        one entry (a copy of the list), expanded when its chunk is built."""
        if self.closed or not items:
            return
        t = time.time_ns() if log_time_ns is None else int(log_time_ns)
        ks, ps = zip(*items, strict=True)
        # the same keys every step: one tuple object, which pickle sends once per chunk
        ks = self._key_sets.setdefault(ks, ks)
        if len(self._key_sets) > 256:
            self._key_sets.clear()
        lens = array("I", map(len, ps)).tobytes()
        self._pending.append((None, (ks, b"".join(ps), lens), t, self._global))
        if len(self._pending) >= MAX_PENDING:
            if self._enter():
                try:
                    self._flush_nolock(wait=False)
                finally:
                    self._leave()

    def telemetry(
        self,
        episode: int,
        step: int,
        sender: int,
        receiver: int,
        payload_bytes: int,
        wire: int | None = None,
        key: str | None = None,
    ) -> None:
        """One telemetry message `sender` sent `receiver` (give `wire` bytes or the `key`).
        Queued (list.append is atomic); grouped per step at the next step."""
        if wire is None:
            wire = wire_bytes(payload_bytes, key or "")
        self._tel_rows.append(
            (int(episode), int(step), int(sender), int(receiver), int(payload_bytes), int(wire))
        )

    def telemetry_rows(self, episode: int, step: int, rows: Iterable[Iterable[int]]) -> None:
        """Many at once: rows of [sender, receiver, payload bytes, wire bytes]."""
        ep, st = int(episode), int(step)
        self._tel_rows.extend((ep, st, *(int(x) for x in r)) for r in rows)

    def telemetry_block(self, rows: Any) -> None:
        """Rows (episode, step, sender, receiver, payload bytes, wire bytes), e.g. a batch an
        agent process reported (the Zenoh hub): queued like telemetry()'s, one list append
        for the lot, and grouped into their steps' /telemetry records at the next step."""
        if not self.closed:
            self._tel_rows.extend(np.asarray(rows, dtype=np.int64).reshape(-1, 6).tolist())

    def event(self, kind: str, **fields: Any) -> None:
        """An event of `kind` at the current step, with any msgpack-able fields."""
        if not self._enter():
            return
        try:
            self._event_nolock(kind, **fields)
        finally:
            self._leave()

    def on_step(self, hub: Any, info: Any) -> None:
        """The Coordinator hook: called after the observations of each step are published."""
        if not self._enter():
            return
        try:
            self._on_step(hub, info)
        finally:
            self._leave()

    def summary(self, summary: Mapping[str, Any]) -> None:
        """The run's summary (tools/summary.py) as one `/summary` message."""
        if not self._enter():
            return
        try:
            self._write(SUMMARY, self._pack64(dict(summary)))
        finally:
            self._leave()

    def flush(self) -> None:
        """Finish the chunk in progress and push it to the OS (crash safety)."""
        if not self._enter():
            return
        try:
            self._flush_nolock()
        finally:
            self._leave()

    def close(self, summary: Mapping[str, Any] | None = None) -> None:
        """Write what is pending, the summary section and the footer; idempotent."""
        with self._lock:
            if self.closed:
                return
            self._busy = True
            self._owner = threading.get_ident()
            done = False
            try:
                self._catch_up(self._hub)
                self._tel_mark(None)
                if summary is not None:
                    self._write(SUMMARY, self._pack64(dict(summary)))
                stopped = self._signalled is not None or self._stopped_by is not None
                reason = "signal" if stopped else "closed"
                self._event_nolock("run_end", reason=reason, counts=self.counts)
                self.closed = True  # message() drops from here on
                self._finalize()
                self.writer_cpu_s = self._sink.finish()
                done = True
            finally:
                if not done:  # closing after a failure: what was written stays readable
                    self._sink.abandon()
                self.closed = True
                self._busy = False

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def tap(self, ledger: Ledger) -> Ledger:
        """Makes every `ledger.record` (the agent runtime's accounting) also land in this
        recording, as a row of its step (Ledger.rows: an append, no call per message)."""
        ledger.rows = self._tel_rows
        return ledger

    # -- signals ----------------------------------------------------------------------------
    def install_signal_handlers(
        self, signums: Iterable[int] = (signal.SIGTERM, signal.SIGINT)
    ) -> bool:
        """SIGTERM/SIGINT: close the file properly, then exit with 128 + signal. Only from the
        main thread; returns False where handlers cannot be installed."""
        if threading.current_thread() is not threading.main_thread():
            return False

        def handler(signum: int, frame: Any) -> None:
            self._signalled = signum
            if not (self._busy and self._owner == threading.get_ident()):
                self._finish_on_signal()  # waits for another thread's write to end

        for s in signums:
            signal.signal(s, handler)
        return True

    def stopped_by(self, signum: int) -> None:
        """The run was stopped by `signum` and its owner closes the file itself (the
        in-process `up`, which ends after the step in progress): the `signal` event now, and
        `run_end` will say reason "signal", as when this recorder's own handler closes it."""
        if not self._enter():
            return
        try:
            self._stopped_by = int(signum)
            self._event_nolock("signal", signal=signal.Signals(signum).name)
        finally:
            self._leave()

    def _finish_on_signal(self) -> None:
        signum = self._signalled
        if signum is None or self.closed:
            return
        try:
            with self._lock:
                self._busy = True
                self._event_nolock("signal", signal=signal.Signals(signum).name)
                self._busy = False
        except Exception:  # noqa: BLE001 - closing matters more than the event
            pass
        self.close()
        raise SystemExit(128 + signum)

    # -- the step ---------------------------------------------------------------------------
    def _event_nolock(self, kind: str, **fields: Any) -> None:
        rec = {"kind": kind, "episode": self._episode, "step": self._step, "wall_time": time.time()}
        rec.update(fields)
        self._write(EVENTS, self._pack64(rec))

    def _catch_up(self, hub: Any) -> None:
        """Counter deltas since the last step (missed deadlines, rejects) and finished
        episodes' figures."""
        if hub is None:
            return
        c = hub.counters
        key = (
            getattr(c, "missed_actions", 0),
            getattr(c, "stale_actions", 0),
            getattr(c, "impostor_actions", 0),
            getattr(c, "duplicate_actions", 0),
        )
        if key != self._counters_key:
            self._counters_key = key
            for name, kind, now in zip(COUNTERS, COUNTER_EVENTS, key, strict=True):
                now = int(now)
                seen = self._counters_seen.get(name, 0)
                if now > seen:
                    self._event_nolock(kind, count=now - seen, total=now)
                    self._counters_seen[name] = now
        rejects = getattr(hub, "rejects", None)
        if rejects is not None and getattr(rejects, "total", None) != self._rejects_total:
            self._rejects_total = getattr(rejects, "total", None)
            counts = rejects.counts()
            if counts != self._rejects_seen:
                new = {
                    f"{k}.{r}": n - self._rejects_seen.get((k, r), 0)
                    for (k, r), n in counts.items()
                    if n > self._rejects_seen.get((k, r), 0)
                }
                if new:
                    self._event_nolock(
                        "rejected", count=sum(new.values()), by_reason=new, total=int(rejects.total)
                    )
                self._rejects_seen = dict(counts)
        summaries = getattr(c, "episode_summaries", ())
        while self._episodes_seen < len(summaries):
            ep = self._episodes_seen
            figs = {
                k: plain(v) if not isinstance(v, float) else v for k, v in summaries[ep].items()
            }
            self._write(EPISODE, self._pack64({"episode": ep, **figs}))
            self._event_nolock("episode_end", ended=ep, **figs)
            self._episodes_seen += 1

    def _tel_mark(self, before: tuple[int, int] | None) -> None:
        """A _TEL entry for the telemetry rows queued since the last one: the writer groups
        them by step and writes each step's /telemetry record once the step is over."""
        n = len(self._tel_rows)
        if n > self._tel_taken or self._tel_any:
            self._tel_any = True
            self._pending.append(
                (
                    TEL,
                    (self._tel_taken, n, before, before or (self._episode, self._step)),
                    time.time_ns(),
                    self._global,
                )
            )
            self._tel_taken = n

    def _alloc(self, hub: Any, info: Any) -> None:
        """Per-chunk buffers for the StepInfo arrays and the world's running metrics (the
        chunk in progress is finished first when their shapes change)."""
        sig = tuple(
            (getattr(info, a).shape, getattr(info, a).dtype)
            if getattr(info, a, None) is not None
            else None
            for a in STEP_ARRAYS
        )
        if sig == self._sig:
            return
        if self._rows:
            self._flush_nolock(wait=False)
        self._sig = sig
        self._has_died = getattr(info, "died", None) is not None
        u = int(info.pos.shape[1])
        n = int(info.serving.shape[-1])
        k = int(info.neighbours.shape[-1])
        self._layout = world_layout(u, k, n)
        cap = max(1, min(self.flush_steps, self._chunk_size // self._layout.size))
        self._cap = cap
        fields = []
        for a in STEP_ARRAYS:
            v = getattr(info, a, None)
            if v is None:  # died: from alive
                v = info.alive
            # user positions and serving UAVs as the world record holds them (cast on copy)
            dtype = {"user_pos": "<f4", "serving": "<i2"}.get(a, v.dtype.str)
            fields.append((a, np.dtype(dtype).str, (cap, *v.shape)))
        fields += [
            (name, dt, (cap, *shape)) for name, dt, shape in running_fields(hub.world.metrics)
        ]
        fields += [("episode", "<i8", (cap,)), ("step", "<i8", (cap,))]
        self._slots = self._sink.arena(fields)
        self._slot = 0
        self._use_slot(0)

    def _use_slot(self, slot: int) -> None:
        """Fill the world buffers of `slot` (two sets: the writer reads one while the hub
        fills the other)."""
        self._slot = slot
        self._sink.wait_free(slot)
        self._bufs = self._slots[slot]
        self._b_ep, self._b_step = self._bufs["episode"], self._bufs["step"]

    def _on_step(self, hub: Any, info: Any) -> None:
        self._hub = hub
        episode = int(getattr(hub, "episode", 0))
        step = int(info.step)
        self._global += 1
        self._catch_up(hub)
        self._tel_mark((episode, step))
        if episode != self._episode:
            self._episode, self._step = episode, step
            self._alloc(hub, info)
            self._prev_alive = None
            self._event_nolock(
                "episode_start", uavs=int(info.pos.shape[1]), users=int(info.serving.shape[-1])
            )
        self._step = step
        i = self._rows
        b = self._bufs
        for a in STEP_ARRAYS[:-2]:  # all but died and coverage
            b[a][i] = getattr(info, a)
        b["coverage"][i] = info.coverage
        b_died, b_used = b["died"], b["energy_used"]
        copy_running(hub.world.metrics, b, i)
        self._b_ep[i] = episode
        self._b_step[i] = step
        if self._has_died:
            b_died[i] = info.died
        elif self._prev_alive is not None:
            np.greater(self._prev_alive, info.alive, out=b_died[i])
        else:
            b_died[i] = False
        if not self._has_died:
            self._prev_alive = info.alive.copy()
        self._rows = i + 1
        t = time.time_ns()
        pending = self._pending
        g = self._global
        pending.append((WORLD, None, t, g))
        died = b_died[i, 0]
        if np.count_nonzero(died):
            used = b_used[i, 0]
            for j in np.flatnonzero(died).tolist():
                self._event_nolock("death", agent=j, energy_used=float(used[j]))
        if step >= 1:
            pending.append((METRICS, None, t, g))
        self._since_flush += 1
        if (
            self._since_flush >= self.flush_steps
            or self._rows >= self._cap
            or time.monotonic() - self._last_flush >= self.flush_s
        ):
            self._flush_nolock(wait=False)  # the writer flushes it to the OS when written

    def _flush_nolock(self, wait: bool = True) -> None:
        self._finalize(wait)
        self._since_flush = 0
        self._last_flush = time.monotonic()
