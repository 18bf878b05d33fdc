"""The recording contract: what a skycell MCAP file holds, for its writer (hub/recording/) and
its readers (tools/recording/: mcap_read.py, replay.py, overhead.py) alike.

Topic names, the JSON Schemas of the hub's msgpack channels (docs/RECORDING.md prints them and
a test holds the two equal), the schema of every protocol message as the codec writes it, the
Foxglove channels that viewers decode natively, and the recording's version. Both sides import
these names instead of spelling them, so a renamed channel cannot leave a reader looking at
nothing. No physics and no torch here: only what a reader needs to understand the file.
"""

from __future__ import annotations

import dataclasses
import json
import zlib
from collections.abc import Mapping
from typing import Any

from skycell.protocol import messages as pm
from skycell.protocol.codec import SCHEMA_VERSION, TAGS

# 2: the world also as Foxglove protobuf (/viz/...); /metrics' running figures read from the
# world's own metrics. 3: the protocol messages of a step in one /protocol bundle instead of
# one MCAP message per Zenoh key (a writer's cost is per message: docs/BENCHMARKS.md). Readers
# expand bundles back into per-key messages, so version 1 and 2 files read the same way.
RECORDING_VERSION = 3
READABLE_VERSIONS = (1, 2, 3)
PROFILE = "skycell"
METADATA_NAME = "skycell.run"
SCENARIO_ATTACHMENT = "scenario.json"
# An MCAP metadata record carries no CRC of its own, and the data section's (in the DataEnd
# record) is only there once the file is finished: the writer adds this entry, the CRC-32 of
# the record's other entries (`identity_crc`), so a reader checks the run's identity even in
# a file cut short by a killed writer. Older files have none.
IDENTITY_CRC = "identity_crc32"

# the hub's own channels
WORLD = "/world"
METRICS = "/metrics"
TELEMETRY = "/telemetry"
EVENTS = "/events"
EPISODE = "/episode"
SUMMARY = "/summary"
# the protocol messages the hub sent and got, as bundles (skycell.ProtocolBundle)
PROTOCOL = "/protocol"

# the world again in Foxglove's well-known protobuf schemas: the Rerun viewer (its MCAP
# loader makes Points3D and InstancePoses3D of them) and Foxglove show these without skycell
VIZ_USERS = "/viz/users"
VIZ_UAVS = "/viz/uavs"
VIZ_POSES = "/viz/poses"
VIZ_FRAME = "world"  # the frame_id of every /viz message: x, y on the ground, z up (m)
VIZ_CHANNELS = {  # topic -> Foxglove schema (message encoding "protobuf")
    VIZ_USERS: "foxglove.PointCloud",
    VIZ_UAVS: "foxglove.PointCloud",
    VIZ_POSES: "foxglove.PosesInFrame",
}
# the float32 fields of each point, in order (x, y, z first)
VIZ_USER_FIELDS = ("x", "y", "z", "serving")
VIZ_UAV_FIELDS = ("x", "y", "z", "id", "score", "alive")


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
    "skycell.ProtocolBundle": _obj(
        "skycell.ProtocolBundle",
        "Protocol messages the hub sent or got, in the order it saw them (usually one step's "
        "actions, then its observations), each the codec's bytes exactly as on the wire. "
        "Message i is data[sum(lens[:i]) : sum(lens[:i + 1])], Zenoh key keys[i], wall time "
        "log_ns[i] and sim time pub_ns[i] (an observation belongs to the step after the "
        "bundle's). tools/recording/mcap_read.py yields them as one message per key.",
        {
            "keys": _arr({"type": "string"}) | {"description": "the Zenoh key of each message"},
            "lens": _BIN | {"description": "byte length of each: little-endian uint32"},
            "data": _BIN | {"description": "the messages' bytes, one after another"},
            "log_ns": _BIN | {"description": "wall time of each, ns: little-endian int64"},
            "pub_ns": _BIN | {"description": "sim time of each, ns: little-endian int64"},
        },
    ),
}

CHANNELS = {  # topic -> schema name (msgpack, JSON Schema)
    WORLD: "skycell.World",
    METRICS: "skycell.Metrics",
    TELEMETRY: "skycell.Telemetry",
    EVENTS: "skycell.Event",
    EPISODE: "skycell.Episode",
    SUMMARY: "skycell.Summary",
    PROTOCOL: "skycell.ProtocolBundle",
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


def raw_kind(key: str) -> tuple[type | None, str, str | None]:
    """(message type or None, direction, agent id or None) of the protocol channel named by
    Zenoh key `key` ({prefix}/o/3, {prefix}/w/{session}, {prefix}/e, ...)."""
    parts = key.split("/")
    letter = parts[-2] if len(parts) >= 2 and parts[-1].isdigit() else parts[-1]
    if len(parts) >= 2 and parts[-2] == "w":
        letter = "w"
    cls, direction = RAW_KINDS.get(letter, (None, "unknown"))
    return cls, direction, parts[-1] if parts[-1].isdigit() else None


def raw_schema_name(cls: type | None) -> str:
    return f"skycell.protocol.{cls.__name__}" if cls else "skycell.protocol.Any"


class RecordingVersionError(ValueError):
    """A recording this reader cannot read: it names the file's version and the readable ones."""


def check_version(identity: dict[str, Any], path: Any = "") -> int:
    """The file's recording version, or RecordingVersionError when it is not one this code
    reads (a newer writer's file must fail by name, not as a KeyError three calls later)."""
    raw = identity.get("recording_version", "")
    try:
        v = int(raw)
    except (TypeError, ValueError):
        raise RecordingVersionError(
            f"{path}: recording_version {raw!r} in metadata {METADATA_NAME!r} is not a number"
        ) from None
    if v not in READABLE_VERSIONS:
        raise RecordingVersionError(
            f"{path}: recording_version {v}; this skycell reads versions "
            f"{', '.join(map(str, READABLE_VERSIONS))}"
        )
    return v


def identity_crc(identity: Mapping[str, str]) -> str:
    """The IDENTITY_CRC entry of a metadata record with these entries (that one left out):
    the CRC-32 of their sorted JSON, in 8 hex digits."""
    body = json.dumps(sorted((k, v) for k, v in identity.items() if k != IDENTITY_CRC))
    return f"{zlib.crc32(body.encode()):08x}"
