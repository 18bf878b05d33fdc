"""protocol/atomic.py: a file is replaced whole or not at all."""

from __future__ import annotations

import pytest

from skycell.protocol import atomic


def test_a_write_that_fails_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "eval.json"
    atomic.write_text(path, "old\n")
    with pytest.raises(RuntimeError), atomic.atomic_path(path) as tmp:
        tmp.write_text("half of the ne")
        raise RuntimeError("killed mid-write")
    assert path.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["eval.json"]


def test_a_write_that_ends_replaces_the_file_under_its_temporary_name(tmp_path):
    path = tmp_path / "agent-000.pt"
    path.write_bytes(b"old")
    with atomic.atomic_path(path) as tmp:
        assert tmp.name == "agent-000.pt" + atomic.TMP_SUFFIX  # what recovery code looks for
        tmp.write_bytes(b"new")
        assert path.read_bytes() == b"old"  # a reader still sees the old file until the end
    assert path.read_bytes() == b"new" and not tmp.exists()
    atomic.write_bytes(path, b"newer")
    assert path.read_bytes() == b"newer"
