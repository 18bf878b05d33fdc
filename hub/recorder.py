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

Crash safety: the chunk in progress is finished every `flush_steps` steps or `flush_s`
seconds and handed to the writer thread, which compresses it, writes it and flushes the file,
so a SIGKILLed hub leaves a file whose every written chunk is readable (tools/mcap_read.py;
`rerun mcap check --recover`).

Cost: `message()` only queues; the queue is written in one loop before the next record of any
other kind, and the world record and metrics are built from one list per StepInfo array
(tools/bench_record.py measures what it all costs the swarm). A signal arriving in the middle of
a write is acted on once that write is done, so the file is never closed half-way through a
record.

The hub knows no learning: nothing here depends on agent/.
"""

from __future__ import annotations

import dataclasses
import json
import operator
import os
import platform
import queue
import signal
import struct
import subprocess
import sys
import threading
import time
import zlib
from array import array
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.well_known import MessageEncoding, SchemaEncoding

from skycell.protocol import messages as pm
from skycell.protocol.accounting import Ledger, wire_bytes
from skycell.protocol.codec import SCHEMA_VERSION, TAGS

RECORDING_VERSION = 1
# MCAP records packed here (https://mcap.dev/spec): Message (opcode, length, channel, sequence,
# log time, publish time), Message Index (opcode, length, channel, records' byte length), Chunk
# (opcode, length, start, end, uncompressed size and CRC, "zstd", records' byte length)
_MSG_HEAD = struct.Struct("<BQHIQQ")
_IDX_HEAD = struct.Struct("<BQHI")
_CHUNK_HEAD = struct.Struct("<BQQQQII4sQ")
_OP_MESSAGE, _OP_CHUNK, _OP_MESSAGE_INDEX = Opcode.MESSAGE, Opcode.CHUNK, Opcode.MESSAGE_INDEX
_MAGIC = b"\x89MCAP0\r\n"
_LITTLE = sys.byteorder == "little"
_MAX_PENDING = 4096  # queued message() calls written at once even without a step
_COUNTERS = ("missed_actions", "stale_actions", "impostor_actions", "duplicate_actions")
_COUNTER_EVENTS = ("missed_action", "stale_action", "impostor_action", "duplicate_action")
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


class _Chan:
    """One channel's writing state: id, next sequence number, whether its messages belong to
    the next world record (observations), and its message index in the chunk in progress
    (log_time, offset pairs, flat)."""

    __slots__ = ("ahead", "cid", "idx", "seq", "topic")

    def __init__(self, cid: int, topic: str, ahead: int):
        self.cid = cid
        self.topic = topic
        self.seq = 0
        self.ahead = ahead
        self.idx = array("Q")


def _record(rec: Any) -> bytes:
    """One MCAP record's bytes (mcap's own serialisation: for the rare records only)."""
    b = RecordBuilder()
    rec.write(b)
    return b.end()


class Recorder:
    """Writes one run to `path` (see the module docstring for the calls and what they add).

    The MCAP writing is done here rather than by mcap's Writer (about 15 us a message in
    Python): Message records are packed straight into the chunk buffer, the message index is
    a flat array('Q') per channel, and `message()` only queues (key, bytes, wall time, world
    index), drained in one loop before every other write. The rare records (schemas,
    channels, metadata, attachment, indexes, statistics, footer) are mcap's own classes, so
    the file is what mcap's Writer would write for the same calls."""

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
        level: int = 3,
        threaded: bool = True,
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
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._fpos = 0
        self._chunk_size = int(chunk_size)
        self._cctx = zstandard.ZstdCompressor(level=level)
        self._buf = bytearray()  # records of the chunk in progress
        self._chunk_n = 0
        self._chunk_t0 = 0
        self._n_msgs = 0
        self._t_first = 0
        self._pending: list[tuple[str, bytes, int, int]] = []  # queued message() calls
        self._pack = msgpack.Packer(use_single_float=True, default=_plain).pack
        self._pack64 = msgpack.Packer(default=_plain).pack
        self._schemas: list[Schema] = []
        self._schema_ids: dict[str, int] = {}
        self._channel_recs: list[Channel] = []
        self._chans: dict[str, _Chan] = {}  # topic -> state
        self._chan_list: list[_Chan] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._jobs: queue.Queue | None = None  # chunks for the writer thread
        self._writer_error: BaseException | None = None
        self._put(_MAGIC)
        self._put(_record(Header(PROFILE, f"skycell-recorder/{RECORDING_VERSION}")))
        for name, schema in SCHEMAS.items():
            self._register_schema(name, json.dumps(schema).encode())
        for topic, schema_name in CHANNELS.items():
            self._register_channel(topic, self._schema_ids[schema_name], {"kind": "hub"}, 0)
        self._ch_world = self._chans["/world"]
        self._ch_metrics = self._chans["/metrics"]
        self._ch_events = self._chans["/events"]
        ident = run_identity(self.scenario, **dict(metadata or {}))
        self.identity = ident
        rec = _record(Metadata(name="skycell.run", metadata=ident))
        self._metadata_indexes.append(
            MetadataIndex(offset=self._fpos, length=len(rec), name="skycell.run")
        )
        self._put(rec)
        now = time.time_ns()
        data = json.dumps(self.scenario, indent=1, default=_plain).encode()
        rec = _record(Attachment(now, now, "scenario.json", "application/json", data))
        self._attachment_indexes.append(
            AttachmentIndex(
                offset=self._fpos,
                length=len(rec),
                log_time=now,
                create_time=now,
                data_size=len(data),
                name="scenario.json",
                media_type="application/json",
            )
        )
        self._put(rec)
        self._last_ns = now
        # step state
        self._hub: Any = None
        self._episode = -1
        self._step = 0
        self._global = -1  # world records written, across episodes (sim-time axis)
        self._episodes_seen = 0
        self._prev_alive: list[bool] | None = None
        self._counters_seen: dict[str, int] = {}
        self._counters_key: tuple[int, ...] = (0, 0, 0, 0)
        self._rejects_seen: dict[tuple[str, str], int] = {}
        self._rejects_total = 0
        self._tel: dict[tuple[int, int], list[list[int]]] = {}
        self._since_flush = 0
        self._last_flush = time.monotonic()
        self._reset_metrics(0)
        self._event_nolock("run_start", path=str(self.path))
        self._flush_nolock()  # header, schemas, identity and scenario are on disk at once
        # from here on the file is written by one thread only, the writer
        self._jobs = queue.Queue() if threaded else None
        if self._jobs is not None:
            self._thread = threading.Thread(
                target=self._writer_loop, name="skycell-recorder-writer", daemon=True
            )
            self._thread.start()

    # -- low level: the MCAP file ---------------------------------------------------------
    @property
    def counts(self) -> dict[str, int]:
        """Messages written so far per topic."""
        with self._lock:
            self._drain()
            return {c.topic: c.seq for c in self._chan_list if c.seq}

    def _put(self, data: bytes | bytearray) -> None:
        self._file.write(data)
        self._fpos += len(data)

    def _register_schema(self, name: str, data: bytes) -> int:
        sid = len(self._schemas) + 1
        rec = Schema(id=sid, data=data, encoding=SchemaEncoding.JSONSchema, name=name)
        self._schemas.append(rec)
        self._schema_ids[name] = sid
        self._buf += _record(rec)  # in the chunk, as mcap's Writer does
        return sid

    def _register_channel(self, topic: str, sid: int, meta: dict[str, str], ahead: int) -> _Chan:
        cid = len(self._channel_recs) + 1
        rec = Channel(
            id=cid,
            topic=topic,
            message_encoding=MessageEncoding.MessagePack,
            schema_id=sid,
            metadata=meta,
        )
        self._channel_recs.append(rec)
        self._buf += _record(rec)
        ch = self._chans[topic] = _Chan(cid, topic, ahead)
        self._chan_list.append(ch)
        return ch

    def _sim_ns(self) -> int:
        return int(round(max(self._global, 0) * self.dt * 1e9))

    def _write(self, ch: _Chan, data: bytes, sim_ns: int | None = None) -> None:
        """One message of the hub's own channels, now (queued raw messages first)."""
        if self._pending:
            self._drain()
        t = time.time_ns()
        if t <= self._last_ns:
            t = self._last_ns + 1
        self._last_ns = t
        buf = self._buf
        off = len(buf)
        pub = self._sim_ns() if sim_ns is None else sim_ns
        buf += _MSG_HEAD.pack(_OP_MESSAGE, 22 + len(data), ch.cid, ch.seq, t, pub)
        buf += data
        ch.seq += 1
        ch.idx.append(t)
        ch.idx.append(off)
        if self._chunk_n == 0:
            self._chunk_t0 = t
            if self._n_msgs == 0:
                self._t_first = t
        self._chunk_n += 1
        self._n_msgs += 1
        if len(buf) > self._chunk_size:
            self._finalize()

    def _drain(self) -> None:
        """Writes the queued message() calls in one loop (under the lock)."""
        pending = self._pending
        n = len(pending)
        if not n:
            return
        chans = self._chans
        buf = self._buf
        head = _MSG_HEAD.pack
        last = self._last_ns
        dt = self.dt
        sims: dict[int, int] = {}
        if self._chunk_n == 0:
            self._chunk_t0 = max(pending[0][2], last + 1)
            if self._n_msgs == 0:
                self._t_first = self._chunk_t0
        for i in range(n):
            key, payload, t, g = pending[i]
            ch = chans.get(key)
            if ch is None:
                ch = self._raw_channel(key)
                buf = self._buf
            g += ch.ahead
            pub = sims.get(g)
            if pub is None:
                pub = sims[g] = int(round(max(g, 0) * dt * 1e9))
            if t <= last:
                t = last + 1
            last = t
            off = len(buf)
            buf += head(_OP_MESSAGE, 22 + len(payload), ch.cid, ch.seq, t, pub)
            buf += payload
            ch.seq += 1
            ch.idx.append(t)
            ch.idx.append(off)
        del pending[:n]  # what other threads appended meanwhile stays queued
        self._last_ns = last
        self._chunk_n += n
        self._n_msgs += n
        if len(buf) > self._chunk_size:
            self._finalize()

    def _finalize(self, wait: bool = False) -> None:
        """Hands the chunk in progress (with its message indexes) to the writer thread, which
        compresses and writes it: zstd and the file write release the GIL, so the swarm goes
        on meanwhile. `wait`: return once it is written and flushed to the OS."""
        if self._chunk_n:
            idx = []
            for ch in self._chan_list:
                if ch.idx:
                    idx.append((ch.cid, ch.idx))
                    ch.idx = array("Q")
            job = (self._buf, self._chunk_t0, self._last_ns, idx)
            self._buf = bytearray()
            self._chunk_n = 0
            if self._jobs is None:
                self._write_chunk(job)
            else:
                self._jobs.put(job)
        if wait:
            self._wait_writer()

    def _wait_writer(self) -> None:
        if self._jobs is not None:
            self._jobs.join()
        if self._writer_error is not None:
            err, self._writer_error = self._writer_error, None
            raise OSError(f"recorder: writing {self.path} failed") from err
        self._file.flush()

    def _writer_loop(self) -> None:
        jobs = self._jobs
        assert jobs is not None
        while True:
            job = jobs.get()
            try:
                if job is None:
                    return
                if self._writer_error is None:
                    self._write_chunk(job)
                    if jobs.empty():
                        self._file.flush()  # each chunk reaches the OS as soon as it is done
            except BaseException as exc:  # noqa: BLE001 - reported by the next flush/close
                self._writer_error = exc
            finally:
                jobs.task_done()

    def _write_chunk(self, job: tuple[bytearray, int, int, list[tuple[int, array]]]) -> None:
        """Compresses one chunk and writes it and its message indexes (writer thread)."""
        raw, t0, t1, idx = job
        comp = self._cctx.compress(raw)
        start = self._fpos
        self._put(
            _CHUNK_HEAD.pack(
                _OP_CHUNK, 44 + len(comp), t0, t1, len(raw), zlib.crc32(raw), 4, b"zstd", len(comp)
            )
        )
        self._put(comp)
        chunk_length = self._fpos - start
        mi_start = self._fpos
        offsets: dict[int, int] = {}
        for cid, pairs in idx:
            if not _LITTLE:
                pairs.byteswap()
            offsets[cid] = self._fpos
            self._put(_IDX_HEAD.pack(_OP_MESSAGE_INDEX, 6 + 8 * len(pairs), cid, 8 * len(pairs)))
            self._put(pairs.tobytes())
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=t0,
                message_end_time=t1,
                chunk_start_offset=start,
                chunk_length=chunk_length,
                message_index_offsets=offsets,
                message_index_length=self._fpos - mi_start,
                compression="zstd",
                compressed_size=len(comp),
                uncompressed_size=len(raw),
            )
        )

    def _finish(self) -> None:
        """The end of the file: last chunk, data end, summary section, footer (as mcap's
        Writer.finish writes them)."""
        self._finalize(wait=True)
        if self._jobs is not None:
            self._jobs.put(None)
            self._thread.join()
            self._jobs = None
        self._put(_record(DataEnd(0)))
        summary_start = self._fpos
        sb = RecordBuilder()
        offsets: list[SummaryOffset] = []
        stats = Statistics(
            message_count=self._n_msgs,
            schema_count=len(self._schemas),
            channel_count=len(self._channel_recs),
            attachment_count=len(self._attachment_indexes),
            metadata_count=len(self._metadata_indexes),
            chunk_count=len(self._chunk_indexes),
            message_start_time=self._t_first if self._n_msgs else 0,
            message_end_time=self._last_ns if self._n_msgs else 0,
            channel_message_counts={c.cid: c.seq for c in self._chan_list if c.seq},
        )
        for opcode, group in (
            (Opcode.SCHEMA, self._schemas),
            (Opcode.CHANNEL, self._channel_recs),
            (Opcode.STATISTICS, [stats]),
            (Opcode.CHUNK_INDEX, self._chunk_indexes),
            (Opcode.ATTACHMENT_INDEX, self._attachment_indexes),
            (Opcode.METADATA_INDEX, self._metadata_indexes),
        ):
            g0 = sb.count
            for rec in group:
                rec.write(sb)
            offsets.append(SummaryOffset(opcode, summary_start + g0, sb.count - g0))
        offset_start = summary_start + sb.count
        for o in offsets:
            o.write(sb)
        summary = sb.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, offset_start), crc)
        self._put(summary)
        self._put(_record(Footer(summary_start, offset_start, crc)))
        self._put(_MAGIC)

    def _raw_channel(self, key: str) -> _Chan:
        parts = key.split("/")
        letter = parts[-2] if len(parts) >= 2 and parts[-1].isdigit() else parts[-1]
        if len(parts) >= 2 and parts[-2] == "w":
            letter = "w"
        cls, direction = RAW_KINDS.get(letter, (None, "unknown"))
        name = f"skycell.protocol.{cls.__name__}" if cls else "skycell.protocol.Any"
        if name not in self._schema_ids:
            schema = message_schema(cls) if cls else {"description": "undecoded bytes"}
            self._register_schema(name, json.dumps(schema).encode())
        meta = {"kind": "raw", "key": key, "direction": direction}
        if parts[-1].isdigit():
            meta["agent"] = parts[-1]
        # an observation is sent just before the on_step of the step it belongs to
        return self._register_channel(key, self._schema_ids[name], meta, 1 if letter == "o" else 0)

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

        Queued with its wall time and world index (list.append is atomic, so no lock), and
        written before the next record of any other kind."""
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
        if len(self._pending) >= _MAX_PENDING:  # no step for a long while: write them now
            if self._enter():
                try:
                    self._drain()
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
            self._write(self._chans["/summary"], self._pack64(dict(summary)))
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
                self._drain()
                self._catch_up(self._hub)
                self._flush_telemetry(None)
                if summary is not None:
                    self._write(self._chans["/summary"], self._pack64(dict(summary)))
                reason = "signal" if self._signalled is not None else "closed"
                self._event_nolock("run_end", reason=reason, counts=self.counts)
                self.closed = True  # message() drops from here on
                self._drain()
                self._finish()
                self._file.flush()
                os.fsync(self._file.fileno())
            finally:
                if self._jobs is not None:  # closing after a failure: stop the writer first
                    self._jobs.put(None)
                    self._thread.join(timeout=10)
                    self._jobs = None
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
        self._write(self._ch_events, self._pack64(rec))

    def _reset_metrics(self, n_users: int) -> None:
        self._m_steps = 0
        self._m_bits = 0.0
        self._m_energy = 0.0
        self._m_cov = 0.0
        self._m_load = 0.0
        self._m_deaths = 0
        # steps each user was connected; float64 holds the counts exactly (Jain's sums too)
        self._m_connected = np.zeros(n_users, dtype=np.float64)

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
            for name, kind, now in zip(_COUNTERS, _COUNTER_EVENTS, key, strict=True):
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
                k: _plain(v) if not isinstance(v, float) else v for k, v in summaries[ep].items()
            }
            self._write(self._chans["/episode"], self._pack64({"episode": ep, **figs}))
            self._event_nolock("episode_end", ended=ep, **figs)
            self._episodes_seen += 1

    def _flush_telemetry(self, before: tuple[int, int] | None) -> None:
        if not self._tel:
            return
        done = sorted(k for k in self._tel if before is None or k < before)
        ch = self._chans["/telemetry"]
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
            self._write(ch, self._pack(rec), max(sim, 0))

    def _on_step(self, hub: Any, info: Any) -> None:
        if self._pending:
            self._drain()  # this step's observations (and the last step's actions)
        self._hub = hub
        episode = int(getattr(hub, "episode", 0))
        step = int(info.step)
        self._global += 1
        self._catch_up(hub)
        if self._tel:
            self._flush_telemetry((episode, step))
        serving = info.serving[0]
        if episode != self._episode:
            self._episode, self._step = episode, step
            self._reset_metrics(int(serving.shape[-1]))
            self._prev_alive = None
            self._event_nolock(
                "episode_start", uavs=int(info.pos.shape[1]), users=int(serving.shape[-1])
            )
        self._episode, self._step = episode, step
        # each array once to Python lists: the world record and the metrics share them
        alive = info.alive[0].tolist()
        score = info.score[0].tolist()
        rate = info.rate[0].tolist()
        energy = info.energy[0].tolist()
        energy_used = info.energy_used[0].tolist()
        t = step * self.dt
        self._write(
            self._ch_world,
            self._pack(
                {
                    "episode": episode,
                    "step": step,
                    "t": t,
                    "pos": info.pos[0].tolist(),
                    "alive": alive,
                    "executed": info.executed[0].tolist(),
                    "score": score,
                    "rate": rate,
                    "energy": energy,
                    "energy_used": energy_used,
                    "energy_left": info.energy_left[0].tolist(),
                    "neighbours": info.neighbours[0].tolist(),
                    "user_pos": memoryview(info.user_pos[0].astype("<f4")),
                    "serving": memoryview(serving.astype("<i2")),
                }
            ),
        )
        died_arr = getattr(info, "died", None)
        if died_arr is not None:
            died = died_arr[0].tolist()
        elif self._prev_alive is not None:
            died = [p and not a for p, a in zip(self._prev_alive, alive, strict=True)]
        else:
            died = None
        n_died = died.count(True) if died is not None else 0
        if n_died:
            for j, d in enumerate(died):
                if d:
                    self._event_nolock("death", agent=j, energy_used=energy_used[j])
        self._prev_alive = alive
        if step >= 1:
            self._metrics(info, episode, step, t, alive, score, rate, energy, serving, n_died)
        self._since_flush += 1
        if (
            self._since_flush >= self.flush_steps
            or time.monotonic() - self._last_flush >= self.flush_s
        ):
            self._flush_nolock(wait=False)  # the writer thread flushes when it is done

    def _metrics(self, info, episode, step, t, alive, score, rate, energy, serving, n_died):
        """One /metrics record, from the lists the world record was made of (Python sums
        over U numbers cost less than numpy calls) and the world's own coverage."""
        bits = sum(rate) * self.dt
        energy_j = sum(energy)
        cov = float(info.coverage[0])
        n_alive = alive.count(True)
        live = (
            score if n_alive == len(score) else [s for s, a in zip(score, alive, strict=True) if a]
        )
        s2 = len(live) * sum(map(operator.mul, live, live))  # Jain, exact on integers
        load = sum(live) ** 2 / s2 if s2 > 0 else 0.0
        self._m_steps += 1
        self._m_bits += bits
        self._m_energy += energy_j
        self._m_cov += cov
        self._m_load += load
        self._m_deaths += n_died
        m = self._m_connected
        if m.shape != serving.shape:
            m = self._m_connected = np.zeros(serving.shape, dtype=np.float64)
        np.add(m, serving >= 0, out=m)
        d = m.size * float(m @ m)  # Jain is scale-free: counts, not fractions of steps
        fu = float(m.sum()) ** 2 / d if d > 0 else 0.0
        n = self._m_steps
        rec = {
            "episode": episode,
            "step": step,
            "t": t,
            "coverage_pct": 100.0 * cov,
            "coverage_pct_mean": 100.0 * self._m_cov / n,
            "bits": bits,
            "energy_j": energy_j,
            "ee": bits / energy_j if energy_j > 0 else 0.0,
            "bits_total": self._m_bits,
            "energy_total_j": self._m_energy,
            "ee_total": self._m_bits / self._m_energy if self._m_energy > 0 else 0.0,
            "fairness_users": fu,
            "fairness_load": load,
            "fairness_load_mean": self._m_load / n,
            "alive": n_alive,
            "deaths": self._m_deaths,
        }
        self._write(self._ch_metrics, self._pack64(rec))

    def _flush_nolock(self, wait: bool = True) -> None:
        self._drain()
        self._finalize(wait)
        self._since_flush = 0
        self._last_flush = time.monotonic()
