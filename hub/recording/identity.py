"""The run's identity, recorded as the metadata record `skycell.run`: enough to say which code,
seed and versions made a file, so a figure read back from it can be traced and rerun."""

from __future__ import annotations

import platform
import subprocess
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from skycell.protocol.codec import SCHEMA_VERSION
from skycell.protocol.recording import RECORDING_VERSION


def git_commit() -> str:
    """HEAD of the checkout this code runs from, "-dirty" when tracked files differ."""
    root = Path(__file__).resolve().parents[2]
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
        "git_commit": git_commit(),
        "skycell": _version("skycell"),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "mcap": _version("mcap"),
        "protobuf": _version("protobuf"),
        "foxglove_schemas_protobuf": _version("foxglove-schemas-protobuf"),
        "msgpack": _version("msgpack"),
        "rerun_sdk": _version("rerun-sdk"),
        "host": platform.node(),
        "platform": platform.platform(),
        "argv": " ".join(sys.argv),
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    ident.update({k: str(v) for k, v in extra.items()})
    return ident


def plain(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (set, frozenset, tuple)):
        return list(o)
    return str(o)
