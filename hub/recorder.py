"""The hub's MCAP recording of a whole run (docs/RECORDING.md has every channel's schema).

One `Recorder` per run, used the same way by the in-process swarm and the Zenoh hub:

    rec = Recorder(path, scenario.to_dict(), {"method": "cmad", "transport": "zenoh"})
    rec.install_signal_handlers()            # SIGTERM/SIGINT close the file properly
    hub = Coordinator(..., on_step=rec.on_step)
    rec.message(key, payload)                # every observation/action the hub sends or gets
    rec.telemetry(ep, step, sender, receiver, payload_bytes, wire_bytes)  # accounting
    rec.telemetry_block(rows)                # many rows at once (a Zenoh agent's report)
    rec.event("join", agent=3, session="...")
    rec.close(summary)                       # idempotent; also run by the signal handler

What goes in: per step the world (`/world`) and its metrics (`/metrics`), per step the
telemetry accounting (`/telemetry`), events (`/events`), per episode the world's own episode
figures (`/episode`), the run's summary (`/summary`), and every observation/action message
byte for byte as the codec made it, each Zenoh key on its own channel (`sc/o/3`, `sc/a/3`, ...).
All messages are msgpack (`MessageEncoding.MessagePack`) with a JSON Schema per channel; chunks
are zstd-compressed. The scenario is the attachment `scenario.json`, the run's identity the
metadata record `skycell.run`.

Where the work is done: the hub's thread only queues. `message()`/`messages()` append an
entry (key, bytes, wall time; a step's batch as one entry with its payloads joined), and
`on_step` copies the world's arrays into one of two sets of per-chunk buffers in shared
memory and queues placeholders for the step's /world and /metrics records (and a marker for
its telemetry rows). Every `flush_steps` steps, `flush_s` seconds or about `chunk_size`
bytes the chunk is handed to the writer: a child process (`python -m skycell.hub.recorder
--writer`) that reads the buffers from shared memory while the hub fills the other set,
builds the chunk's records (world and metrics packed for all its steps at once, fixed-layout
msgpack filled by numpy; Message heads, sequence numbers, log times and indexes as numpy
arrays), compresses, writes and flushes it. A thread would not do: the build is Python and
holds the GIL, and a writer thread taking it in turns with the swarm cost the swarm more than
building in the hub itself (tools/bench_record.py measures what recording costs).
`writer="inline"` builds and writes in the hub's own thread instead.

Crash safety: every chunk handed over is written and flushed by the writer. If the hub is
SIGKILLed, the writer sees its input end, records a `hub_lost` event and finishes the file
(summary section and footer), so nothing handed over is lost; if the writer is killed too
(the whole process group), every chunk written is still readable (tools/mcap_read.py;
`rerun mcap check --recover`). SIGTERM/SIGINT reach the hub, which closes the file; the
writer ignores them and finishes when the hub tells it. A signal arriving in the middle of a
hand-over is acted on once it is done.

The hub knows no learning: nothing here depends on agent/.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import mmap
import operator
import os
import pickle
import platform
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
import traceback
import zlib
from array import array
from collections.abc import Iterable, Mapping
from itertools import chain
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

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX: the pipe keeps its default size
    fcntl = None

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
_MAX_PENDING = 1 << 15  # queued messages: the chunk is finished even without a step
_COUNTERS = ("missed_actions", "stale_actions", "impostor_actions", "duplicate_actions")
_COUNTER_EVENTS = ("missed_action", "stale_action", "impostor_action", "duplicate_action")
PROFILE = "skycell"
# telemetry links (sender, receiver, payload bytes, wire bytes), summed in C
_PAYLOAD, _WIRE = operator.itemgetter(2), operator.itemgetter(3)
# the pending entry that stands for the /telemetry records of the rows queued since the last
# one: (first row, end row, flush the steps before this (episode, step) or all, the (episode,
# step) of the entry's world index)
_TEL = "\0telemetry"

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
        "run_end, hub_lost (written by the writer process when the hub died without closing "
        "the file), and whatever the hub adds. Extra fields depend on the kind.",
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


def _plain(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (set, frozenset, tuple)):
        return list(o)
    return str(o)


# ---------------------------------------------------------------------------------------------

# ---------------------------------------------------------------------------------------------
# Fixed-layout msgpack: the /world and /metrics records of a whole chunk packed at once


def _arr_head(n: int) -> bytes:
    if n < 16:
        return bytes([0x90 | n])
    if n < 1 << 16:
        return b"\xdc" + struct.pack(">H", n)
    return b"\xdd" + struct.pack(">I", n)


def _bin_head(n: int) -> bytes:
    if n < 1 << 8:
        return b"\xc4" + struct.pack(">B", n)
    if n < 1 << 16:
        return b"\xc5" + struct.pack(">H", n)
    return b"\xc6" + struct.pack(">I", n)


# element kind -> msgpack marker, big-endian value dtype (bool: the marker is the value)
_KINDS = {"f4": (0xCA, ">f4"), "f8": (0xCB, ">f8"), "i4": (0xD2, ">i4"), "bool": (0xC2, None)}


class _Layout:
    """A msgpack map whose every record has the same keys, shapes and byte layout: floats as
    float32/float64 (0xca/0xcb), integers as int32 (0xd2), booleans, msgpack bin of a fixed
    size. Any msgpack reader decodes it as the map it is; the writer fills the value bytes of
    many records at once with numpy (big-endian, as msgpack requires) into a copy of the
    template, so packing costs numpy operations per chunk instead of Python per value."""

    def __init__(self, fields: list[tuple[str, str, tuple[int, ...]]]):
        t = bytearray()
        n = len(fields)
        t += bytes([0x80 | n]) if n < 16 else b"\xde" + struct.pack(">H", n)
        self.fields: list[tuple[str, str, Any]] = []
        for name, kind, shape in fields:
            key = name.encode()
            assert len(key) < 32
            t += bytes([0xA0 | len(key)]) + key
            if kind == "bin":  # shape: (bytes,)
                t += _bin_head(shape[0])
                self.fields.append((name, kind, slice(len(t), len(t) + shape[0])))
                t += bytes(shape[0])
                continue
            marker, dt = _KINDS[kind]
            width = np.dtype(dt).itemsize if dt else 0
            offsets: list[int] = []

            def put(
                dims: tuple[int, ...],
                marker: int = marker,
                width: int = width,
                t: bytearray = t,
                offsets: list[int] = offsets,
            ) -> None:
                if not dims:
                    t.append(marker)
                    offsets.append(len(t) if width else len(t) - 1)
                    t.extend(bytes(width))
                    return
                t.extend(_arr_head(dims[0]))
                for _ in range(dims[0]):
                    put(dims[1:])

            put(shape)
            off = np.asarray(offsets, dtype=np.intp)
            cols = (off[:, None] + np.arange(max(width, 1))).ravel()
            self.fields.append((name, kind, cols))
        self.template = np.frombuffer(bytes(t), dtype=np.uint8)
        self.size = len(t)
        cols = [c for _, kind, c in self.fields if kind != "bin"]
        self._cols = np.concatenate(cols) if cols else np.zeros(0, dtype=np.intp)

    def pack(self, values: Mapping[str, np.ndarray]) -> np.ndarray:
        """(n, size) uint8: record i holds values[name][i] of every field."""
        n = len(next(iter(values.values())))
        out = np.empty((n, self.size), dtype=np.uint8)
        out[:] = self.template
        parts = []
        for name, kind, cols in self.fields:
            v = values[name]
            if kind == "bin":
                out[:, cols] = np.ascontiguousarray(v).reshape(n, -1).view(np.uint8)
            elif kind == "bool":
                parts.append(np.add(v.reshape(n, -1), 0xC2, dtype=np.uint8))
            else:
                parts.append(np.asarray(v, dtype=_KINDS[kind][1]).reshape(n, -1).view(np.uint8))
        if parts:  # every fixed-width value in one assignment
            out[:, self._cols] = np.concatenate(parts, axis=1)
        return out


@functools.lru_cache(maxsize=8)
def world_layout(u: int, k: int, n: int) -> _Layout:
    return _Layout(
        [
            ("episode", "i4", ()),
            ("step", "i4", ()),
            ("t", "f8", ()),
            ("pos", "f4", (u, 3)),
            ("alive", "bool", (u,)),
            ("executed", "bool", (u,)),
            ("score", "i4", (u,)),
            ("rate", "f4", (u,)),
            ("energy", "f4", (u,)),
            ("energy_used", "f4", (u,)),
            ("energy_left", "f4", (u,)),
            ("neighbours", "i4", (u, k)),
            ("user_pos", "bin", (8 * n,)),
            ("serving", "bin", (2 * n,)),
        ]
    )


METRICS_LAYOUT = _Layout(
    [
        ("episode", "i4", ()),
        ("step", "i4", ()),
        *(
            (name, "f8", ())
            for name in (
                "t",
                "coverage_pct",
                "coverage_pct_mean",
                "bits",
                "energy_j",
                "ee",
                "bits_total",
                "energy_total_j",
                "ee_total",
                "fairness_users",
                "fairness_load",
                "fairness_load_mean",
            )
        ),
        ("alive", "i4", ()),
        ("deaths", "i4", ()),
    ]
)

# Message record heads of a chunk, packed by numpy: opcode, record length, channel, sequence,
# log time, publish time (31 bytes, little-endian, unaligned)
_HEAD_DT = np.dtype(
    {
        "names": ["op", "len", "ch", "seq", "log", "pub"],
        "formats": ["u1", "<u8", "<u2", "<u4", "<u8", "<u8"],
        "offsets": [0, 1, 9, 11, 15, 23],
        "itemsize": 31,
    }
)


@functools.lru_cache(maxsize=32)
def _splitter(n: int) -> struct.Struct:
    return struct.Struct("31s" * n)


# the StepInfo arrays the recorder keeps per step (run 0 is recorded)
_STEP_ARRAYS = (
    "pos",
    "alive",
    "executed",
    "score",
    "rate",
    "energy",
    "energy_used",
    "energy_left",
    "neighbours",
    "user_pos",
    "serving",
    "died",
    "coverage",
)


class _Chan:
    """One channel: id, topic, and whether its messages belong to the next world record
    (observations). Its sequence numbers are Recorder._seq[cid]."""

    __slots__ = ("ahead", "cid", "topic")

    def __init__(self, cid: int, topic: str, ahead: int):
        self.cid = cid
        self.topic = topic
        self.ahead = ahead


def _record(rec: Any) -> bytes:
    """One MCAP record's bytes (mcap's own serialisation: for the rare records only)."""
    b = RecordBuilder()
    rec.write(b)
    return b.end()


class _MCAPFile:
    """The MCAP file of one run, its records written here rather than by mcap's Writer
    (about 15 us a message in Python). It lives in the writer process (`Recorder`'s default)
    or, with `writer="inline"`, in the hub's own process.

    A chunk arrives as the Recorder's queued entries in call order (topic, bytes or a
    placeholder, wall time, world index; or a batch of (key, bytes) pairs) and the chunk's
    world rows (numpy arrays, one row per step). Its /world and /metrics records are built
    for the whole chunk at once (fixed-layout msgpack filled by numpy, metrics vectorised
    over the chunk's steps), and the Message records' heads, sequence numbers, strictly
    increasing log times and message indexes are numpy arrays: Python work per chunk, not
    per message. The rare records (schemas, channels, metadata, attachment, indexes,
    statistics, footer) are mcap's own classes, so the file is what mcap's Writer would
    write for the same calls. Every chunk is flushed to the OS as soon as it is written."""

    def __init__(
        self,
        path: str | Path,
        identity: Mapping[str, str],
        scenario_json: bytes,
        dt: float,
        level: int = 3,
        steps: int = 0,
    ):
        self.path = Path(path)
        self.dt = float(dt)
        self.steps = int(steps)  # steps per episode (0: unknown)
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed in finish()
        self._fpos = 0
        self._cctx = zstandard.ZstdCompressor(level=level)
        self._buf = bytearray()  # schema/channel records for the next chunk
        self._n_msgs = 0
        self._t_first = 0
        self._schemas: list[Schema] = []
        self._schema_ids: dict[str, int] = {}
        self._channel_recs: list[Channel] = []
        self._chans: dict[str, _Chan] = {}  # topic -> channel
        self._cid_of: dict[str, int] = {}
        self._chan_list: list[_Chan] = []
        self._one_cid: list[np.ndarray] = [np.zeros(1, dtype=np.int64)]  # cid -> [cid]
        self._batch_cids: dict[tuple[str, ...], np.ndarray] = {}  # a batch's keys -> cids
        self._seq = np.zeros(1, dtype=np.int64)  # next sequence number per channel id
        self._ahead = np.zeros(1, dtype=np.int64)
        self._chunk_indexes: list[ChunkIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._last_world = -1  # the last world index seen (for a record of the writer's own)
        self._last_ep_step = (-1, 0)  # and its (episode, step)
        self._slots: list[list[np.ndarray]] = []
        # telemetry rows grouped by (episode, step) until their step is over
        self._tel: dict[tuple[int, int], list[list[int]]] = {}
        self._pack = msgpack.Packer(use_single_float=True, default=_plain).pack
        self._put(_MAGIC)
        self._put(_record(Header(PROFILE, f"skycell-recorder/{RECORDING_VERSION}")))
        for name, schema in SCHEMAS.items():
            self._register_schema(name, json.dumps(schema).encode())
        for topic, schema_name in CHANNELS.items():
            self._register_channel(topic, self._schema_ids[schema_name], {"kind": "hub"}, 0)
        self._cid_world = self._cid_of["/world"]
        self._cid_metrics = self._cid_of["/metrics"]
        rec = _record(Metadata(name="skycell.run", metadata=dict(identity)))
        self._metadata_indexes.append(
            MetadataIndex(offset=self._fpos, length=len(rec), name="skycell.run")
        )
        self._put(rec)
        now = time.time_ns()
        rec = _record(Attachment(now, now, "scenario.json", "application/json", scenario_json))
        self._attachment_indexes.append(
            AttachmentIndex(
                offset=self._fpos,
                length=len(rec),
                log_time=now,
                create_time=now,
                data_size=len(scenario_json),
                name="scenario.json",
                media_type="application/json",
            )
        )
        self._put(rec)
        self._last_ns = now
        # metrics' running state across chunks (steps, bits, energy, coverage, load sums)
        self._m_episode = -1
        self._m_state = np.zeros(5)
        self._m_deaths = 0
        self._m_connected = np.zeros(0, dtype=np.int64)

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
        self._cid_of[topic] = cid
        self._seq = np.append(self._seq, 0)
        self._ahead = np.append(self._ahead, ahead)
        self._one_cid.append(np.array([cid], dtype=np.int64))
        return ch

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

    def counts(self) -> dict[str, int]:
        """Messages written per topic."""
        return {c.topic: int(self._seq[c.cid]) for c in self._chan_list if self._seq[c.cid]}

    def arena(self, fields: list[tuple[str, tuple[int, ...]]], buf: Any) -> list[list[np.ndarray]]:
        """The world buffers of the Recorder's two slots as arrays over `buf` (shared
        memory, or the hub's own), in `fields` order: (dtype, shape) each."""
        self._slots = _slot_views(fields, buf)
        return self._slots

    def write_chunk(self, job: tuple[list, tuple | None]) -> None:
        """Builds, compresses and writes one chunk and its message indexes."""
        items, world, tel = job
        if world is not None:  # (slot, rows) of the arena
            slot, k = world
            *bufs, ep, step = (b[:k] for b in self._slots[slot])
            world = (bufs, ep, step)
        raw, t0, t1, idx = self._build_chunk(items, world, tel)
        if not raw:  # nothing to write (telemetry of a step still in progress)
            return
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
            offsets[cid] = self._fpos
            self._put(_IDX_HEAD.pack(_OP_MESSAGE_INDEX, 6 + len(pairs), cid, len(pairs)) + pairs)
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
        self._file.flush()  # each chunk reaches the OS as soon as it is written

    def _telemetry(
        self, rows: np.ndarray, before: tuple[int, int] | None, ref: tuple[int, int], g: int
    ) -> list[tuple[bytes, int]]:
        """A _TEL entry: its rows grouped by (episode, step), then a /telemetry record (and
        its world index) for every step before `before` (None: all). `ref` is the (episode,
        step) of world index `g`: a record's world index counts back from it (episodes are
        `steps` + 1 records long), so rows reported late, even from an earlier episode, get
        the publish time of their own step."""
        tel = self._tel
        if len(rows):
            got = rows.tolist()
            if (rows[:, :2] == rows[0, :2]).all():  # the usual: all of one step
                tel.setdefault((got[0][0], got[0][1]), []).extend(r[2:] for r in got)
            else:
                for r in got:
                    tel.setdefault((r[0], r[1]), []).append(r[2:])
        done = [k for k in tel if before is None or k < before]
        done.sort()
        out = []
        per = self.steps + 1 if self.steps > 0 else 0
        for ep, st in done:
            links = tel.pop((ep, st))
            rec = {
                "episode": ep,
                "step": st,
                "links": links,
                "messages": len(links),
                "payload_bits": 8 * sum(map(_PAYLOAD, links)),
                "wire_bits": 8 * sum(map(_WIRE, links)),
            }
            back = ref[1] - st + (ref[0] - ep) * per if per or ep == ref[0] else 0
            out.append((self._pack(rec), min(max(g - back, 0), g)))
        return out

    def _build_chunk(
        self,
        items: list[tuple[str | None, Any, int, int]],
        world: tuple | None,
        tel: np.ndarray | None = None,
    ) -> tuple[bytes, int, int, list[tuple[int, bytes]]]:
        """The chunk's records as (records, first and last log time, message indexes)."""
        # per entry: its channel ids (a batch's from a cache keyed by its keys: the hub's
        # step sends the same keys every time), its payloads, wall time and world index
        get, batch_cids, one = self._cid_of.get, self._batch_cids, self._one_cid
        cids: list[np.ndarray] = []
        payloads: list[Any] = []
        counts: list[int] = []
        e_time: list[int] = []
        e_world: list[int] = []
        for key, data, t_, g_ in items:
            if key == _TEL:  # telemetry: 0, 1 or more /telemetry records
                start, end, before, ref = data
                rows = tel[start:end] if tel is not None else np.zeros((0, 6), np.int64)
                for packed, gw in self._telemetry(rows, before, ref, g_):
                    cids.append(one[self._cid_of["/telemetry"]])
                    payloads.append(packed)
                    counts.append(1)
                    e_time.append(t_)
                    e_world.append(gw)
                continue
            e_time.append(t_)
            e_world.append(g_)
            if key is None:  # a batch from Recorder.messages(): keys, joined payloads, lengths
                ks, blob, lens_b = data
                ends = np.cumsum(np.frombuffer(lens_b, dtype=np.uint32)).tolist()
                mv = memoryview(blob)
                ps = [mv[a:b] for a, b in zip([0, *ends[:-1]], ends, strict=True)]
                c = batch_cids.get(ks)
                if c is None:
                    if len(batch_cids) > 256:
                        batch_cids.clear()
                    c = batch_cids[ks] = np.array(
                        [get(k) or self._raw_channel(k).cid for k in ks], dtype=np.int64
                    )
                cids.append(c)
                payloads += ps
                counts.append(len(ps))
            else:
                c = get(key)
                cids.append(one[c if c is not None else self._raw_channel(key).cid])
                payloads.append(data)
                counts.append(1)
        n = len(payloads)
        if not n:
            return b"", 0, 0, []
        cid = np.concatenate(cids)
        reps = np.frombuffer(array("q", counts), dtype=np.int64)
        if world is not None:
            self._hub_records(cid, payloads, world)
        lens = np.fromiter(map(len, payloads), dtype=np.int64, count=n)
        # publish time: the world record the message belongs to (observations: the next one)
        worlds = np.frombuffer(array("q", e_world), dtype=np.int64)
        self._last_world = max(self._last_world, int(worlds.max()))
        g = np.repeat(worlds, reps) + self._ahead[cid]
        pub = np.rint(np.maximum(g, 0) * self.dt * 1e9).astype(np.uint64)
        # log time: wall clock, made strictly increasing in file order
        ar = np.arange(n, dtype=np.int64)
        times = np.frombuffer(array("q", e_time), dtype=np.int64)
        log = np.repeat(times, reps) - ar
        log[0] = max(log[0], self._last_ns + 1)
        np.maximum.accumulate(log, out=log)
        log += ar
        # sequence numbers per channel
        counts_c = np.bincount(cid, minlength=len(self._seq))
        order = np.argsort(cid, kind="stable")
        starts = np.cumsum(counts_c) - counts_c
        seq = np.empty(n, dtype=np.int64)
        csorted = cid[order]
        seq[order] = self._seq[csorted] + (ar - starts[csorted])
        self._seq += counts_c
        head = np.empty(n, dtype=_HEAD_DT)
        head["op"] = _OP_MESSAGE
        head["len"] = lens + 22
        head["ch"] = cid
        head["seq"] = seq
        head["log"] = log
        head["pub"] = pub
        prefix = bytes(self._buf)  # schemas and channels first
        self._buf = bytearray()
        parts: list[Any] = [None] * (2 * n + 1)
        parts[0] = prefix
        parts[1::2] = _splitter(n).unpack(head.tobytes())
        parts[2::2] = payloads
        raw = b"".join(parts)
        off = np.empty(n, dtype=np.int64)
        off[0] = len(prefix)
        np.cumsum(lens[:-1] + 31, out=off[1:])
        off[1:] += len(prefix)
        pairs = np.empty((n, 2), dtype="<u8")
        pairs[:, 0] = log[order]
        pairs[:, 1] = off[order]
        flat = pairs.tobytes()
        idx = [
            (c, flat[16 * int(starts[c]) : 16 * int(starts[c] + counts_c[c])])
            for c in np.flatnonzero(counts_c).tolist()
        ]
        t0, t1 = int(log[0]), int(log[-1])
        if self._n_msgs == 0:
            self._t_first = t0
        self._n_msgs += n
        self._last_ns = t1
        return raw, t0, t1, idx

    def _hub_records(self, cid: np.ndarray, payloads: list[Any], world: tuple) -> None:
        """The /world and /metrics records of the chunk's steps, in place of their
        placeholders in `payloads`."""
        bufs, ep, step = world
        k = len(ep)
        self._last_ep_step = (int(ep[-1]), int(step[-1]))
        (pos, alive, exe, score, rate, en, used, left, nb, up, srv, died, cov) = (
            b[:, 0] for b in bufs
        )
        t = step * self.dt
        layout = world_layout(pos.shape[1], nb.shape[-1], srv.shape[-1])
        packed = layout.pack(
            {
                "episode": ep,
                "step": step,
                "t": t,
                "pos": pos,
                "alive": alive,
                "executed": exe,
                "score": score,
                "rate": rate,
                "energy": en,
                "energy_used": used,
                "energy_left": left,
                "neighbours": nb,
                "user_pos": up,
                "serving": srv,
            }
        )
        where = np.flatnonzero(cid == self._cid_world).tolist()
        assert len(where) == k, (len(where), k)
        size = layout.size
        mv = memoryview(packed.reshape(-1))
        for r, p in enumerate(where):
            payloads[p] = mv[r * size : (r + 1) * size]
        # metrics of the steps >= 1, vectorised over each episode's run of rows (a step 0,
        # the reset snapshot, can only open a run)
        live = score * alive
        n_alive = np.count_nonzero(alive, axis=1)
        s1 = live.sum(axis=1)
        s2 = n_alive * np.einsum("ij,ij->i", live, live)  # Jain over alive UAVs, exact ints
        per = np.empty((k, 4))  # bits, energy, coverage, load of each step
        np.multiply(rate.sum(axis=1), self.dt, out=per[:, 0])
        en.sum(axis=1, out=per[:, 1])
        per[:, 2] = cov
        np.divide(s1 * s1, s2, out=per[:, 3], where=s2 > 0)
        per[:, 3][s2 <= 0] = 0.0
        n_died = np.count_nonzero(died, axis=1)
        n_users = srv.shape[-1]
        blocks: list[tuple[slice, np.ndarray, np.ndarray, np.ndarray]] = []
        bounds = [0, *(np.flatnonzero(ep[1:] != ep[:-1]) + 1).tolist(), k]
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            e = int(ep[a])
            if e != self._m_episode:
                self._m_episode = e
                self._m_state = np.zeros(5)
                self._m_deaths = 0
                self._m_connected = np.zeros(n_users, dtype=np.int64)
            if step[a] == 0:
                a += 1
            if a >= b:
                continue
            sl = slice(a, b)
            st = self._m_state
            cum = np.empty((b - a, 5))
            cum[:, 0] = np.arange(st[0] + 1, st[0] + 1 + (b - a))
            np.cumsum(per[sl], axis=0, out=cum[:, 1:])
            cum[:, 1:] += st[1:]
            self._m_state = cum[-1].copy()
            deaths = np.cumsum(n_died[sl]) + self._m_deaths
            self._m_deaths = int(deaths[-1])
            # steps each user was connected (integers: Jain's sums are exact)
            conn = np.cumsum(srv[sl] >= 0, axis=0, dtype=np.int64)
            conn += self._m_connected
            self._m_connected = conn[-1].copy()
            q = (n_users * np.einsum("ij,ij->i", conn, conn)).astype(np.float64)
            c1 = conn.sum(axis=1).astype(np.float64)
            fu = np.divide(c1 * c1, q, out=np.zeros(b - a), where=q > 0)
            blocks.append((sl, cum, deaths, fu))
        where = np.flatnonzero(cid == self._cid_metrics).tolist()
        if not blocks:
            assert not where
            return
        sl_idx = np.concatenate([np.arange(x[0].start, x[0].stop) for x in blocks])
        cum = np.concatenate([x[1] for x in blocks])
        per = per[sl_idx]
        bits, energy_j, total_bits, total_j = per[:, 0], per[:, 1], cum[:, 1], cum[:, 2]
        m = len(sl_idx)
        metrics = METRICS_LAYOUT.pack(
            {
                "episode": ep[sl_idx],
                "step": step[sl_idx],
                "t": t[sl_idx],
                "coverage_pct": 100.0 * per[:, 2],
                "coverage_pct_mean": 100.0 * cum[:, 3] / cum[:, 0],
                "bits": bits,
                "energy_j": energy_j,
                "ee": np.divide(bits, energy_j, out=np.zeros(m), where=energy_j > 0),
                "bits_total": total_bits,
                "energy_total_j": total_j,
                "ee_total": np.divide(total_bits, total_j, out=np.zeros(m), where=total_j > 0),
                "fairness_users": np.concatenate([x[3] for x in blocks]),
                "fairness_load": per[:, 3],
                "fairness_load_mean": cum[:, 4] / cum[:, 0],
                "alive": n_alive[sl_idx],
                "deaths": np.concatenate([x[2] for x in blocks]),
            }
        )
        assert len(where) == m, (len(where), m)
        size = METRICS_LAYOUT.size
        mv = memoryview(metrics.reshape(-1))
        for r, p in enumerate(where):
            payloads[p] = mv[r * size : (r + 1) * size]

    def event(self, kind: str, **fields: Any) -> None:
        """An event of the writer's own (the hub never saw it), as a chunk of its own."""
        episode, step = self._last_ep_step
        rec = {"kind": kind, "episode": episode, "step": step, "wall_time": time.time(), **fields}
        data = msgpack.packb(rec, default=_plain)
        entry = ("/events", data, time.time_ns(), max(self._last_world, 0))
        self.write_chunk(([entry], None, None))

    def finish(self) -> None:
        """The end of the file: data end, summary section, footer (as mcap's Writer.finish
        writes them), then flushed, synced and closed."""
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
            channel_message_counts={
                c.cid: int(self._seq[c.cid]) for c in self._chan_list if self._seq[c.cid]
            },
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
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()

    def abandon(self) -> None:
        """Closed as it is (no footer): what was written stays readable up to its last chunk."""
        if not self._file.closed:
            self._file.close()


# ---------------------------------------------------------------------------------------------
# Where the hub's chunks go: a writer process (the default) or the hub's own process


def _slot_views(fields: list[tuple[str, tuple[int, ...]]], buf: Any) -> list[list[np.ndarray]]:
    """Two slots of arrays (dtype, shape) laid out one after another over `buf`."""
    out, off = [], 0
    for _ in range(2):
        views = []
        for dt, shape in fields:
            a = np.ndarray(shape, dtype=dt, buffer=buf, offset=off)
            views.append(a)
            off += (a.nbytes + 63) // 64 * 64
        out.append(views)
    return out


def _arena_size(fields: list[tuple[str, tuple[int, ...]]]) -> int:
    one = sum((np.dtype(dt).itemsize * math.prod(shape) + 63) // 64 * 64 for dt, shape in fields)
    return 2 * one


def _frame(obj: Any) -> bytes:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    return struct.pack("<Q", len(data)) + data


def _read_frame(f: Any) -> Any:
    """The next pickled frame from the binary stream `f`; None at its end (or a frame cut off
    by a writer that was killed)."""
    head = f.read(8)
    if len(head) < 8:
        return None
    (n,) = struct.unpack("<Q", head)
    data = f.read(n)
    if len(data) < n:
        return None
    return pickle.loads(data)


class _InlineSink:
    """The file written in the hub's own thread, each chunk as it is handed over."""

    def __init__(self, init: dict[str, Any]):
        self.file = _MCAPFile(**init)

    def arena(self, fields: list[tuple[str, tuple[int, ...]]]) -> list[list[np.ndarray]]:
        return self.file.arena(fields, bytearray(_arena_size(fields)))

    def wait_free(self, slot: int) -> None:
        pass

    def send(self, job: tuple) -> None:
        self.file.write_chunk(job)

    def sync(self) -> None:
        pass

    def counts(self) -> dict[str, int]:
        return self.file.counts()

    def finish(self) -> float:
        self.file.finish()
        return 0.0  # its work was the hub's own, inside the recorder's calls

    def abandon(self) -> None:
        self.file.abandon()


class _ProcessSink:
    """The file written by a child process (`python -m skycell.hub.recorder --writer`):
    building, compressing and writing a chunk then cost the hub nothing but pickling it onto
    a pipe, and take no GIL from the swarm. The child ignores SIGINT and SIGTERM (the hub
    closes it), and if the hub dies without closing it (SIGKILL), it sees its input end,
    records a `hub_lost` event and finishes the file: every chunk the hub had handed over is
    in it. Killed itself, it leaves a file readable up to its last chunk."""

    def __init__(self, init: dict[str, Any]):
        self.path = init["path"]
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "skycell.hub.recorder", "--writer"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            close_fds=True,
        )
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self._w, self._r = self.proc.stdin, self.proc.stdout
        if hasattr(fcntl, "F_SETPIPE_SZ"):  # Linux
            try:  # a chunk's worth in one write, where the kernel allows it
                fcntl.fcntl(self._w.fileno(), fcntl.F_SETPIPE_SZ, 1 << 20)
            except OSError:
                pass
        self._put(init)
        self._busy_slots: set[int] = set()
        self._mem: Any = None

    def arena(self, fields: list[tuple[str, tuple[int, ...]]]) -> list[list[np.ndarray]]:
        """The two slots in shared memory: a file in /dev/shm (else the temp directory) that
        both processes map, removed once the writer has mapped it."""
        self.wait_free(0)
        self.wait_free(1)
        size = _arena_size(fields)
        shm = "/dev/shm" if os.path.isdir("/dev/shm") else None
        fd, name = tempfile.mkstemp(prefix="skycell-recorder-", dir=shm)
        try:
            os.ftruncate(fd, size)
            mem = mmap.mmap(fd, size)
        finally:
            os.close(fd)
        mem.write(bytes(size))  # every page in place now, not on a step's first touch
        try:
            self._ask("arena", name, fields)
        finally:
            os.unlink(name)
        self._mem = mem  # the previous arena is unmapped once nothing refers to it
        return _slot_views(fields, mem)

    def wait_free(self, slot: int) -> None:
        """Until the writer is done with `slot` (its chunk built): normally at once."""
        while slot in self._busy_slots:
            self._reply()

    def _reply(self) -> Any:
        """The writer's next frame; a slot it has finished with is noted as free."""
        reply = _read_frame(self._r)
        if reply is None:
            raise OSError(f"recorder: the writer of {self.path} is gone ({self._status()})")
        if reply[0] == "free":
            self._busy_slots.discard(reply[1])
        return reply

    def _put(self, obj: Any) -> None:
        try:
            self._w.write(_frame(obj))
            self._w.flush()
        except (BrokenPipeError, OSError) as exc:
            gone = f"recorder: the writer of {self.path} is gone ({self._status()})"
            raise OSError(gone) from exc

    def _status(self) -> str:
        rc = self.proc.poll()
        return "still running" if rc is None else f"exit status {rc}"

    def _ask(self, kind: str, *args: Any) -> Any:
        self._put((kind, *args))
        reply = self._reply()
        while reply[0] == "free":
            reply = self._reply()
        if reply[0] == "error":
            raise OSError(f"recorder: writing {self.path} failed:\n{reply[1]}")
        return reply[1]

    def send(self, job: tuple) -> None:
        if job[1] is not None:
            self._busy_slots.add(job[1][0])
        self._put(("chunk", job))

    def sync(self) -> None:
        self._ask("sync")

    def counts(self) -> dict[str, int]:
        return self._ask("counts")

    def finish(self) -> float:
        """Finish the file; the writer's CPU seconds (start-up aside)."""
        try:
            return float(self._ask("finish"))
        finally:
            self._close()

    def abandon(self) -> None:
        """Stop without a footer (closing after a failure): the writer is told nothing more
        and its input is closed, so it finishes what it was sent."""
        self._close()

    def _close(self) -> None:
        for f in (self._w, self._r):
            try:
                f.close()
            except OSError:
                pass
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def _writer_main() -> int:
    """The writer process: frames from stdin (the file's init, then chunks and requests),
    replies on stdout."""
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.SIG_IGN)
    rin, out = sys.stdin.buffer, sys.stdout.buffer
    init = _read_frame(rin)
    if init is None:
        return 1
    f = _MCAPFile(**init)
    error: str | None = None
    cpu0 = time.process_time()  # the writer's own work, its start-up (imports) left out

    def reply(obj: Any) -> None:
        out.write(_frame(obj))
        out.flush()

    while True:
        msg = _read_frame(rin)
        if msg is None:  # the hub is gone without closing the file: finish what it sent
            try:
                f.event("hub_lost", detail="the hub stopped without closing the recording")
                f.finish()
            except Exception:  # noqa: BLE001 - nobody left to tell
                f.abandon()
                return 1
            return 0
        kind = msg[0]
        if kind == "chunk":
            if error is None:
                try:
                    f.write_chunk(msg[1])
                except Exception:  # noqa: BLE001 - reported at the next request
                    error = traceback.format_exc()
            if msg[1][1] is not None:
                reply(("free", msg[1][1][0]))
        elif kind == "arena":
            _, name, fields = msg
            with open(name, "r+b") as fh:
                mem = mmap.mmap(fh.fileno(), _arena_size(fields))
            f.arena(fields, mem)
            reply(("ok", None))
        elif kind == "sync":
            reply(("ok", None) if error is None else ("error", error))
        elif kind == "counts":
            reply(("ok", f.counts()))
        elif kind == "finish":
            if error is None:
                try:
                    f.finish()
                except Exception:  # noqa: BLE001 - reported
                    error = traceback.format_exc()
            else:
                f.abandon()
            reply(("ok", time.process_time() - cpu0) if error is None else ("error", error))
            return 0


class Recorder:
    """Records one run to `path` (see the module docstring for the calls and what they add).

    The hub's side of the recording: every message of the chunk in progress, raw or the
    hub's own, is one entry (topic, bytes, wall time, world index) of a list in call order
    (a step's batch of messages is one entry); per step the world's arrays are copied into
    per-chunk numpy buffers and a placeholder entry stands for the step's /world and
    /metrics records. A finished chunk is handed to the file's writer (`_MCAPFile`), in a
    process of its own by default (`writer="process"`) or in this thread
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
        level: int = 3,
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
        self.closed = False
        self.writer_cpu_s = 0.0  # the writer process's CPU, known once closed
        self._chunk_size = int(chunk_size)
        # the chunk in progress: (topic, bytes or None, wall time ns, world index), call order
        self._pending: list[tuple[str | None, Any, int, int]] = []
        self._pack64 = msgpack.Packer(default=_plain).pack
        self._pack = msgpack.Packer(use_single_float=True, default=_plain).pack
        self._key_sets: dict[tuple[str, ...], tuple[str, ...]] = {}
        ident = run_identity(self.scenario, **dict(metadata or {}))
        self.identity = ident
        init = {
            "path": str(self.path),
            "identity": ident,
            "scenario_json": json.dumps(self.scenario, indent=1, default=_plain).encode(),
            "dt": self.dt,
            "level": int(level),
            "steps": self.steps_per_episode,
        }
        self._sink: _InlineSink | _ProcessSink = (
            _ProcessSink(init) if writer == "process" else _InlineSink(init)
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
        self._bufs: list[np.ndarray] = []
        self._slots: list[list[np.ndarray]] = []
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
        if len(self._pending) >= _MAX_PENDING:  # no step for a long while: write them now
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
        if len(self._pending) >= _MAX_PENDING:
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
            done = False
            try:
                self._catch_up(self._hub)
                self._tel_mark(None)
                if summary is not None:
                    self._write("/summary", self._pack64(dict(summary)))
                reason = "signal" if self._signalled is not None else "closed"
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
            self._write("/episode", self._pack64({"episode": ep, **figs}))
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
                    _TEL,
                    (self._tel_taken, n, before, before or (self._episode, self._step)),
                    time.time_ns(),
                    self._global,
                )
            )
            self._tel_taken = n

    def _alloc(self, info: Any) -> None:
        """Per-chunk buffers for the StepInfo arrays (the chunk in progress is finished first
        when their shapes change)."""
        sig = tuple(
            (getattr(info, a).shape, getattr(info, a).dtype)
            if getattr(info, a, None) is not None
            else None
            for a in _STEP_ARRAYS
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
        for a in _STEP_ARRAYS:
            v = getattr(info, a, None)
            if v is None:  # died: from alive
                v = info.alive
            # user positions and serving UAVs as the world record holds them (cast on copy)
            dtype = {"user_pos": "<f4", "serving": "<i2"}.get(a, v.dtype.str)
            fields.append((np.dtype(dtype).str, (cap, *v.shape)))
        fields += [("<i8", (cap,)), ("<i8", (cap,))]  # episode, step
        self._slots = self._sink.arena(fields)
        self._slot = 0
        self._use_slot(0)

    def _use_slot(self, slot: int) -> None:
        """Fill the world buffers of `slot` (two sets: the writer reads one while the hub
        fills the other)."""
        self._slot = slot
        self._sink.wait_free(slot)
        *self._bufs, self._b_ep, self._b_step = self._slots[slot]

    def _on_step(self, hub: Any, info: Any) -> None:
        self._hub = hub
        episode = int(getattr(hub, "episode", 0))
        step = int(info.step)
        self._global += 1
        self._catch_up(hub)
        self._tel_mark((episode, step))
        if episode != self._episode:
            self._episode, self._step = episode, step
            self._alloc(info)
            self._prev_alive = None
            self._event_nolock(
                "episode_start", uavs=int(info.pos.shape[1]), users=int(info.serving.shape[-1])
            )
        self._step = step
        i = self._rows
        (b_pos, b_alive, b_exe, b_score, b_rate, b_en, b_used, b_left, b_nb, b_up, b_srv, b_died,
         b_cov) = self._bufs  # fmt: skip
        b_pos[i] = info.pos
        b_alive[i] = info.alive
        b_exe[i] = info.executed
        b_score[i] = info.score
        b_rate[i] = info.rate
        b_en[i] = info.energy
        b_used[i] = info.energy_used
        b_left[i] = info.energy_left
        b_nb[i] = info.neighbours
        b_up[i] = info.user_pos
        b_srv[i] = info.serving
        b_cov[i] = info.coverage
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
        pending.append(("/world", None, t, g))
        died = b_died[i, 0]
        if np.count_nonzero(died):
            used = b_used[i, 0]
            for j in np.flatnonzero(died).tolist():
                self._event_nolock("death", agent=j, energy_used=float(used[j]))
        if step >= 1:
            pending.append(("/metrics", None, t, g))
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


if __name__ == "__main__" and sys.argv[1:] == ["--writer"]:
    sys.exit(_writer_main())
