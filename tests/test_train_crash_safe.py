"""A training folder's save survives a crash at any instant (tools/learn/train.py, `save_training`).

Before: an episode's save wrote the checkpoint's files, the replays, curves.csv and
progress.json in place one after another and manifest.json last, so a process killed between
the replays and the manifest left files the manifest did not describe, and the next
`skycell train --out SAME` refused to resume (checksum mismatch) though nothing was damaged.
Now the save is one commit: every new file is staged beside the old one, a journal renamed
into place commits them, they are renamed over the old ones, the journal goes. A real
`skycell train` process is SIGKILLed at each point of the second episode's save (its
`os.replace` / `os.unlink` calls wrapped in the child), then the same command resumes: from
episode 1 where the kill came before the commit (the staged files are deleted), from episode
2 after it (the commit is finished), and ends bit-for-bit as a run never interrupted. Damage
is still damage: a flipped byte in a checkpoint or a replay is refused in one line naming the
file.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

from skycell.agent.checkpoint import MANIFEST, STAGED
from skycell.tools.cli import main
from skycell.tools.learn.train import JOURNAL

SETS = ["uavs.count=3", "steps=8", "users.0.count=20", "users.1.count=20", "episodes=4"]
SETS += ["ddqn.batch_size=8", "ddqn.buffer_size=200", "ddqn.learning_starts=8"]


def argv(out: Path, stop_after: int) -> list[str]:
    sets = [x for s in SETS for x in ("--set", s)]
    return ["train", "--method", "mad", *sets, "--out", str(out), "--stop-after", str(stop_after)]


# The child: `skycell train` for one episode, then again for a second with os.replace and
# os.unlink wrapped so that the process SIGKILLs itself at one point of that episode's save:
# just before or just after the rename onto TARGET, or just before TARGET is deleted.
CHILD = """
import os, signal, sys
from pathlib import Path
from skycell.tools.cli import main
out, when, target, first = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4:]
target = Path(out) / target
second = list(first)
second[first.index("--stop-after") + 1] = "2"
assert main(first) == 0
real_replace, real_unlink = os.replace, os.unlink
def die():
    os.kill(os.getpid(), signal.SIGKILL)
def replace(src, dst, *a, **k):
    if when == "before" and Path(dst) == target:
        die()
    real_replace(src, dst, *a, **k)
    if when == "after" and Path(dst) == target:
        die()
def unlink(path, *a, **k):
    if when == "unlink" and Path(path) == target:
        die()
    real_unlink(path, *a, **k)
os.replace, os.unlink = replace, unlink
main(second)
sys.exit(3)  # the kill never came
"""


def staged_files(out: Path) -> list[str]:
    return sorted(p.relative_to(out).as_posix() for p in out.rglob(f"*{STAGED}*"))


def rows(out: Path) -> list[dict[str, str]]:
    with (out / "curves.csv").open() as f:
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in csv.DictReader(f)]


def sums(out: Path) -> dict[str, str]:
    """Every hash a resume checks, but progress.json's (it holds the time of the save)."""
    top = json.loads((out / MANIFEST).read_text())["sha256"]
    ck = json.loads((out / "checkpoint" / MANIFEST).read_text())["sha256"]
    top = {k: v for k, v in top.items() if k not in ("progress.json", "curves.csv")}
    return {**top, **{f"checkpoint/{k}": v for k, v in ck.items()}}


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ref") / "run"
    assert main([*argv(out, 3), "--quiet"]) == 0
    return out


@pytest.mark.slow
@pytest.mark.parametrize(
    "when, target, resumes_after, progress_says",
    [
        # the point that used to refuse the resume: the replays written, the manifest not
        ("before", JOURNAL, 1, 1),
        ("after", JOURNAL, 2, 1),  # committed, nothing renamed yet
        ("before", "replay/agent-001.npz", 2, 1),  # the checkpoint in place, the replays half
        ("before", "progress.json", 2, 1),  # everything in place but the episode count
        ("unlink", JOURNAL, 2, 2),  # everything in place, the journal still there
    ],
)
def test_a_save_killed_at_any_point_resumes_from_the_last_committed_episode(
    tmp_path, uninterrupted, capsys, when, target, resumes_after, progress_says
):
    """`progress_says`: progress.json's episodes_done as the kill left it (what a reader that
    takes it first, such as an experiment, sees): the old count until every other file of
    the new episode is in place."""
    out = tmp_path / "run"
    cmd = [sys.executable, "-c", CHILD, str(out), when, target, *argv(out, 1), "--quiet"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == -9, (r.returncode, r.stderr[-2000:])  # SIGKILLed where asked
    assert json.loads((out / "progress.json").read_text())["episodes_done"] == progress_says
    if resumes_after == 1:  # the old failure's state: new replays beside the old manifest
        assert "replay/agent-000.npz" + STAGED in staged_files(out)
        assert MANIFEST + STAGED in staged_files(out) and not (out / JOURNAL).exists()
    else:
        assert (out / JOURNAL).is_file()
    capsys.readouterr()
    assert main(argv(out, 3)) == 0  # the same command again: it resumes
    err = capsys.readouterr().err
    did = "discarded the save" if resumes_after == 1 else "finished the save"
    assert did in err and f"resuming {out} after episode {resumes_after - 1}" in err, err
    assert staged_files(out) == [] and not (out / JOURNAL).exists()
    assert json.loads((out / "progress.json").read_text())["episodes_done"] == 3
    # recomputed from the last committed episode: the run is the one never interrupted
    assert rows(out) == rows(uninterrupted) and len(rows(out)) == 3
    assert sums(out) == sums(uninterrupted)


def flip(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x10
    path.write_bytes(bytes(data))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["checkpoint/agent-001.pt", "replay/agent-002.npz"])
def test_a_flipped_byte_is_still_refused_in_one_line_naming_the_file(
    tmp_path, uninterrupted, capsys, name
):
    out = tmp_path / "run"
    assert main([*argv(out, 2), "--quiet"]) == 0
    flip(out / name)
    capsys.readouterr()
    assert main([*argv(out, 3), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert str(out / name) in err and "checksum mismatch" in err, err
    assert json.loads((out / "progress.json").read_text())["episodes_done"] == 2  # untouched


def test_a_journal_that_is_not_ours_is_refused_in_one_line(tmp_path, capsys):
    """A journal names the files it renames: one that names anything else (here a path out
    of the folder) renames nothing and is refused by name."""
    out = tmp_path / "run"
    out.mkdir()
    (out / JOURNAL).write_text(json.dumps({"format": "skycell-training-commit",
                                           "files": ["../../etc/passwd"]}))  # fmt: skip
    assert main([*argv(out, 1), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(out / JOURNAL) in err, err
    assert "not a skycell save journal" in err and "../../etc/passwd" in err, err
    assert not (out / "progress.json").exists()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q", "-n", "0"]))
