"""Fixed-layout msgpack: the /world and /metrics records of a whole chunk packed at once.

Why: a msgpack.Packer call per record and value costs Python time per step in the writer; a
record whose keys, shapes and widths never change is a byte template whose value slots numpy
fills for every record of a chunk in one assignment. Any msgpack reader decodes the result as
the map of its JSON Schema (protocol/recording.py); only the encoding is not the shortest one.
"""

from __future__ import annotations

import functools
import struct
from collections.abc import Mapping
from typing import Any

import numpy as np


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


class Layout:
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
def world_layout(u: int, k: int, n: int) -> Layout:
    return Layout(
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


METRICS_LAYOUT = Layout(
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


# the StepInfo arrays the recorder keeps per step (run 0 is recorded)
STEP_ARRAYS = (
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
