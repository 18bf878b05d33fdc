"""`skycell train`: train a method through the in-process swarm, episode by episode.

The agents are the very objects (and exchange the very messages) that later run as OS
processes over Zenoh; only the transport is in-process, because training is the one place
where a run of hours wants no scheduling noise. After every episode the agents are saved to
`OUT/checkpoint/` (weights, optimiser state, the method, the scenario, the command) and the
learning curves of the paper's Fig. 4 are appended to `OUT/curves.csv` (and redrawn in
`OUT/curves.png` every PLOT_EVERY episodes and at the end). Running the same command again
resumes after the last saved episode; the
world's random streams are keyed by episode number, so the episodes seen are the same as in
an uninterrupted run.

Every file a resume reads back is checked first: `OUT/manifest.json` holds the SHA-256 of
`progress.json`, `curves.csv` and `replay/agent-NNN.npz` (agent/checkpoint.py's format;
`OUT/checkpoint/manifest.json` covers the agents' files), written after each episode's save.
A damaged, changed or unlisted file is refused by name in one line, and so is a folder without
a manifest unless --allow-unverified is given; `episodes_done` must be an int in 0..episodes.

An episode's save is one commit (`save_training`), so a crash at any instant leaves the last
episode's consistent set or the new one, never a mix that the manifests refuse: every new file
(the checkpoint's, its manifest, the replays, curves.csv, progress.json, manifest.json) is
written beside the old one under its name + `.next`, then `save-commit.json` (the journal:
the names, in the order they go into place) is renamed into place, which is the commit, then
each file is renamed over the old one, progress.json last, and the journal is deleted. The
next `train --out` (`recover_save`) first finishes a committed save from its journal, or
deletes an uncommitted one's `.next` files, so it resumes after the last committed episode.
A reader that takes progress.json first (tools/experiment/runner.py) sees the new episode count only
once every other file is in place.
"""

from __future__ import annotations

import csv
import datetime as dt
import json
import os
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from skycell.agent.checkpoint import (
    MANIFEST,
    STAGED,
    CheckpointError,
    load_checkpoint,
    one_line,
    read_manifest,
    save_checkpoint,
    unverified,
    verify_folder,
    write_manifest,
)
from skycell.agent.grouped import DdqnGroup
from skycell.agent.maddpg_group import MaddpgGroup
from skycell.agent.policy import Policy
from skycell.hub.coordinator import Coordinator
from skycell.hub.recording.identity import git_commit
from skycell.hub.world import StepInfo
from skycell.tools.args import typed_command
from skycell.tools.progress import progress_bar as tqdm  # a bar on a tty, lines in a log
from skycell.tools.scenario import Scenario
from skycell.tools.swarm.local_swarm import build_policies, run_local

PLOT_EVERY = 10  # episodes between redraws of curves.png (a redraw costs about a second)
JOURNAL = "save-commit.json"  # an episode's save committed, its files not all in place yet
JOURNAL_FORMAT = "skycell-training-commit"
# what a save commits, relative to the training folder (and all a journal may name)
COMMITTED = re.compile(
    r"progress\.json|curves\.csv|manifest\.json|replay/agent-\d{3,}\.npz"
    r"|checkpoint/(?:agent-\d{3,}\.pt|manifest\.json)"
)
CURVE_FIELDS = (
    "episode",
    "epsilon",
    "energy_efficiency_bits_per_joule",
    "coverage_pct",
    "connected_users_mean",
    "total_energy_j",
    "fairness_users",
    "fairness_load",
    "deaths",
    "reward_mean",
    "wall_s",
)


@dataclass
class EpisodeTracker:
    """Per-agent sums over one episode, fed by the hub's step hook.

    A policy scores a transition when it reads the next observation, after the hook for that
    step ran, so the tracker counts each `last_reward` object once, by identity, and
    `finish()` picks up the episode's last one."""

    n: int
    rewards: np.ndarray = field(init=False)
    scores: np.ndarray = field(init=False)
    steps: int = 0
    energy_used: np.ndarray | None = None
    _seen: list[int] = field(init=False)

    def __post_init__(self) -> None:
        self.rewards = np.zeros(self.n)
        self.scores = np.zeros(self.n)
        self._seen = [0] * self.n

    def _collect(self, policies: list[Policy]) -> None:
        for j, p in enumerate(policies):
            r = getattr(p, "last_reward", None)
            if r is not None and id(r) != self._seen[j]:
                self._seen[j] = id(r)
                self.rewards[j] += float(getattr(r, "total", r))

    def on_step(self, policies: list[Policy], info: StepInfo) -> None:
        if info.step == 0:  # the previous episode's last reward is not ours
            self._seen = [id(getattr(p, "last_reward", None)) for p in policies]
        else:
            self._collect(policies)
            self.scores += info.score[0]
            self.steps += 1
        self.energy_used = info.energy_used[0].copy()

    def finish(self, policies: list[Policy]) -> None:
        self._collect(policies)


def _epsilon(policy: Policy) -> float:
    learner = getattr(policy, "learner", None)
    for name in ("epsilon", "noise_std"):
        value = getattr(learner, name, None)
        if value is not None:
            return float(value() if callable(value) else value)
    return float("nan")


def train(
    scenario: Scenario,
    out: str | Path,
    progress: bool = True,
    command: str | None = None,
    stop_after: int | None = None,
    grouped: bool = True,
) -> dict[str, Any]:
    """Train `scenario.method` for `scenario.episodes` episodes (or stop once `stop_after`
    of them are done, to go on later: the schedules still span all of them); returns the
    last episode's row.

    `grouped` (the default) trains the learners together, one stacked update per step
    (agent/grouped.py for the DDQN methods, agent/maddpg_group.py for MADDPG); False runs
    each agent's own update, for comparison. Both give each agent its own networks, replay
    and optimiser; their results agree to float rounding, and each is bit-for-bit
    reproducible (a resumed run included)."""
    out = Path(out)
    ckpt_dir = out / "checkpoint"
    out.mkdir(parents=True, exist_ok=True)
    n = scenario.world.uavs.count
    command = command or typed_command()
    state_path = out / "progress.json"
    commit = git_commit()  # the code that trains (a resumed run records the last one)
    first = 0
    recovered = recover_save(out)
    if recovered and progress:
        print(f"train: {out}: {recovered}", file=sys.stderr)
    if state_path.is_file() and ckpt_dir.is_dir():
        check_training_folder(out)
        first = episodes_done(state_path, scenario.episodes)
        ckpt = load_checkpoint(
            ckpt_dir,
            expect_method=scenario.method,
            n_agents=n,
            world_model=scenario.world.model_fingerprint(),
        )
        ckpt.refuse_other_reward(scenario.agent)
        policies = ckpt.policies(scenario.agent)
        load_replays(out / "replay", policies)
        if progress:
            print(f"train: resuming {out} after episode {first - 1}", file=sys.stderr)
    else:
        policies = build_policies(scenario, n, learn=True)
    for p in policies:
        p.learning = True
    group = (DdqnGroup.of(policies) or MaddpgGroup.of(policies)) if grouped else None
    rows = _read_rows(out / "curves.csv") if first else []
    end = scenario.episodes if stop_after is None else min(stop_after, scenario.episodes)
    total = max(0, end - first) * scenario.world.steps
    bar = tqdm(total=total, unit="step", disable=not progress, desc=f"train {scenario.method}")
    last: dict[str, Any] = {}
    for episode in range(first, end):
        tracker = EpisodeTracker(n)

        def hook(hub: Coordinator, info: StepInfo, tracker=tracker) -> None:
            tracker.on_step(policies, info)
            if info.step:
                bar.update(1)

        epsilon = _epsilon(policies[0])  # the exploration this episode runs with
        t0 = time.perf_counter()
        run = run_local(
            scenario,
            policies=policies,
            on_step=hook,
            first_episode=episode,
            n_episodes=1,
            group=group,
        )
        tracker.finish(policies)
        summary = run.hub.counters.episode_summaries[-1]
        row = {
            "episode": episode,
            "epsilon": epsilon,
            "energy_efficiency_bits_per_joule": summary["energy_efficiency_bits_per_joule"],
            "coverage_pct": summary["coverage_pct"],
            "connected_users_mean": float(tracker.scores.sum() / max(tracker.steps, 1)),
            "total_energy_j": summary["total_energy_j"],
            "fairness_users": summary["fairness_users"],
            "fairness_load": summary["fairness_load"],
            "deaths": summary["deaths"],
            "reward_mean": float(tracker.rewards.mean()),
            "wall_s": time.perf_counter() - t0,
        }
        for j in range(n):
            row[f"reward_{j}"] = float(tracker.rewards[j])
            row[f"energy_{j}"] = float(tracker.energy_used[j])
            row[f"users_{j}"] = float(tracker.scores[j] / max(tracker.steps, 1))
        rows.append(row)
        done = {"episodes_done": episode + 1, "updated": dt.datetime.now().isoformat()}
        save_training(out, scenario, policies, command, rows, {**done, "commit": commit})
        if (episode + 1) % PLOT_EVERY == 0 or episode + 1 == scenario.episodes:
            plot_curves(rows, n, out / "curves.png", title=f"{scenario.method} on {scenario.name}")
        bar.set_postfix(
            episode=f"{episode + 1}/{scenario.episodes}",
            reward=f"{row['reward_mean']:.1f}",
            ee=f"{row['energy_efficiency_bits_per_joule']:.0f}",
        )
        last = row
    bar.close()
    return last


def save_training(
    out: Path,
    scenario: Scenario,
    policies: list[Policy],
    command: str,
    rows: list[dict[str, Any]],
    progress: dict[str, Any],
) -> None:
    """One episode's save of the training folder `out`, as one commit (the module's
    docstring): staged files, the journal, the renames (progress.json last), no journal."""
    ckpt = save_checkpoint(
        out / "checkpoint",
        policies,
        scenario.to_dict(),
        command,
        scenario.world.model_fingerprint(),
        staged=True,
    )
    names = [f"checkpoint/{p.name}" for p in ckpt] + [f"checkpoint/{MANIFEST}"]
    replays = [f"replay/{p.name}" for p in save_replays(out / "replay", policies, staged=True)]
    _write_rows(out / ("curves.csv" + STAGED), rows)
    (out / ("progress.json" + STAGED)).write_text(json.dumps(progress) + "\n")
    write_manifest(out, ["progress.json", "curves.csv", *replays], staged=True)
    order = [*names, *replays, "curves.csv", MANIFEST, "progress.json"]
    for n in order:  # on disk before the journal that points at them
        _fsync(out / (n + STAGED))
    tmp = out / (JOURNAL + ".tmp")
    tmp.write_text(json.dumps({"format": JOURNAL_FORMAT, "files": order}, indent=1) + "\n")
    _fsync(tmp)
    os.replace(tmp, out / JOURNAL)  # the commit
    _fsync(out)
    _finish(out, order)


def _finish(out: Path, order: list[str]) -> None:
    """Each committed file over its old one, then the journal gone (again after a crash:
    a file already in place has no staged one left)."""
    for n in order:
        staged = out / (n + STAGED)
        if staged.is_file():
            os.replace(staged, out / n)
    for d in {(out / n).parent for n in order}:
        _fsync(d)
    (out / JOURNAL).unlink()


def recover_save(out: Path) -> str | None:
    """What a crash during an episode's save left in `out`, put right before anything is
    read: a committed save (its journal there) finished, an uncommitted one's staged files
    deleted, so the folder is the last committed episode's. Returns what it did, or None.
    A journal that is not this module's is refused in one line naming it."""
    journal = out / JOURNAL
    did = None
    if journal.is_file():
        _finish(out, _read_journal(journal))
        did = "finished the save a crash interrupted (its files were all written)"
    stray = [
        p
        for d in (out, out / "checkpoint", out / "replay")
        if d.is_dir()
        for p in d.iterdir()
        if _is_staged(p.relative_to(out).as_posix())
    ]
    for p in stray:
        p.unlink()
    if stray and did is None:
        did = "discarded the save a crash interrupted before it was complete"
    return did


def _is_staged(name: str) -> bool:
    for suffix in (STAGED + ".tmp", STAGED, ".tmp"):
        if name.endswith(suffix):
            base = name[: -len(suffix)]
            return bool(COMMITTED.fullmatch(base)) or base == JOURNAL
    return False


def _read_journal(path: Path) -> list[str]:
    try:
        j = json.loads(path.read_text(encoding="utf-8"))
        files = j["files"]
        ok = j.get("format") == JOURNAL_FORMAT and isinstance(files, list)
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise CheckpointError(f"{path}: not a readable save journal ({one_line(exc)})") from None
    bad = [f for f in files if not isinstance(f, str) or not COMMITTED.fullmatch(f)] if ok else []
    if not ok or bad or len(set(files)) != len(files):
        raise CheckpointError(
            f"{path}: not a skycell save journal"
            + (f" (names {bad[0]!r:.60}, not a training folder's file)" if bad else "")
        )
    return files


def _fsync(path: Path) -> None:
    """`path` (a file or a folder) on the disk, not only in the page cache: a commit must
    survive a power cut as it survives a killed process."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def training_files(out: Path) -> list[str]:
    """The files of a training folder that a resume reads back (relative to it), beside the
    checkpoint folder, which has its own manifest."""
    names = [n for n in ("progress.json", "curves.csv") if (out / n).is_file()]
    replay = out / "replay"
    if replay.is_dir():
        names += [f"replay/{p.name}" for p in sorted(replay.glob("agent-*.npz"))]
    return names


def check_training_folder(out: Path) -> None:
    """Every file a resume of `out` reads is as its manifest says (or the folder has none and
    --allow-unverified was given): a CheckpointError naming the file otherwise."""
    sums = read_manifest(out)
    if sums is None:
        unverified(out, "progress.json, curves.csv and replay/*.npz")
        return
    if "progress.json" not in sums:
        raise CheckpointError(f"{out / MANIFEST}: does not list progress.json")
    verify_folder(out, training_files(out), sums)


def episodes_done(path: Path, episodes: int) -> int:
    """progress.json's `episodes_done`: an int in 0..episodes, or a one-line refusal."""
    try:
        done = json.loads(path.read_text(encoding="utf-8"))["episodes_done"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"{path}: not a training progress file ({one_line(exc)})") from None
    if type(done) is not int or not 0 <= done <= episodes:
        raise CheckpointError(
            f"{path}: episodes_done = {done!r:.40}: must be an int in 0..{episodes} (the "
            "scenario's episodes)"
        )
    return done


def save_replays(directory: Path, policies: list[Policy], staged: bool = False) -> list[Path]:
    """Each learner's replay buffer, so a resumed run continues exactly where it stopped;
    the paths written (`staged`: at each path + `STAGED`, for save_training to commit)."""
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for p in policies:
        replay = getattr(getattr(p, "learner", None), "replay", None)
        if replay is None:
            continue
        path = directory / f"agent-{p.agent_id:03d}.npz"
        tmp = path.with_name(path.name + (STAGED if staged else ".tmp"))
        with open(tmp, "wb") as f:  # a file, not a name: np.savez would append .npz to it
            np.savez(f, **replay.to_arrays())
        if not staged:
            os.replace(tmp, path)
        paths.append(path)
    return paths


def load_replays(directory: Path, policies: list[Policy]) -> None:
    for p in policies:
        path = directory / f"agent-{p.agent_id:03d}.npz"
        replay = getattr(getattr(p, "learner", None), "replay", None)
        if replay is not None and path.is_file():
            try:
                with np.load(path, allow_pickle=False) as z:
                    replay.load_arrays(dict(z))
            except Exception as exc:  # noqa: BLE001 - any failure to read is the same to the user
                raise CheckpointError(
                    f"{path}: not a readable replay buffer ({one_line(exc)})"
                ) from None


def _write_rows(path: Path, rows: list[dict[str, Any]]) -> None:
    if not rows:
        return
    fields = list(CURVE_FIELDS) + [k for k in rows[-1] if k not in CURVE_FIELDS]
    tmp = path.with_suffix(".tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)
    tmp.replace(path)  # a killed run never leaves a half-written file


def _read_rows(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    try:
        with path.open() as f:  # the episode stays an int: a resumed curves.csv reads as one run's
            return [
                {k: int(v) if k == "episode" else float(v) for k, v in r.items()}
                for r in csv.DictReader(f)
            ]
    except (OSError, ValueError, TypeError) as exc:
        raise CheckpointError(f"{path}: not a learning-curve file ({one_line(exc)})") from None


def plot_curves(rows: list[dict[str, Any]], n: int, path: Path, title: str = "") -> None:
    """The paper's Fig. 4 panels: reward, energy and users per agent, EE, fairness, total
    connected users, against training episode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [r["episode"] for r in rows]
    fig, axes = plt.subplots(2, 3, figsize=(14, 7.5), constrained_layout=True)
    panels = [
        (axes[0, 0], "reward", "episode reward"),
        (axes[0, 1], "energy", "energy used (J)"),
        (axes[0, 2], "users", "users connected (mean per step)"),
    ]
    for ax, prefix, label in panels:
        for j in range(n):
            ax.plot(ep, [r[f"{prefix}_{j}"] for r in rows], lw=1, label=f"UAV {j}")
        ax.set_ylabel(label)
    axes[0, 0].legend(fontsize=7, ncol=2)
    axes[1, 0].plot(ep, [r["energy_efficiency_bits_per_joule"] for r in rows], color="k")
    axes[1, 0].set_ylabel("energy efficiency (bit/J)")
    axes[1, 1].plot(ep, [r["fairness_users"] for r in rows], label="users (Jain over users)")
    axes[1, 1].plot(ep, [r["fairness_load"] for r in rows], label="load (Jain over UAVs)")
    axes[1, 1].set_ylabel("fairness")
    axes[1, 1].legend(fontsize=8)
    axes[1, 2].plot(ep, [r["connected_users_mean"] for r in rows], color="tab:green")
    axes[1, 2].set_ylabel("total connected users (mean per step)")
    for ax in axes.flat:
        ax.set_xlabel("training episode")
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)
