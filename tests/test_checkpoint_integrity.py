"""Checkpoints and training folders checked end to end (issue 23, item 8; agent/checkpoint.py,
tools/learn/train.py).

Before: deleting manifest.json turned the check into a warning (a flipped .pt loaded, exit 0);
progress.json, curves.csv and replay/*.npz were covered by nothing and damage there gave
tracebacks on resume; `episodes_done: -5` was accepted; errors embedded torch's text over about
7 lines. Now every file read back is in a manifest, checked before it is read; a folder without
one is refused unless --allow-unverified is given (the error names it); every refusal is one
line naming the file. A campaign cell's train -> stop -> resume cycle keeps working.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from skycell.agent.checkpoint import MANIFEST, CheckpointError, load_checkpoint
from skycell.tools import scenario as sc
from skycell.tools.cli import main
from skycell.tools.learn.train import train

SMALL = ["uavs.count=3", "steps=8", "users.0.count=20", "users.1.count=20", "episodes=4"]
FAST = ["ddqn.batch_size=8", "ddqn.buffer_size=200", "ddqn.learning_starts=8", "method=mad"]


def scenario() -> sc.Scenario:
    return sc.load("paper-gmm", [*SMALL, *FAST])


@pytest.fixture
def folder(tmp_path) -> Path:
    """A training folder stopped after 2 of 4 episodes, as a campaign cell leaves it."""
    out = tmp_path / "run"
    train(scenario(), out, progress=False, command="test", stop_after=2)
    return out


def refused(err: CheckpointError | str, *words: str) -> str:
    text = str(err)
    assert "\n" not in text and len(text) < 400, text
    for w in words:
        assert w in text, (w, text)
    return text


def resume(out: Path, stop_after: int = 3) -> None:
    train(scenario(), out, progress=False, command="test", stop_after=stop_after)


def flip(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x10
    path.write_bytes(bytes(data))


def test_the_manifest_covers_every_file_a_resume_reads(folder):
    sums = json.loads((folder / MANIFEST).read_text())["sha256"]
    assert set(sums) == {"progress.json", "curves.csv"} | {
        f"replay/agent-00{j}.npz" for j in range(3)
    }
    resume(folder)  # a campaign cell resumes from its folder, and again
    resume(folder, stop_after=4)
    assert json.loads((folder / "progress.json").read_text())["episodes_done"] == 4
    assert load_checkpoint(folder).n_agents == 3


def test_a_checkpoint_without_its_manifest_is_refused_at_the_command_line(folder, capsys):
    """The old behaviour: manifest.json deleted, a flipped .pt loaded with a warning, exit 0."""
    ck = folder / "checkpoint"
    (ck / MANIFEST).unlink()
    flip(ck / "agent-001.pt")
    cmd = ["eval", "--checkpoint", str(folder), "--runs", "1", "--steps", "2", "--quiet"]
    assert main(cmd) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    refused(err, str(ck), "no manifest.json", "--allow-unverified")
    # the user's explicit choice: read unchecked (the flipped weights fly), with a warning
    assert main([*cmd, "--allow-unverified"]) == 0
    assert "SKYCELL_ALLOW_UNVERIFIED" not in __import__("os").environ  # main() restored it


def test_damage_in_progress_curves_or_replay_is_refused_by_name(folder):
    for name in ("progress.json", "curves.csv", "replay/agent-002.npz"):
        saved = (folder / name).read_bytes()
        flip(folder / name)
        with pytest.raises(CheckpointError) as exc:
            resume(folder)
        refused(exc.value, str(folder / name), "checksum mismatch")
        (folder / name).write_bytes(saved)
    extra = folder / "replay" / "agent-007.npz"
    extra.write_bytes((folder / "replay" / "agent-000.npz").read_bytes())
    with pytest.raises(CheckpointError) as exc:
        resume(folder)
    refused(exc.value, "agent-007.npz", "not in manifest.json")
    extra.unlink()
    (folder / "replay" / "agent-001.npz").unlink()
    with pytest.raises(CheckpointError) as exc:
        resume(folder)
    refused(exc.value, "agent-001.npz", "missing")


def test_a_training_folder_without_a_manifest_needs_the_flag(folder, monkeypatch):
    (folder / MANIFEST).unlink()
    with pytest.raises(CheckpointError) as exc:
        resume(folder)
    refused(exc.value, str(folder), "no manifest.json", "--allow-unverified")
    monkeypatch.setenv("SKYCELL_ALLOW_UNVERIFIED", "1")  # what the flag sets
    # unchecked, the contents are still held to what they may be: one line each, no traceback
    progress = folder / "progress.json"
    good = progress.read_text()
    for bad, words in [
        ({"episodes_done": -5}, ["episodes_done = -5", "0..4"]),
        ({"episodes_done": 2.5}, ["episodes_done = 2.5"]),
        ({"episodes_done": 99}, ["0..4"]),
        ({"episodes": 2}, ["not a training progress file"]),
    ]:
        progress.write_text(json.dumps(bad))
        with pytest.raises(CheckpointError) as exc:
            resume(folder)
        refused(exc.value, str(progress), *words)
    progress.write_text("{not json")
    with pytest.raises(CheckpointError) as exc:
        resume(folder)
    refused(exc.value, str(progress), "not a training progress file")
    progress.write_text(good)
    replay = folder / "replay" / "agent-000.npz"
    replay.write_bytes(b"PK\x03\x04 garbage")
    with pytest.raises(CheckpointError) as exc:
        resume(folder)
    refused(exc.value, str(replay), "not a readable replay buffer")
    np.savez(replay, capacity=np.array(7))  # a buffer of another size
    with pytest.raises(CheckpointError) as exc:
        resume(folder)
    refused(exc.value, str(replay), "not a readable replay buffer")


def test_torchs_error_is_one_line(folder):
    ck = folder / "checkpoint"
    (ck / MANIFEST).unlink()
    (ck / "agent-000.pt").write_bytes(b"\x80\x02 not a zip, not a pickle")
    with pytest.raises(CheckpointError) as exc:
        load_checkpoint(ck, allow_unverified=True)
    refused(exc.value, "agent-000.pt", "not a readable checkpoint")


def test_the_shipped_checkpoints_have_manifests_and_load():
    root = Path(__file__).resolve().parents[1] / "checkpoints"
    folders = sorted(p.parent for p in root.glob("*/*/*/agent-000.pt"))
    assert len(folders) >= 6
    for d in folders:
        assert (d / MANIFEST).is_file(), d
        assert load_checkpoint(d, allow_unverified=False).n_agents >= 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q", "-n", "0"]))
