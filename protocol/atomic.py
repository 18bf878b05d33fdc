"""Files written so that a reader never sees half of one.

A killed run (a campaign's worker, `skycell train`, a hub) must leave every file either as it
was or whole: each writer writes under a temporary name beside the file (``NAME.tmp``) and
renames it over the file, which POSIX makes atomic. One helper for every such file of the
package (checkpoints and their manifests, a campaign's cells and tables), so the temporary
names that a crash can leave behind are the same everywhere. Writes that must also survive a
power cut (a training folder's save journal) add their own fsyncs (tools/learn/train.py).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

TMP_SUFFIX = ".tmp"


def tmp_path(path: Path) -> Path:
    """The temporary name `path` is written under."""
    return path.with_name(path.name + TMP_SUFFIX)


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary path to write `path`'s new content to, renamed over `path` when the block
    ends; removed instead if the block raises, so nothing half-written stays behind."""
    path = Path(path)
    tmp = tmp_path(path)
    try:
        yield tmp
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)


def write_text(path: str | Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_bytes(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
