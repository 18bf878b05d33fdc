"""The hub's MCAP recording of a whole run (docs/RECORDING.md has every channel's schema).

One `Recorder` per run, used the same way by the in-process swarm and the Zenoh hub:

    rec = Recorder(path, scenario.to_dict(), {"method": "cmad", "transport": "zenoh"})
    rec.install_signal_handlers()            # SIGTERM/SIGINT close the file properly
    hub = Coordinator(..., on_step=rec.on_step)
    rec.message(key, payload)                # every observation/action the hub sends or gets
    rec.telemetry(ep, step, sender, receiver, payload_bytes, wire_bytes)  # accounting
    rec.event("join", agent=3, session="...")
    rec.close(summary)                       # idempotent; also run by the signal handler

What goes in: per step the world (`/world`) and its metrics (`/metrics`), per step the
telemetry accounting (`/telemetry`), events (`/events`), per episode the world's own episode
figures (`/episode`), the run's summary (`/summary`), and every observation/action message
byte for byte as the codec made it, each Zenoh key on its own channel (`sc/o/3`, `sc/a/3`, ...).
All messages are msgpack (`MessageEncoding.MessagePack`) with a JSON Schema per channel; chunks
are zstd-compressed. The scenario is the attachment `scenario.json`, the run's identity the
metadata record `skycell.run`.

Crash safety: the chunk in progress is finished and the file flushed every `flush_steps`
steps or `flush_s` seconds, so a SIGKILLed hub leaves a file whose every finished chunk is
readable (tools/mcap_read.py; `rerun mcap check --recover`). A signal arriving in the middle of
a write is acted on once that write is done, so the file is never closed half-way through a
record.

The hub knows no learning: nothing here depends on agent/.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import signal
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
from mcap.opcode import Opcode
from mcap.records import MessageIndex
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from skycell.protocol import messages as pm
from skycell.protocol.accounting import Ledger, wire_bytes
from skycell.protocol.codec import SCHEMA_VERSION, TAGS

RECORDING_VERSION = 1
_MSG_HEAD = struct.Struct("<BQHIQQ")  # MCAP Message record: opcode, length, channel, seq, times
PROFILE = "skycell"

# ---------------------------------------------------------------------------------------------
# JSON Schemas of the hub's own channels (docs/RECORDING.md prints them).

_NUM = {"type": "number"}
_INT = {"type": "integer"}
_BOOL = {"type": "boolean"}
# msgpack bin (raw bytes); JSON Schema has no bytes type, so it is named by its media type
_BIN = {"type": "string", "contentMediaType": "application/octet-stream"}


def _arr(items: dict, n: int | None = None) -> dict:
    out: dict[str, Any] = {"type": "array", "items": items}
    if n is not None:
        out["minItems"] = out["maxItems"] = n
    return out


def _obj(title: str, desc: str, props: dict[str, dict], extra: bool = False) -> dict:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": desc,
        "type": "object",
        "properties": props,
        "required": list(props),
        "additionalProperties": extra,
    }


_STEP = {
    "episode": {**_INT, "description": "episode index, from 0"},
    "step": {**_INT, "description": "step within the episode; 0 is the reset snapshot"},
}

SCHEMAS: dict[str, dict] = {
    "skycell.World": _obj(
        "skycell.World",
        "The world after a reset (step 0) or a step. Per-UAV arrays have U entries in id order, "
        "per-user arrays N.",
        {
            **_STEP,
            "t": {**_NUM, "description": "sim time within the episode, s (step * dt)"},
            "pos": _arr(_arr(_NUM, 3)) | {"description": "UAV x, y, altitude h (m)"},
            "alive": _arr(_BOOL),
            "executed": _arr(_BOOL) | {"description": "the UAV's last action was executed"},
            "score": _arr(_INT) | {"description": "connectivity score C_j (users served)"},
            "rate": _arr(_NUM) | {"description": "bit/s served by the UAV"},
            "energy": _arr(_NUM) | {"description": "J spent in this step"},
            "energy_used": _arr(_NUM) | {"description": "J spent this episode"},
            "energy_left": _arr(_NUM) | {"description": "J left in the battery"},
            "neighbours": _arr(_arr(_INT))
            | {"description": "ANR lists, nearest first, -1 padded to K"},
            "user_pos": _BIN
            | {"description": "user x, y (m): msgpack bin, little-endian float32, shape (N, 2)"},
            "serving": _BIN
            | {
                "description": "serving UAV of each user, -1 unserved: msgpack bin, "
                "little-endian int16, shape (N,)"
            },
        },
    ),
    "skycell.Metrics": _obj(
        "skycell.Metrics",
        "Evaluation figures of one world step (steps >= 1; the reset snapshot is no step). "
        "*_mean and the cumulative figures over steps 1..step equal the episode summary at "
        "the last step.",
        {
            **_STEP,
            "t": _NUM,
            "coverage_pct": {**_NUM, "description": "connected users / users this step, %"},
            "coverage_pct_mean": {**_NUM, "description": "mean of coverage_pct so far"},
            "bits": {**_NUM, "description": "bits delivered this step (sum rate * dt)"},
            "energy_j": {**_NUM, "description": "J spent by all UAVs this step"},
            "ee": {**_NUM, "description": "bits / energy_j of this step (bit/J)"},
            "bits_total": _NUM,
            "energy_total_j": _NUM,
            "ee_total": {**_NUM, "description": "Eq. 8 over steps 1..step (bit/J)"},
            "fairness_users": {**_NUM, "description": "Jain over users of coverage so far"},
            "fairness_load": {**_NUM, "description": "Jain over alive UAVs of C_j this step"},
            "fairness_load_mean": _NUM,
            "alive": _INT,
            "deaths": {**_INT, "description": "UAVs dead so far this episode"},
        },
    ),
    "skycell.Telemetry": _obj(
        "skycell.Telemetry",
        "Control overhead of one step: every telemetry message an agent reported sending. "
        "Several records may carry the same (episode, step) when reports arrive late: add "
        "them.",
        {
            **_STEP,
            "links": _arr(_arr(_INT, 4))
            | {"description": "[sender, receiver, payload bytes, wire bytes], one per message"},
            "messages": _INT,
            "payload_bits": _INT,
            "wire_bits": _INT,
        },
    ),
    "skycell.Event": _obj(
        "skycell.Event",
        "Something that happened: run_start, episode_start, episode_end, join, leave, death, "
        "missed_action, stale_action, impostor_action, duplicate_action, rejected, signal, "
        "run_end, and whatever the hub adds. Extra fields depend on the kind.",
        {
            "kind": {"type": "string"},
            **_STEP,
            "wall_time": {**_NUM, "description": "Unix time, s"},
        },
        extra=True,
    ),
    "skycell.Episode": _obj(
        "skycell.Episode",
        "The world's own figures of a finished episode (hub/metrics.py EpisodeMetrics.summary).",
        {"episode": _INT},
        extra=True,
    ),
    "skycell.Summary": _obj(
        "skycell.Summary",
        "The run's summary (tools/summary.py keys), written at close.",
        {},
        extra=True,
    ),
}

CHANNELS = {  # topic -> schema name
    "/world": "skycell.World",
    "/metrics": "skycell.Metrics",
    "/telemetry": "skycell.Telemetry",
    "/events": "skycell.Event",
    "/episode": "skycell.Episode",
    "/summary": "skycell.Summary",
}


def _field_schema(annotation: str) -> dict:
    a = annotation.replace(" ", "")
    simple = {
        "int": _INT,
        "float": _NUM,
        "bool": _BOOL,
        "str": {"type": "string"},
        "dict": {"type": "object"},
    }
    if a in simple:
        return dict(simple[a])
    if a.endswith("|None"):
        return {"oneOf": [_field_schema(a[: -len("|None")]), {"type": "null"}]}
    if a.startswith("tuple[") and a.endswith("]"):
        parts = a[len("tuple[") : -1].split(",")
        if len(parts) == 2 and parts[1] == "...":
            return _arr(_field_schema(parts[0]))
        return {"type": "array", "prefixItems": [_field_schema(p) for p in parts], "items": False}
    return {}


def message_schema(cls: type) -> dict:
    """The JSON Schema of one protocol message as the codec writes it: the msgpack array
    ``[tag, schema_version, field1, ...]`` in dataclass field order."""
    items = [
        {"const": TAGS[cls], "description": "message tag"},
        {"const": SCHEMA_VERSION, "description": "schema version"},
    ]
    for f in dataclasses.fields(cls):
        items.append(_field_schema(str(f.type)) | {"title": f.name})
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": f"skycell.protocol.{cls.__name__}",
        "description": (cls.__doc__ or "").strip().splitlines()[0]
        + " Bytes exactly as protocol/codec.py encoded them (floats as float32).",
        "type": "array",
        "prefixItems": items,
        "items": False,
    }


# Zenoh key channel letter (protocol/keys.py) -> message type and who sends it
RAW_KINDS: dict[str, tuple[type, str]] = {
    "o": (pm.Observation, "hub->agent"),
    "a": (pm.Action, "agent->hub"),
    "t": (pm.Telemetry, "agent->agent"),
    "j": (pm.Join, "agent->hub"),
    "w": (pm.Welcome, "hub->agent"),
    "e": (pm.End, "hub->all"),
}


# ---------------------------------------------------------------------------------------------
# The run's identity


def _git_commit() -> str:
    root = Path(__file__).resolve().parents[1]
    try:
        out = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5
        )
        commit = out.stdout.strip() if out.returncode == 0 else "unknown"
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
        )
        if commit != "unknown" and dirty.returncode == 0 and dirty.stdout.strip():
            commit += "-dirty"
        return commit
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _version(dist: str) -> str:
    from importlib import metadata

    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "absent"


def run_identity(scenario: Mapping[str, Any] | None = None, **extra: Any) -> dict[str, str]:
    """The metadata record: seed, method, versions, git commit, host, time (all strings)."""
    sc = scenario or {}
    ident = {
        "recording_version": str(RECORDING_VERSION),
        "protocol_schema_version": str(SCHEMA_VERSION),
        "scenario": str(sc.get("name", "")),
        "seed": str(sc.get("seed", "")),
        "method": str(sc.get("method", "")),
        "episodes": str(sc.get("episodes", "")),
        "agents": str(sc.get("world", {}).get("uavs", {}).get("count", "")),
        "git_commit": _git_commit(),
        "skycell": _version("skycell"),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "mcap": _version("mcap"),
        "msgpack": _version("msgpack"),
        "rerun_sdk": _version("rerun-sdk"),
        "host": platform.node(),
        "platform": platform.platform(),
        "argv": " ".join(sys.argv),
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    ident.update({k: str(v) for k, v in extra.items()})
    return ident


def _jain(x: np.ndarray) -> float:
    """Jain's index of a 1-D array, 0 for an empty or all-zero one (hub/metrics.py `jain`,
    without its masking and broadcasting, which cost more than the index on the hot path)."""
    s = float(x.sum())
    d = x.size * float(np.dot(x, x))
    return s * s / d if d > 0 else 0.0


def _plain(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (set, frozenset, tuple)):
        return list(o)
    return str(o)


# ---------------------------------------------------------------------------------------------


class Recorder:
    """Writes one run to `path` (see the module docstring for the calls and what they add)."""

    def __init__(
        self,
        path: str | Path,
        scenario: Mapping[str, Any] | None = None,
        metadata: Mapping[str, Any] | None = None,
        *,
        flush_steps: int = 50,
        flush_s: float = 2.0,
        chunk_size: int = 1 << 20,
        dt: float | None = None,
    ):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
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
        self.closed = False
        self.counts: dict[str, int] = {}
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library=f"skycell-recorder/{RECORDING_VERSION}")
        self._chunk_size = chunk_size
        self._fast = self._fast_path()
        self._pack = msgpack.Packer(use_single_float=True, default=_plain).pack
        self._pack64 = msgpack.Packer(default=_plain).pack
        self._schema_ids: dict[str, int] = {}
        self._channel_ids: dict[str, int] = {}
        self._raw_ahead: dict[str, int] = {}  # raw topic -> 1 for observations, else 0
        for name, schema in SCHEMAS.items():
            self._schema_ids[name] = self._writer.register_schema(
                name, SchemaEncoding.JSONSchema, json.dumps(schema).encode()
            )
        for topic, schema_name in CHANNELS.items():
            self._channel_ids[topic] = self._writer.register_channel(
                topic,
                MessageEncoding.MessagePack,
                self._schema_ids[schema_name],
                {"kind": "hub"},
            )
        ident = run_identity(self.scenario, **dict(metadata or {}))
        self.identity = ident
        self._writer.add_metadata("skycell.run", ident)
        now = time.time_ns()
        self._writer.add_attachment(
            now,
            now,
            "scenario.json",
            "application/json",
            json.dumps(self.scenario, indent=1, default=_plain).encode(),
        )
        self._last_ns = now
        # step state
        self._hub: Any = None
        self._episode = -1
        self._step = 0
        self._global = -1  # world records written, across episodes (sim-time axis)
        self._episodes_seen = 0
        self._prev_alive: np.ndarray | None = None
        self._counters_seen: dict[str, int] = {}
        self._rejects_seen: dict[tuple[str, str], int] = {}
        self._tel: dict[tuple[int, int], list[list[int]]] = {}
        self._since_flush = 0
        self._last_flush = time.monotonic()
        self._reset_metrics(0)
        self._event_nolock("run_start", path=str(self.path))
        self._writer.flush()  # header, schemas, identity and scenario are on disk at once

    # -- low level ------------------------------------------------------------------------
    def _now(self) -> int:
        t = time.time_ns()
        if t <= self._last_ns:
            t = self._last_ns + 1
        self._last_ns = t
        return t

    def _sim_ns(self) -> int:
        return int(round(max(self._global, 0) * self.dt * 1e9))

    def _write(self, topic: str, data: bytes, sim_ns: int | None = None) -> None:
        cid = self._channel_ids[topic]
        seq = self.counts.get(topic, 0)
        self.counts[topic] = seq + 1
        self._add(cid, self._now(), data, self._sim_ns() if sim_ns is None else sim_ns, seq)

    def _fast_path(self) -> bool:
        """mcap 1.6's Writer.add_message costs ~15 us a message in Python; the hub records
        ~20 messages a step, so `_add` appends the Message record to the writer's chunk itself
        (the same bytes, index and statistics Writer.add_message would produce)."""
        w = self._writer
        try:
            self._cb = w._Writer__chunk_builder
            self._stats = w._Writer__statistics
            self._finalize = w._Writer__finalize_chunk
            self._cbuf_owner = self._cb.record_writer
            _ = self._cbuf_owner._buffer.tell
        except AttributeError:
            return False
        return self._cb is not None and Opcode.MESSAGE == 0x05

    def _add(self, cid: int, log_time: int, data: bytes, pub: int, seq: int) -> None:
        if not self._fast:
            self._writer.add_message(cid, log_time, data, pub, seq)
            return
        cb = self._cb
        buf = self._cbuf_owner._buffer
        off = buf.tell()
        idx = cb.message_indices.get(cid)
        if idx is None:
            idx = cb.message_indices[cid] = MessageIndex(channel_id=cid, records=[])
        idx.records.append((log_time, off))
        if cb.num_messages == 0:
            cb.message_start_time = cb.message_end_time = log_time
        else:
            if log_time < cb.message_start_time:
                cb.message_start_time = log_time
            if log_time > cb.message_end_time:
                cb.message_end_time = log_time
        cb.num_messages += 1
        buf.write(_MSG_HEAD.pack(0x05, 22 + len(data), cid, seq, log_time, pub))
        buf.write(data)
        st = self._stats
        if st.message_count == 0:
            st.message_start_time = st.message_end_time = log_time
        else:
            if log_time < st.message_start_time:
                st.message_start_time = log_time
            if log_time > st.message_end_time:
                st.message_end_time = log_time
        st.channel_message_counts[cid] += 1
        st.message_count += 1
        if off + 31 + len(data) > self._chunk_size:
            self._finalize()

    def _raw_channel(self, key: str) -> str:
        topic = key
        if topic not in self._channel_ids:
            parts = key.split("/")
            letter = parts[-2] if len(parts) >= 2 and parts[-1].isdigit() else parts[-1]
            if len(parts) >= 2 and parts[-2] == "w":
                letter = "w"
            cls, direction = RAW_KINDS.get(letter, (None, "unknown"))
            name = f"skycell.protocol.{cls.__name__}" if cls else "skycell.protocol.Any"
            if name not in self._schema_ids:
                schema = message_schema(cls) if cls else {"description": "undecoded bytes"}
                self._schema_ids[name] = self._writer.register_schema(
                    name, SchemaEncoding.JSONSchema, json.dumps(schema).encode()
                )
            meta = {"kind": "raw", "key": key, "direction": direction}
            if parts[-1].isdigit():
                meta["agent"] = parts[-1]
            self._raw_ahead[topic] = 1 if letter == "o" else 0
            self._channel_ids[topic] = self._writer.register_channel(
                topic, MessageEncoding.MessagePack, self._schema_ids[name], meta
            )
        return topic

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
        """One protocol message the hub sent or received on Zenoh key `key`, byte for byte."""
        if not self._enter():
            return
        try:
            topic = key if key in self._raw_ahead else self._raw_channel(key)
            cid = self._channel_ids[topic]
            seq = self.counts.get(topic, 0)
            self.counts[topic] = seq + 1
            t = self._now() if log_time_ns is None else int(log_time_ns)
            # an observation is sent just before the on_step of the step it belongs to
            g = self._global + self._raw_ahead[topic]
            sim = int(round(max(g, 0) * self.dt * 1e9))
            self._add(cid, t, payload, sim, seq)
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
        """One telemetry message `sender` sent `receiver` (give `wire` bytes or the `key`)."""
        if wire is None:
            wire = wire_bytes(payload_bytes, key or "")
        with self._lock:
            self._tel.setdefault((int(episode), int(step)), []).append(
                [int(sender), int(receiver), int(payload_bytes), int(wire)]
            )

    def telemetry_rows(self, episode: int, step: int, rows: Iterable[Iterable[int]]) -> None:
        """Many at once: rows of [sender, receiver, payload bytes, wire bytes]."""
        with self._lock:
            self._tel.setdefault((int(episode), int(step)), []).extend(
                [int(x) for x in r] for r in rows
            )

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
            self._write("/summary", self._pack64(dict(summary)))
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
            try:
                self._catch_up(self._hub)
                self._flush_telemetry(None)
                if summary is not None:
                    self._write("/summary", self._pack64(dict(summary)))
                reason = "signal" if self._signalled is not None else "closed"
                self._event_nolock("run_end", reason=reason, counts=dict(self.counts))
                self._writer.finish()
                self._file.flush()
                os.fsync(self._file.fileno())
            finally:
                self._file.close()
                self.closed = True
                self._busy = False

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def tap(self, ledger: Ledger) -> Ledger:
        """Makes `ledger.record` (agent runtime's accounting) also report to this recorder."""
        original = ledger.record
        rec = self

        def record(episode, step, sender, receiver, payload_bytes, key, attachment_len=0):
            original(episode, step, sender, receiver, payload_bytes, key, attachment_len)
            rec.telemetry(
                episode,
                step,
                sender,
                receiver,
                payload_bytes,
                wire_bytes(payload_bytes, key, attachment_len),
            )

        ledger.record = record  # type: ignore[method-assign]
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
        self._write("/events", self._pack64(rec))

    def _reset_metrics(self, n_users: int) -> None:
        self._m_steps = 0
        self._m_bits = 0.0
        self._m_energy = 0.0
        self._m_cov = 0.0
        self._m_load = 0.0
        self._m_deaths = 0
        self._m_connected = np.zeros(n_users, dtype=np.int64)

    def _catch_up(self, hub: Any) -> None:
        """Counter deltas since the last step (missed deadlines, rejects) and finished
        episodes' figures."""
        if hub is None:
            return
        c = hub.counters
        for name, kind in (
            ("missed_actions", "missed_action"),
            ("stale_actions", "stale_action"),
            ("impostor_actions", "impostor_action"),
            ("duplicate_actions", "duplicate_action"),
        ):
            now = int(getattr(c, name, 0))
            seen = self._counters_seen.get(name, 0)
            if now > seen:
                self._event_nolock(kind, count=now - seen, total=now)
                self._counters_seen[name] = now
        rejects = getattr(hub, "rejects", None)
        if rejects is not None:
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
        summaries = getattr(c, "episode_summaries", [])
        while self._episodes_seen < len(summaries):
            ep = self._episodes_seen
            figs = {
                k: _plain(v) if not isinstance(v, float) else v for k, v in summaries[ep].items()
            }
            self._write("/episode", self._pack64({"episode": ep, **figs}))
            self._event_nolock("episode_end", ended=ep, **figs)
            self._episodes_seen += 1

    def _flush_telemetry(self, before: tuple[int, int] | None) -> None:
        if not self._tel:
            return
        done = sorted(k for k in self._tel if before is None or k < before)
        for ep, st in done:
            links = self._tel.pop((ep, st))
            payload = sum(r[2] for r in links)
            wire = sum(r[3] for r in links)
            rec = {
                "episode": ep,
                "step": st,
                "links": links,
                "messages": len(links),
                "payload_bits": 8 * payload,
                "wire_bits": 8 * wire,
            }
            sim = self._sim_ns() - int(round(max(0, self._step - st) * self.dt * 1e9))
            self._write("/telemetry", self._pack(rec), max(sim, 0))

    def _on_step(self, hub: Any, info: Any) -> None:
        self._hub = hub
        episode = int(getattr(hub, "episode", 0))
        step = int(info.step)
        self._global += 1
        self._catch_up(hub)
        self._flush_telemetry((episode, step))
        if episode != self._episode:
            self._episode, self._step = episode, step
            self._reset_metrics(int(info.serving.shape[-1]))
            self._prev_alive = None
            self._event_nolock(
                "episode_start", uavs=int(info.pos.shape[1]), users=int(info.serving.shape[-1])
            )
        self._episode, self._step = episode, step
        pos = info.pos[0]
        alive = info.alive[0]
        serving = info.serving[0]
        nb = info.neighbours[0]
        t = step * self.dt
        world = {
            "episode": episode,
            "step": step,
            "t": t,
            "pos": pos.tolist(),
            "alive": alive.tolist(),
            "executed": info.executed[0].tolist(),
            "score": info.score[0].tolist(),
            "rate": info.rate[0].tolist(),
            "energy": info.energy[0].tolist(),
            "energy_used": info.energy_used[0].tolist(),
            "energy_left": info.energy_left[0].tolist(),
            "neighbours": nb.tolist(),
            "user_pos": info.user_pos[0].astype("<f4").tobytes(),
            "serving": serving.astype("<i2").tobytes(),
        }
        self._write("/world", self._pack(world))
        died = info.died[0] if getattr(info, "died", None) is not None else None
        if died is None and self._prev_alive is not None:
            died = self._prev_alive & ~alive
        if died is not None and died.any():
            for j in np.flatnonzero(died):
                self._event_nolock("death", agent=int(j), energy_used=float(info.energy_used[0, j]))
        self._prev_alive = alive.copy()
        if step >= 1:
            self._metrics(info, episode, step, t, alive, serving, died)
        self._since_flush += 1
        if (
            self._since_flush >= self.flush_steps
            or time.monotonic() - self._last_flush >= self.flush_s
        ):
            self._flush_nolock()

    def _metrics(self, info, episode, step, t, alive, serving, died) -> None:
        bits = float(info.rate[0].sum()) * self.dt
        energy = float(info.energy[0].sum())
        connected = serving >= 0
        cov = float(info.coverage[0])
        load = _jain(info.score[0][alive].astype(np.float64))
        self._m_steps += 1
        self._m_bits += bits
        self._m_energy += energy
        self._m_cov += cov
        self._m_load += load
        if died is not None:
            self._m_deaths += int(np.count_nonzero(died))
        if self._m_connected.shape != connected.shape:
            self._m_connected = np.zeros(connected.shape, dtype=np.int64)
        self._m_connected += connected
        n = self._m_steps
        rec = {
            "episode": episode,
            "step": step,
            "t": t,
            "coverage_pct": 100.0 * cov,
            "coverage_pct_mean": 100.0 * self._m_cov / n,
            "bits": bits,
            "energy_j": energy,
            "ee": bits / energy if energy > 0 else 0.0,
            "bits_total": self._m_bits,
            "energy_total_j": self._m_energy,
            "ee_total": self._m_bits / self._m_energy if self._m_energy > 0 else 0.0,
            "fairness_users": _jain(self._m_connected / n),
            "fairness_load": load,
            "fairness_load_mean": self._m_load / n,
            "alive": int(np.count_nonzero(alive)),
            "deaths": self._m_deaths,
        }
        self._write("/metrics", self._pack64(rec))

    def _flush_nolock(self) -> None:
        self._writer.flush()
        self._since_flush = 0
        self._last_flush = time.monotonic()
