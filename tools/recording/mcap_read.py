"""The project's reader of skycell MCAP recordings (hub/recording/ writes them; their contract,
topics and schemas, is protocol/recording.py).

It streams: records are read one by one in file order, each zstd chunk is decompressed when
reached, so a recording of any length costs the memory of one chunk. It also reads a file whose
writer was killed (SIGKILL, power loss): it yields everything up to the last complete chunk and
sets `truncated`, where the mcap library's seeking reader would refuse the file for want of a
footer.

    rec = Recording("runs/x/run.mcap")
    rec.identity            # the metadata record skycell.run (seed, method, versions, commit)
    rec.scenario            # the scenario attachment, as a dict
    for topic, obj in rec.decoded(["/world", "/metrics"]): ...
    rec.counts()            # messages per channel

msgpack channels decode to dicts and lists; the Foxglove channels (/viz/...) to their protobuf
classes (foxglove-schemas-protobuf). A file of a recording version this code does not read is
refused by `open_recording` with an error that names the version (RecordingVersionError).

Integrity: every chunk's CRC-32 (written by mcap's Writer) is checked when the chunk is opened.
A chunk whose CRC does not match, or that does not decompress, is skipped instead of being read
as other values, and listed in `corrupt` (a `CorruptChunk`: its place among the file's chunks and
the steps it held, between the last /world record read before it and the first after it); the
chunks after it are read as usual. `check()` reads the whole file and returns that list.

Every other CRC the format carries is checked too, and a failure refuses the file with a
`RecordingCorrupt` (an McapError) whose one line names the file and the damaged part: each
attachment's CRC (the scenario), the data section's in the DataEnd record (mcap's StreamReader
with `validate_crcs`: everything before it, the header and the metadata included; a file with a
corrupt chunk fails it anyway, so there the chunks' own CRCs say where), the summary section's
in the footer; and the writer's CRC of the run's metadata record (`IDENTITY_CRC`: an MCAP
metadata record has none, and a file cut short has no DataEnd). mcap 1.6.0 checks none of the
attachment, footer and metadata CRCs itself, so this module does.

Cut short or damaged: a file that does not end with the closing magic was not finished (a
killed writer): it reads up to its last whole record and says `truncated`, with `error` naming
where it stops. Anything else that does not parse refuses the file: an empty file, a bad magic,
no header record after the magic, an unknown record type, a record longer than any this writer
writes, a record that reads past its own length, or, in a finished file, a record cut short.
"""

from __future__ import annotations

import json
import os
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, DataEnd, Footer, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader
from mcap.well_known import MessageEncoding

from skycell.protocol.recording import (
    CHANNELS,
    IDENTITY_CRC,
    METADATA_NAME,
    PROTOCOL,
    SCENARIO_ATTACHMENT,
    VIZ_CHANNELS,
    WORLD,
    RecordingVersionError,
    check_version,
    identity_crc,
    raw_kind,
    raw_schema_name,
)

__all__ = [
    "CorruptChunk",
    "RawMessage",
    "Recording",
    "RecordingCorrupt",
    "RecordingVersionError",
    "episode_figures",
    "open_recording",
]

_MAGIC = b"\x89MCAP0\r\n"
_HUB_TOPICS = frozenset(CHANNELS) | frozenset(VIZ_CHANNELS)  # all but the protocol keys
_MSG = struct.Struct("<HIQQ")
_RECORD_MAX = 1 << 30  # no record this writer writes comes near (chunks are a few MB)
_OPCODES = frozenset(int(o) for o in Opcode)


class RecordingCorrupt(McapError):
    """A recording that fails one of its checks (module docstring): the message is one line
    that names the file and the damaged part."""


class _Tap:
    """The file object mcap's StreamReader reads through: it keeps the bytes read since the
    last `take()` (one record's), so the CRCs mcap does not check can be."""

    __slots__ = ("f", "parts", "count")

    def __init__(self, f: Any):
        self.f = f
        self.parts: list[bytes] = []
        self.count = 0

    def read(self, n: int = -1) -> bytes:
        data = self.f.read(n)
        self.parts.append(data)
        self.count += len(data)
        return data

    def take(self) -> list[bytes]:
        parts, self.parts = self.parts, []
        return parts


@dataclass(frozen=True, slots=True)
class RawMessage:
    topic: str
    schema: str
    log_time: int
    publish_time: int
    sequence: int
    data: bytes
    encoding: str = MessageEncoding.MessagePack


@dataclass
class CorruptChunk:
    """A chunk that failed its CRC (or would not decompress): its messages were not read.
    `after`: the (episode, step) of the last /world record read before it (None: it came
    before any), `before`: the first one read after it (None: none came after); the steps it
    held lie between. Log times are the chunk header's (wall clock, ns)."""

    index: int  # among the file's chunks, from 0
    reason: str
    log_start_ns: int
    log_end_ns: int
    after: tuple[int, int] | None = None
    before: tuple[int, int] | None = None

    def steps(self) -> str:
        a = (
            f"after episode {self.after[0]} step {self.after[1]}"
            if self.after
            else "from the start"
        )
        b = (
            f"before episode {self.before[0]} step {self.before[1]}"
            if self.before
            else "to the end"
        )
        return f"{a}, {b}"

    def __str__(self) -> str:
        return f"chunk {self.index} is corrupt ({self.reason}): its steps ({self.steps()}) unread"


def _world_step(data: bytes) -> tuple[int, int] | None:
    """(episode, step) of a /world record from its first fields, without decoding the rest."""
    u = msgpack.Unpacker(raw=False)
    u.feed(data[:64])
    try:
        got = {}
        for _ in range(min(u.read_map_header(), 2)):
            k = u.unpack()
            got[k] = u.unpack()
        return int(got["episode"]), int(got["step"])
    except Exception:  # noqa: BLE001 - not the fixed layout: decode it whole
        try:
            m = _unpack(data)
            return int(m["episode"]), int(m["step"])
        except Exception:  # noqa: BLE001
            return None


def _protobuf_class(schema: str) -> Any:
    """The foxglove-schemas-protobuf class of a Foxglove schema name (foxglove.PointCloud)."""
    import importlib

    if not schema.startswith("foxglove."):
        raise McapError(f"no decoder for protobuf schema {schema!r}")
    name = schema.split(".", 1)[1]
    mod = importlib.import_module(f"foxglove_schemas_protobuf.{name}_pb2")
    return getattr(mod, name)


def decode_message(m: RawMessage) -> Any:
    """A message's object: msgpack as dicts and lists, Foxglove protobuf as its class."""
    if m.encoding == MessageEncoding.Protobuf:
        obj = _protobuf_class(m.schema)()
        obj.ParseFromString(m.data)
        return obj
    if m.encoding != MessageEncoding.MessagePack:
        raise McapError(f"{m.topic}: unknown message encoding {m.encoding!r}")
    return _unpack(m.data)


def _unpack(data: bytes) -> Any:
    return msgpack.unpackb(data, raw=False, strict_map_key=False)


class Recording:
    """One MCAP file; each iteration re-reads it from the start (streaming)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.truncated = False
        self.error: str | None = None
        self._identity: dict[str, str] | None = None
        self._attachments: dict[str, bytes] | None = None
        self.channels: dict[int, Channel] = {}
        self.schemas: dict[int, Schema] = {}
        self.corrupt: list[CorruptChunk] = []  # of the last full iteration (module docstring)
        self.data_crc_error: str | None = None  # the DataEnd's CRC failed (records())
        self.identity_error: str | None = None  # the metadata record's CRC failed
        self._at: tuple[int, int] | None = None  # the last /world (episode, step) read
        self._raw_topics: dict[str, str] = {}  # protocol keys seen in bundles -> schema name
        self._raw_seq: dict[str, int] = {}

    # -- low level --------------------------------------------------------------------------
    def records(self) -> Iterator[Any]:
        """Top-level records in file order (chunks not opened), every CRC but the chunks'
        checked (module docstring). A file not finished stops quietly at its first torn record
        and sets `truncated`; damage raises RecordingCorrupt. A data section CRC that fails is
        left in `data_crc_error` for the caller to judge (a corrupt chunk fails it too)."""
        self.truncated = False
        self.error = None
        self.data_crc_error = None
        p = self.path
        size = p.stat().st_size
        if size == 0:
            raise RecordingCorrupt(f"{p}: an empty file (0 bytes), not a recording")
        with open(p, "rb") as f:
            fd = f.fileno()
            head = os.pread(fd, 8, 0)
            if head != _MAGIC[: len(head)]:
                raise RecordingCorrupt(f"{p}: bad magic ({head.hex(' ')}): not an MCAP file")
            finished = size >= 16 and os.pread(fd, 8, size - 8) == _MAGIC
            if len(head) < 8:
                self._cut(finished, 0, f"{size} of the magic's 8 bytes")
                return
            tap = _Tap(f)
            it = StreamReader(
                tap, emit_chunks=True, validate_crcs=True, record_size_limit=_RECORD_MAX
            ).records
            offset, summary_crc = 8, None
            while True:
                hdr = os.pread(fd, 9, offset)
                if len(hdr) < 9:
                    torn = f"{len(hdr)} of a record header's 9 bytes" if hdr else "no footer"
                    self._cut(finished, offset, f"at byte {offset}: {torn}")
                    return
                op, length = hdr[0], int.from_bytes(hdr[1:], "little")
                if offset == 8 and op != Opcode.HEADER:
                    raise RecordingCorrupt(
                        f"{p}: no header record after the magic (opcode 0x{op:02x} at byte 8)"
                    )
                if op not in _OPCODES:
                    raise RecordingCorrupt(
                        f"{p}: byte {offset}: unknown record opcode 0x{op:02x}: damaged"
                    )
                name = Opcode(op).name
                if length > _RECORD_MAX:
                    raise RecordingCorrupt(
                        f"{p}: byte {offset}: a {name} record of {length} bytes, longer than "
                        "any this writer writes: damaged"
                    )
                end = offset + 9 + length
                if end > size:
                    self._cut(finished, offset, f"at byte {offset}: a {name} record of "
                              f"{length} bytes, {size - offset - 9} there")  # fmt: skip
                    return
                tap.take()
                try:
                    rec = next(it)
                except StopIteration:
                    return
                except CRCValidationError as exc:  # at the DataEnd: only the summary follows
                    self.data_crc_error = (
                        f"CRC-32 {exc.actual:08x}, the data end record says {exc.expected:08x}"
                    )
                    return
                except Exception as exc:  # noqa: BLE001 - any parse failure of a whole record
                    part = "" if summary_crc is None else " the summary section is damaged:"
                    raise RecordingCorrupt(
                        f"{p}:{part} byte {offset}: the {name} record does not parse "
                        f"({type(exc).__name__}: {str(exc)[:120]}): damaged"
                    ) from None
                raw = tap.take()
                if tap.count != end:
                    raise RecordingCorrupt(
                        f"{p}: byte {offset}: the {name} record reads {tap.count - offset - 9} "
                        f"bytes, its header says {length}: damaged"
                    )
                if offset == 8:  # the first read took the magic too
                    raw = [b"".join(raw)[8:]]
                offset = end
                if isinstance(rec, Attachment):
                    self._check_attachment(rec, b"".join(raw))
                elif isinstance(rec, Metadata) and rec.name == METADATA_NAME:
                    self._check_identity(rec)
                elif isinstance(rec, DataEnd):
                    summary_crc = 0  # the summary section starts after it
                elif isinstance(rec, Footer):
                    self._check_footer(rec, b"".join(raw), summary_crc, fd, end, size)
                    yield rec
                    return
                elif summary_crc is not None:
                    for part in raw:
                        summary_crc = zlib.crc32(part, summary_crc)
                yield rec

    def _cut(self, finished: bool, offset: int, detail: str) -> None:
        """The file stops at `offset`: cut short (a writer killed), or in a finished file
        (it ends with the closing magic) damage."""
        if finished:
            raise RecordingCorrupt(
                f"{self.path}: {detail}, in a finished file (it ends with the closing magic): "
                "damaged, not cut short"
            )
        self.truncated = True
        self.error = f"cut short {detail}"

    def _check_attachment(self, rec: Attachment, raw: bytes) -> None:
        stored = int.from_bytes(raw[-4:], "little")
        crc = zlib.crc32(raw[9:-4])  # the record's fields before its CRC
        if stored and stored != crc:
            raise RecordingCorrupt(
                f"{self.path}: the attachment {rec.name!r} is damaged: CRC-32 {crc:08x}, its "
                f"record says {stored:08x}"
            )

    def _check_identity(self, rec: Metadata) -> None:
        """Left in `identity_error` for open_recording, which checks the version first."""
        stored = rec.metadata.get(IDENTITY_CRC)
        if stored is not None and stored != identity_crc(rec.metadata):
            self.identity_error = (
                f"{self.path}: the metadata record {METADATA_NAME!r} is damaged: CRC-32 "
                f"{identity_crc(rec.metadata)}, its {IDENTITY_CRC} says {stored[:16]!r}"
            )

    def _check_footer(
        self, rec: Footer, raw: bytes, summary_crc: int | None, fd: int, end: int, size: int
    ) -> None:
        if rec.summary_crc and summary_crc is not None:
            crc = zlib.crc32(raw[:25], summary_crc)  # through the footer's summary offset
            if crc != rec.summary_crc:
                raise RecordingCorrupt(
                    f"{self.path}: the summary section (schemas, indexes, statistics) is "
                    f"damaged: CRC-32 {crc:08x}, the footer says {rec.summary_crc:08x}"
                )
        if size - end != 8 or os.pread(fd, 8, end) != _MAGIC:
            raise RecordingCorrupt(
                f"{self.path}: after the footer {size - end} bytes where the 8 of the closing "
                "magic go: damaged"
            )

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[RawMessage]:
        """Every message (optionally of `topics` only), in file order. A /protocol bundle
        comes out as the protocol messages it holds, one per Zenoh key, as version 1 and 2
        files hold them (ask for PROTOCOL itself to get the bundles)."""
        wanted = set(topics) if topics is not None else None
        self._raw_seq: dict[str, int] = {}
        bundles = wanted is not None and PROTOCOL in wanted
        if wanted is not None and not bundles and not wanted <= _HUB_TOPICS:
            wanted = wanted | {PROTOCOL}  # protocol keys asked for: open the bundles
        for m in self._file_messages(wanted):
            if m.topic != PROTOCOL or bundles:
                yield m
            else:
                yield from self._unbundle(m, wanted)

    def _unbundle(self, m: RawMessage, wanted: set[str] | None) -> Iterator[RawMessage]:
        b = _unpack(m.data)
        ends = np.cumsum(np.frombuffer(b["lens"], dtype="<u4")).tolist()
        log = np.frombuffer(b["log_ns"], dtype="<i8").tolist()
        pub = np.frombuffer(b["pub_ns"], dtype="<i8").tolist()
        data, seq, start = b["data"], self._raw_seq, 0
        for key, end, lt, pt in zip(b["keys"], ends, log, pub, strict=True):
            s = seq[key] = seq.get(key, -1) + 1
            if wanted is None or key in wanted:
                self._raw_topics.setdefault(key, raw_schema_name(raw_kind(key)[0]))
                yield RawMessage(key, self._raw_topics[key], lt, pt, s, data[start:end])
            start = end

    def _file_messages(self, wanted: set[str] | None) -> Iterator[RawMessage]:
        dctx = zstandard.ZstdDecompressor()
        self.corrupt, self._at, n_chunks = [], None, 0
        for rec in self.records():
            if isinstance(rec, Schema):
                self.schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                self.channels[rec.id] = rec
            elif isinstance(rec, Metadata):
                if rec.name == METADATA_NAME:
                    if self.identity_error:
                        raise RecordingCorrupt(self.identity_error)
                    self._identity = _identity(rec)
            elif isinstance(rec, Attachment):
                if self._attachments is None:
                    self._attachments = {}
                self._attachments[rec.name] = rec.data
            elif isinstance(rec, Chunk):
                data = self._open_chunk(rec, dctx, n_chunks)
                n_chunks += 1
                if data is not None:
                    yield from self._chunk_messages(data, wanted)
        if self.data_crc_error and not self.corrupt:
            raise RecordingCorrupt(
                f"{self.path}: the data section is damaged outside its chunks (header, "
                f"metadata or message indexes): {self.data_crc_error}"
            )

    def _open_chunk(self, rec: Chunk, dctx: Any, index: int) -> bytes | None:
        """The chunk's records, or None (and an entry in `corrupt`) where it does not
        decompress or its CRC-32 differs from the one the writer stored (0: none stored)."""
        reason = ""
        data = b""
        try:
            if rec.compression == "zstd":
                data = dctx.decompress(rec.data, max_output_size=rec.uncompressed_size)
            elif rec.compression == "":
                data = rec.data
            else:
                raise McapError(f"unsupported chunk compression {rec.compression!r}")
        except zstandard.ZstdError as exc:
            reason = f"zstd: {exc}"
        if not reason and len(data) != rec.uncompressed_size:
            reason = f"{len(data)} bytes, the header says {rec.uncompressed_size}"
        if not reason and rec.uncompressed_crc and zlib.crc32(data) != rec.uncompressed_crc:
            reason = f"CRC-32 {zlib.crc32(data):08x}, the header says {rec.uncompressed_crc:08x}"
        if not reason:
            return data
        self.corrupt.append(
            CorruptChunk(index, reason, rec.message_start_time, rec.message_end_time, self._at)
        )
        return None

    def check(self) -> list[CorruptChunk]:
        """Reads the whole file; the chunks that failed (empty: every CRC holds)."""
        for _ in self._file_messages({WORLD}):
            pass
        return list(self.corrupt)

    def _chunk_messages(self, data: bytes, wanted: set[str] | None) -> Iterator[RawMessage]:
        view = memoryview(data)
        pos, end = 0, len(data)
        while pos + 9 <= end:
            op = data[pos]
            (length,) = struct.unpack_from("<Q", data, pos + 1)
            body = pos + 9
            pos = body + length
            if op == Opcode.MESSAGE:
                cid, seq, log_time, pub = _MSG.unpack_from(data, body)
                ch = self.channels.get(cid)
                if ch is not None and ch.topic == WORLD:  # where we are, for `corrupt`
                    at = self._at = _world_step(bytes(view[body + 22 : pos]))
                    for c in self.corrupt:
                        if c.before is None and at is not None:
                            c.before = at
                if ch is None or (wanted is not None and ch.topic not in wanted):
                    continue
                sch = self.schemas.get(ch.schema_id)
                yield RawMessage(
                    ch.topic,
                    sch.name if sch else "",
                    log_time,
                    pub,
                    seq,
                    bytes(view[body + 22 : pos]),
                    ch.message_encoding,
                )
            elif op == Opcode.CHANNEL:
                ch = Channel.read(ReadDataStream(BytesIO(data[body:pos])))
                self.channels[ch.id] = ch
            elif op == Opcode.SCHEMA:
                sch = Schema.read(ReadDataStream(BytesIO(data[body:pos])))
                self.schemas[sch.id] = sch

    def decoded(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, Any]]:
        """(topic, decoded object) for every message of `topics` (decode_message)."""
        for m in self.messages(topics):
            yield m.topic, decode_message(m)

    # -- conveniences -----------------------------------------------------------------------
    def _head(self) -> None:
        """Reads the records before the first chunk: identity, scenario, channels."""
        if self._identity is not None and self._attachments is not None:
            return
        self._attachments = self._attachments or {}
        for rec in self.records():
            if isinstance(rec, Metadata) and rec.name == METADATA_NAME:
                self._identity = _identity(rec)
            elif isinstance(rec, Attachment):
                self._attachments[rec.name] = rec.data
            elif isinstance(rec, Schema):
                self.schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                self.channels[rec.id] = rec
            elif isinstance(rec, Chunk) and self._identity is not None:
                break

    @property
    def identity(self) -> dict[str, str]:
        self._head()
        return dict(self._identity or {})

    @property
    def attachments(self) -> dict[str, bytes]:
        self._head()
        return dict(self._attachments or {})

    @property
    def scenario(self) -> dict[str, Any]:
        data = self.attachments.get(SCENARIO_ATTACHMENT)
        return json.loads(data) if data else {}

    def counts(self, bundled: bool = False) -> dict[str, int]:
        """Messages per topic (reads the whole file): per protocol key, or with `bundled` as
        the file holds them (the /protocol bundles counted as such)."""
        out: dict[str, int] = {}
        for m in self._file_messages(None) if bundled else self.messages():
            out[m.topic] = out.get(m.topic, 0) + 1
        return out

    def topics(self) -> dict[str, str]:
        """topic -> schema name of every channel seen so far (after an iteration), the
        protocol keys of the bundles read so far included."""
        return {
            c.topic: (self.schemas[c.schema_id].name if c.schema_id in self.schemas else "")
            for c in self.channels.values()
        } | self._raw_topics

    def metrics(self, episode: int | None = None) -> list[dict[str, Any]]:
        """The /metrics records (of one episode or all), in order."""
        return [
            m for _, m in self.decoded(["/metrics"]) if episode is None or m["episode"] == episode
        ]

    def episodes(self) -> list[dict[str, Any]]:
        return [m for _, m in self.decoded(["/episode"])]

    def summary(self) -> dict[str, Any] | None:
        last = None
        for _, m in self.decoded(["/summary"]):
            last = m
        return last

    def last_step(self) -> tuple[int, int] | None:
        """(episode, step) of the last /world record."""
        last = None
        for _, w in self.decoded([WORLD]):
            last = (w["episode"], w["step"])
        return last


def _identity(rec: Metadata) -> dict[str, str]:
    return {k: v for k, v in rec.metadata.items() if k != IDENTITY_CRC}


def open_recording(path: str | Path) -> Recording:
    """The recording at `path`, its head read and checked: FileNotFoundError, a
    RecordingVersionError or a RecordingCorrupt (module docstring) naming what is wrong."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no recording at {p}")
    rec = Recording(p)
    ident = rec.identity
    if ident:
        check_version(ident, p)  # an edited version is named as such, before the CRC
        if rec.identity_error:
            raise RecordingCorrupt(rec.identity_error)
    elif not rec.truncated:  # a finished file that skycell did not write
        raise McapError(f"{p}: an MCAP file without the metadata record {METADATA_NAME!r}")
    return rec  # (a file still being started has no identity yet: readable as it is)


def episode_figures(metrics: list[dict[str, Any]]) -> dict[str, float]:
    """An episode's summary figures rebuilt from its per-step /metrics records (the same
    keys as hub/metrics.py EpisodeMetrics.summary)."""
    if not metrics:
        return {}
    last = metrics[-1]
    return {
        "energy_efficiency_bits_per_joule": last["ee_total"],
        "coverage_pct": last["coverage_pct_mean"],
        "total_energy_j": last["energy_total_j"],
        "total_bits": last["bits_total"],
        "fairness_users": last["fairness_users"],
        "fairness_load": last["fairness_load_mean"],
        "deaths": float(last["deaths"]),
        "steps": float(len(metrics)),
    }
