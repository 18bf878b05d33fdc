"""The MCAP file of one run, written through the `mcap` library's Writer.

It lives in the writer process (hub/recording/sinks.py, the default) or, with
`writer="inline"`, in the hub's own thread. A chunk arrives as the Recorder's queued entries in
call order (topic, bytes or a placeholder, wall time, world index; or a batch of (key, bytes)
pairs), the chunk's world rows (numpy arrays in shared memory, one row per step) and its
telemetry rows. The payloads of the hub's own channels are built for the whole chunk at once
(hub/recording/records.py, hub/recording/viz.py); each run of protocol messages within one
step becomes one /protocol bundle (the library costs about 6 us of Python per message, and a
step has 16 of them: docs/RECORDING.md); sequence numbers and strictly increasing log
times are numpy arrays; then every message goes to `mcap.writer.Writer.add_message` and the
chunk is closed and flushed (`Writer.flush`), so each hand-over is one zstd chunk on disk with
its message indexes and CRC, written by the library. Why the library: schemas, channels,
chunks, indexes, statistics, summary and footer are then mcap's own code, kept right by its
maintainers (docs/BENCHMARKS.md measures what it costs; the writer runs on its own core).
"""

from __future__ import annotations

import json
import os
import time
from array import array
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from skycell.hub.recording import viz
from skycell.hub.recording.identity import plain
from skycell.hub.recording.layout import STEP_ARRAYS
from skycell.hub.recording.records import (
    RUNNING_ARRAYS,
    TelemetryGroups,
    metrics_payloads,
    world_payloads,
)
from skycell.protocol.messages import Observation
from skycell.protocol.recording import (
    CHANNELS,
    EVENTS,
    IDENTITY_CRC,
    METADATA_NAME,
    METRICS,
    PROFILE,
    PROTOCOL,
    RECORDING_VERSION,
    SCENARIO_ATTACHMENT,
    SCHEMAS,
    TELEMETRY,
    VIZ_POSES,
    VIZ_UAVS,
    VIZ_USERS,
    WORLD,
    identity_crc,
    raw_kind,
)

# the pending entry that stands for the /telemetry records of the rows queued since the last
# one: (first row, end row, flush the steps before this (episode, step) or all, the (episode,
# step) of the entry's world index)
TEL = "\0telemetry"
# a chunk is closed by the Recorder's hand-over (Writer.flush), never by the library's size
_NEVER = 1 << 40


def slot_views(fields: list[tuple[str, str, tuple[int, ...]]], buf: Any) -> list[dict]:
    """Two slots of named arrays (name, dtype, shape) laid out one after another over `buf`."""
    out, off = [], 0
    for _ in range(2):
        views = {}
        for name, dt, shape in fields:
            a = np.ndarray(shape, dtype=dt, buffer=buf, offset=off)
            views[name] = a
            off += (a.nbytes + 63) // 64 * 64
        out.append(views)
    return out


def arena_size(fields: list[tuple[str, str, tuple[int, ...]]]) -> int:
    one = sum(
        (np.dtype(dt).itemsize * int(np.prod(shape)) + 63) // 64 * 64 for _, dt, shape in fields
    )
    return 2 * one


class RunFile:
    """One run's MCAP file (see the module docstring)."""

    def __init__(
        self,
        path: str | Path,
        identity: Mapping[str, str],
        scenario_json: bytes,
        dt: float,
        steps: int = 0,
    ):
        self.path = Path(path)
        self.dt = float(dt)
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed in finish()
        # every CRC the format has: each chunk's and attachment's (on by default), the data
        # section's in the DataEnd record (off by default), the summary's in the footer
        self._w = Writer(
            self._file, chunk_size=_NEVER, compression=CompressionType.ZSTD, enable_data_crcs=True
        )
        self._w.start(PROFILE, f"skycell-recorder/{RECORDING_VERSION}")
        self._schema_ids: dict[str, int] = {}
        self._cid_of: dict[str, int] = {}
        self._topic_of: list[str] = [""]
        self._seq = np.zeros(1, dtype=np.int64)  # next sequence number per channel id
        self._ahead_of: dict[tuple[str, ...], np.ndarray] = {}  # a bundle's keys -> aheads
        self._raw_counts: dict[str, int] = {}  # protocol messages bundled, per key
        for name, schema in SCHEMAS.items():
            self._schema(name, SchemaEncoding.JSONSchema, json.dumps(schema).encode())
        for topic, name in CHANNELS.items():
            self._channel(topic, name, MessageEncoding.MessagePack, {"kind": "hub"})
        for topic, (name, fds) in viz.schemas().items():
            self._schema(name, SchemaEncoding.Protobuf, fds)
            self._channel(topic, name, MessageEncoding.Protobuf, {"kind": "viz"})
        c = self._cid_of
        self._world_cids = np.array([c[WORLD], c[VIZ_USERS], c[VIZ_UAVS], c[VIZ_POSES]])
        self._viz = viz.VizBuilder()
        meta = dict(identity)
        meta[IDENTITY_CRC] = identity_crc(meta)  # a metadata record has no CRC of its own
        self._w.add_metadata(METADATA_NAME, meta)
        now = time.time_ns()
        self._w.add_attachment(now, now, SCENARIO_ATTACHMENT, "application/json", scenario_json)
        self._w.flush()  # header, identity and scenario are on disk before the first step
        self._last_ns = now
        self._last_world = -1  # the last world index seen (for a record of the writer's own)
        self._last_ep_step = (-1, 0)  # and its (episode, step)
        self._slots: list[dict] = []
        self._tel = TelemetryGroups(steps, msgpack.Packer(default=plain).pack)
        self._pack64 = msgpack.Packer(default=plain).pack

    def _schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = self._schema_ids[name] = self._w.register_schema(name, encoding, data)
        return sid

    def _channel(self, topic: str, schema: str, enc: str, meta: dict[str, str]) -> int:
        cid = self._w.register_channel(topic, enc, self._schema_ids[schema], meta)
        self._cid_of[topic] = cid
        self._topic_of.append(topic)
        assert len(self._topic_of) == cid + 1, "mcap numbers channels from 1 in order"
        self._seq = np.append(self._seq, 0)
        return cid

    def _aheads(self, ks: tuple[str, ...]) -> np.ndarray:
        """Steps ahead of its bundle's world record at which each key's message belongs in
        sim time: an observation is sent just before the on_step of the step it is for."""
        a = self._ahead_of.get(ks)
        if a is None:
            if len(self._ahead_of) > 256:
                self._ahead_of.clear()
            a = self._ahead_of[ks] = np.array(
                [1 if raw_kind(k)[0] is Observation else 0 for k in ks], dtype=np.int64
            )
        return a

    def _bundle(self, parts: list, g: int) -> bytes:
        """One /protocol record (skycell.ProtocolBundle) of the raw entries in `parts`: each
        (keys, joined bytes, little-endian uint32 lengths, wall time ns)."""
        ks: tuple[str, ...] = ()
        log = []
        for k, _, _, t in parts:
            ks += k
            log += [t] * len(k)
        raw = self._raw_counts
        for k in ks:
            raw[k] = raw.get(k, 0) + 1
        pub = np.rint((g + self._aheads(ks)).clip(0) * (self.dt * 1e9)).astype("<i8")
        return self._pack64(
            {
                "keys": ks,
                "lens": b"".join(p[2] for p in parts),
                "data": b"".join(p[1] for p in parts),
                "log_ns": np.array(log, dtype="<i8").tobytes(),
                "pub_ns": pub.tobytes(),
            }
        )

    def counts(self) -> dict[str, int]:
        """Messages written per topic, and the protocol messages in the bundles per key."""
        out = {self._topic_of[c]: int(n) for c, n in enumerate(self._seq.tolist()) if n}
        return {**out, **self._raw_counts}

    def arena(self, fields: list[tuple[str, str, tuple[int, ...]]], buf: Any) -> list[dict]:
        """The world buffers of the Recorder's two slots as arrays over `buf` (shared
        memory, or the hub's own)."""
        self._slots = slot_views(fields, buf)
        return self._slots

    def write_chunk(self, job: tuple[list, tuple | None, np.ndarray | None]) -> None:
        """Builds one chunk's messages and writes them as one chunk."""
        items, world, tel = job
        cid_of = self._cid_of
        cids: list[Any] = []
        payloads: list[Any] = []
        counts: list[int] = []
        e_time: list[int] = []
        e_world: list[int] = []
        raw: list[tuple] = []  # the raw entries of the bundle in progress, and its world index
        raw_g = -1

        def close_bundle() -> None:
            if raw:
                cids.append(cid_of[PROTOCOL])
                payloads.append(self._bundle(raw, raw_g))
                counts.append(1)
                e_time.append(raw[0][3])
                e_world.append(raw_g)
                raw.clear()

        for key, data, t_, g_ in items:
            if key is None or key not in cid_of and key != TEL:  # protocol messages
                if raw and g_ != raw_g:
                    close_bundle()
                raw_g = g_
                if key is None:  # a batch from Recorder.messages(): keys, joined bytes, lengths
                    raw.append((*data, t_))
                else:
                    raw.append(((key,), data, array("I", (len(data),)).tobytes(), t_))
                continue
            close_bundle()
            if key == TEL:  # telemetry: 0, 1 or more /telemetry records
                start, end, before, ref = data
                rows = tel[start:end] if tel is not None else np.zeros((0, 6), np.int64)
                for packed, gw in self._tel.add(rows, before, ref, g_):
                    cids.append(cid_of[TELEMETRY])
                    payloads.append(packed)
                    counts.append(1)
                    e_time.append(t_)
                    e_world.append(gw)
                continue
            e_time.append(t_)
            e_world.append(g_)
            if key == WORLD:  # the world record and its /viz messages, filled below
                cids.append(self._world_cids)
                payloads += (None, None, None, None)
                counts.append(4)
            else:
                cids.append(cid_of[key])
                payloads.append(data)
                counts.append(1)
        close_bundle()
        n = len(payloads)
        if not n:
            return
        cid = np.concatenate([np.atleast_1d(c) for c in cids]).astype(np.int64)
        reps = np.frombuffer(array("q", counts), dtype=np.int64)
        worlds = np.frombuffer(array("q", e_world), dtype=np.int64)
        self._last_world = max(self._last_world, int(worlds.max()))
        # publish time: sim time of the world record the message belongs to (a bundle's
        # observations carry their own, one step on: _bundle)
        g = np.repeat(worlds, reps)
        pub = np.rint(np.maximum(g, 0) * self.dt * 1e9).astype(np.int64)
        if world is not None:
            self._hub_records(cid, payloads, pub, world)
        # log time: wall clock, made strictly increasing in file order
        ar = np.arange(n, dtype=np.int64)
        log = np.repeat(np.frombuffer(array("q", e_time), dtype=np.int64), reps) - ar
        log[0] = max(log[0], self._last_ns + 1)
        np.maximum.accumulate(log, out=log)
        log += ar
        self._last_ns = int(log[-1])
        # sequence numbers per channel
        counts_c = np.bincount(cid, minlength=len(self._seq))
        order = np.argsort(cid, kind="stable")
        starts = np.cumsum(counts_c) - counts_c
        seq = np.empty(n, dtype=np.int64)
        csorted = cid[order]
        seq[order] = self._seq[csorted] + (ar - starts[csorted])
        self._seq += counts_c
        add = self._w.add_message
        for c, lt, data, pt, s in zip(
            cid.tolist(), log.tolist(), payloads, pub.tolist(), seq.tolist(), strict=True
        ):
            add(c, lt, data, pt, s)
        self._w.flush()  # one chunk per hand-over, on its way to the disk at once

    def _hub_records(
        self, cid: np.ndarray, payloads: list[Any], pub: np.ndarray, world: tuple[int, int]
    ) -> None:
        """The /world, /viz and /metrics payloads of the chunk's steps, in place of their
        placeholders in `payloads`."""
        slot, k = world
        views = self._slots[slot]
        ep, step = views["episode"][:k], views["step"][:k]
        # StepInfo's arrays carry a run axis (run 0 is recorded); the running metrics do not
        bufs = {name: views[name][:k, 0] for name in STEP_ARRAYS}
        bufs.update({name: views[name][:k] for name in RUNNING_ARRAYS})
        self._last_ep_step = (int(ep[-1]), int(step[-1]))
        where = np.flatnonzero(cid == self._cid_of[WORLD])
        assert len(where) == k, (len(where), k)
        packed = world_payloads(bufs, ep, step, self.dt)
        mv = memoryview(packed.reshape(-1))
        size = packed.shape[1]
        for r, p in enumerate(where.tolist()):
            payloads[p] = mv[r * size : (r + 1) * size]
        shown = self._viz.build(
            pub[where],
            bufs["pos"],
            bufs["alive"],
            bufs["score"],
            bufs["user_pos"],
            bufs["serving"],
        )
        for topic, msgs in shown.items():
            at = np.flatnonzero(cid == self._cid_of[topic]).tolist()
            assert len(at) == k, (topic, len(at), k)
            for p, data in zip(at, msgs, strict=True):
                payloads[p] = data
        metrics = metrics_payloads(bufs, ep, step, self.dt)
        at = np.flatnonzero(cid == self._cid_of[METRICS]).tolist()
        assert len(at) == len(metrics), (len(at), len(metrics))
        size = metrics.shape[1]
        mv = memoryview(metrics.reshape(-1))
        for r, p in enumerate(at):
            payloads[p] = mv[r * size : (r + 1) * size]

    def event(self, kind: str, **fields: Any) -> None:
        """An event of the writer's own (the hub never saw it), as a chunk of its own."""
        episode, step = self._last_ep_step
        rec = {"kind": kind, "episode": episode, "step": step, "wall_time": time.time(), **fields}
        entry = (EVENTS, self._pack64(rec), time.time_ns(), max(self._last_world, 0))
        self.write_chunk(([entry], None, None))

    def finish(self) -> None:
        """Data end, summary section and footer (mcap's Writer.finish), then synced, closed."""
        self._w.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()

    def abandon(self) -> None:
        """Closed as it is (no footer): what was written stays readable up to its last chunk."""
        if not self._file.closed:
            self._file.close()
