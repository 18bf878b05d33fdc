"""Checkpoints: one file per agent, because each agent is its own process and loads only its own.

A file (`agent-007.pt`, a `torch.save` of a plain dict, loadable with `weights_only=True`)
holds what resumes or evaluates a learner bit-for-bit: weights, target weights, optimiser
state, counters (env steps, gradient steps, episode, epsilon / noise) and RNG states, but not
the replay buffer (10,000 transitions x 8 agents would dwarf the weights, and evaluation
never needs it). Alongside: method, state size, number of agents, the agent's seed, the
learners' hyperparameters, the scenario and the command line that trained it, and the world
model's fingerprint (the model version, channel and energy models it was trained on; a plain
dict the scenario loader computes, so `agent/` never imports the hub), so a checkpoint
explains itself and a mismatched one is refused with the reason.

Integrity: `manifest.json` beside the files holds each file's SHA-256, written at save and
checked at load before a file is unpickled, so a flipped bit or an edited file is refused with
the file's name instead of loading as other weights; every floating-point value of a learner's
state must be finite (a NaN weight is refused naming the tensor). A folder without a manifest
(written before manifests existed, or with it deleted) is refused unless the user passes
`--allow-unverified` (`UNVERIFIED_FLAG`; the command line carries it to the processes it starts
in `UNVERIFIED_ENV`): then it loads with a warning that it cannot be checked. The same manifest
format covers a training folder's own files (`skycell train --out`: progress.json, curves.csv,
replay/*.npz; tools/learn/train.py), so every file read back is checked before it is read. Every
refusal is one line naming the file.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import os
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from skycell.agent.config import OLD_NEIGHBOURS, REWARD_FIELD, AgentConfig, reward_of
from skycell.agent.maddpg import state_form
from skycell.agent.methods import ALIASES, make_policy
from skycell.agent.policy import Policy
from skycell.protocol import atomic
from skycell.protocol.config import from_mapping, to_mapping

FORMAT = "skycell-agent-checkpoint"
VERSION = 1
_NAME = re.compile(r"^agent-(\d+)\.pt$")
MANIFEST = "manifest.json"
MANIFEST_FORMAT = "skycell-checkpoint-manifest"
UNVERIFIED_FLAG = "--allow-unverified"
UNVERIFIED_ENV = "SKYCELL_ALLOW_UNVERIFIED"  # "1": the flag was given (tools/cli.py sets it)
STAGED = ".next"  # a file written but not yet committed (save_checkpoint(staged=True))

log = logging.getLogger("skycell.agent.checkpoint")


class CheckpointError(ValueError):
    """A checkpoint that is missing, damaged, or does not fit what the caller runs."""


def agent_file(directory: str | Path, agent_id: int) -> Path:
    return Path(directory) / f"agent-{agent_id:03d}.pt"


def policy_state(
    policy: Policy,
    scenario: dict,
    command: str,
    world_model: dict | None = None,
    flight: bool = False,
) -> dict[str, Any]:
    learner = getattr(policy, "learner", None)
    cfg = getattr(policy, "cfg", None)
    if learner is not None:
        learned = learner.flight_state() if flight else learner.learner_state()
    else:
        learned = {}
    return {
        "format": FORMAT,
        "version": VERSION,
        "method": policy.method,
        "agent_id": policy.agent_id,
        "n_agents": policy.n_agents,
        "seed": policy.seed,
        "state_size": int(getattr(policy, "state_size", 0)),
        "learner": learned,
        "hyperparameters": to_mapping(cfg) if cfg is not None else {},
        "scenario": scenario,
        "world_model": world_model or {},
        "command": command,
        "torch": str(torch.__version__),
    }


def save_checkpoint(
    directory: str | Path,
    policies: Sequence[Policy],
    scenario: dict,
    command: str,
    world_model: dict | None = None,
    flight: bool = False,
    staged: bool = False,
) -> list[Path]:
    """Write one file per policy (written to a temporary name, then renamed, so a crash never
    leaves a half-written checkpoint that loads). `flight`: only what flies (the learners'
    `flight_state`: the acting network, no targets, critics or optimiser state), as the
    shipped agents are kept; such a checkpoint cannot be trained on.

    `staged`: every file, the manifest included, is left at its name + `STAGED` for the
    caller to rename into place once everything else it saves is written too (tools/learn/train.py
    commits a training folder's files together, so a crash leaves the old set or the new
    one, never a mix); the paths returned are still the final ones."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    sums = read_manifest(d) or {}
    paths = []
    for p in policies:
        path = agent_file(d, p.agent_id)
        state = policy_state(p, scenario, command, world_model, flight)
        if staged:  # renamed in by the save's commit (tools/learn/train.py)
            tmp = path.with_suffix(".pt.next")
            torch.save(state, tmp)
            sums[path.name] = sha256_file(tmp)
        else:
            with atomic.atomic_path(path) as tmp:
                torch.save(state, tmp)
                sums[path.name] = sha256_file(tmp)
        paths.append(path)
    write_sums(d / (MANIFEST + (STAGED if staged else "")), sums)
    return paths


def write_sums(path: Path, sums: dict[str, str], fmt: str = MANIFEST_FORMAT) -> None:
    """A manifest at `path` ({"format": fmt, "sha256": sums}), written under a temporary name
    and renamed (tools/experiment/files.py writes a campaign's with its own `fmt`)."""
    atomic.write_text(path, json.dumps({"format": fmt, "sha256": sums}, indent=1) + "\n")


def allow_unverified() -> bool:
    """Whether the user passed --allow-unverified (to this process or the one that started
    it)."""
    return os.environ.get(UNVERIFIED_ENV) == "1"


def write_manifest(directory: str | Path, names: Sequence[str], staged: bool = False) -> Path:
    """`directory`'s manifest.json with the SHA-256 of each of `names` (paths relative to
    it, forward slashes), written under a temporary name and renamed. `staged`: the files are
    still at their name + `STAGED`, and so is the manifest written (save_checkpoint's)."""
    d = Path(directory)
    suffix = STAGED if staged else ""
    sums = {n: sha256_file(d / (n + suffix)) for n in names}
    write_sums(d / (MANIFEST + suffix), sums)
    return d / (MANIFEST + suffix)


def unverified(d: Path, what: str, allow: bool | None = None) -> None:
    """A folder `d` without a manifest: refused, naming the flag that loads it anyway; with
    the flag, a warning."""
    if allow is None:
        allow = allow_unverified()
    if not allow:
        raise CheckpointError(
            f"{d}: no {MANIFEST}, so {what} cannot be checked for damage or changes: refused "
            f"(give {UNVERIFIED_FLAG} to load it anyway; saving it again adds one)"
        )
    log.warning(
        "%s: no %s (%s given): its files are not checked for damage; save it again to add one",
        d,
        MANIFEST,
        UNVERIFIED_FLAG,
    )


def verify_folder(d: Path, names: Sequence[str], sums: dict[str, str]) -> None:
    """Every one of `names` (relative to `d`) as the manifest `sums` says, and nothing the
    manifest lists missing: one CheckpointError naming the first file that is not."""
    for n in names:
        _verify(d / n, sums, n)
    gone = sorted(n for n in sums if not (d / n).is_file())
    if gone:
        raise CheckpointError(f"{d / gone[0]}: listed in {MANIFEST} but missing")


def one_line(exc: BaseException, limit: int = 160) -> str:
    """An exception's type and first line, at most `limit` characters (torch's and numpy's
    own messages run over several lines)."""
    text = str(exc).strip().splitlines()
    first = text[0] if text else ""
    if len(first) > limit:
        first = first[: limit - 3] + "..."
    return f"{type(exc).__name__}: {first}" if first else type(exc).__name__


def sha256_file(path: Path) -> str:
    """The file's SHA-256, hex."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_manifest(
    d: Path, name: str = MANIFEST, fmt: str = MANIFEST_FORMAT, what: str = "checkpoint"
) -> dict[str, str] | None:
    """File name -> SHA-256 from `d`'s manifest (`name`, of format `fmt`: a `what`
    manifest); None where there is none (an older save)."""
    path = d / name
    if not path.is_file():
        return None
    try:
        m = json.loads(path.read_text())
        sums = m["sha256"]
        ok = m.get("format") == fmt and isinstance(sums, dict)
    except (ValueError, KeyError, TypeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{path}: not a readable {what} manifest ({one_line(exc)})") from None
    if not ok or not all(isinstance(v, str) for v in sums.values()):
        raise CheckpointError(f"{path}: not a skycell {what} manifest")
    return sums


def _verify(path: Path, sums: dict[str, str] | None, name: str | None = None) -> None:
    """Refuses a file whose SHA-256 is not the manifest's (or that the manifest lacks);
    `name`: its key there (default: the file's name)."""
    if sums is None:
        return
    want = sums.get(name or path.name)
    if want is None:
        raise CheckpointError(
            f"{path}: not in {MANIFEST} (saved apart from the others, or added by hand)"
        )
    try:
        have = sha256_file(path)
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot read it ({exc.strerror})") from None
    if have != want:
        raise CheckpointError(
            f"{path}: checksum mismatch: SHA-256 {have[:16]}..., {MANIFEST} says "
            f"{want[:16]}...: the file is damaged or was changed since it was saved"
        )


def _floats(v: Any, where: str) -> Iterator[tuple[str, Any]]:
    """(dotted name, value) of every float tensor and float in a learner's nested state."""
    if isinstance(v, torch.Tensor):
        if v.is_floating_point() or v.is_complex():
            yield where, v
    elif isinstance(v, float):
        yield where, v
    elif isinstance(v, dict):
        for k, x in v.items():
            yield from _floats(x, f"{where}.{k}")
    elif isinstance(v, list | tuple):
        for i, x in enumerate(v):
            yield from _floats(x, f"{where}[{i}]")


def _check_finite(path: Path, st: dict[str, Any]) -> None:
    for name, v in _floats(st.get("learner", {}), "learner"):
        bad = not math.isfinite(v) if isinstance(v, float) else not bool(torch.isfinite(v).all())
        if bad:
            raise CheckpointError(
                f"{path}: {name} holds non-finite values (NaN or inf): refused, it would fly "
                "as garbage; retrain or resume from an earlier checkpoint"
            )


@dataclass
class Checkpoint:
    directory: Path
    method: str
    n_agents: int
    state_size: int
    agents: dict[int, dict[str, Any]]

    @property
    def scenario(self) -> dict:
        return next(iter(self.agents.values()))["scenario"]

    @property
    def command(self) -> str:
        return next(iter(self.agents.values()))["command"]

    @property
    def world_model(self) -> dict:
        """The world model it was trained on; {"world_model": 1} for a checkpoint written
        before fingerprints existed (world v1 had none)."""
        return next(iter(self.agents.values())).get("world_model") or {"world_model": 1}

    def check_world_model(self, world_model: dict, allow_mismatch: bool = False) -> list[str]:
        """The differences between the world model it was trained on and `world_model`
        (dotted key: checkpoint value, this run's value); a CheckpointError naming them
        unless `allow_mismatch`, in which case the caller warns with the list."""
        diffs = _diff(self.world_model, world_model)
        if diffs and not allow_mismatch:
            raise CheckpointError(
                f"{self.directory}: trained on another world model: "
                + "; ".join(diffs)
                + " (retrain on this one, or pass --allow-model-mismatch to run it anyway)"
            )
        return diffs

    @property
    def flight(self) -> bool:
        """Only what flies (save_checkpoint(flight=True)): it cannot go on learning."""
        return any(st["learner"].get("flight") for st in self.agents.values())

    def refuse_learning(self) -> None:
        """A CheckpointError when this checkpoint cannot learn (a flight checkpoint)."""
        if self.flight:
            raise CheckpointError(
                f"{self.directory}: a flight checkpoint (the acting networks only: no target "
                "networks, critics or optimiser state), so it flies but cannot learn; train "
                "from the full checkpoint `skycell train --out` wrote, or drop --learn"
            )

    @property
    def reward(self) -> str:
        """The reward it learnt with, by name: `agent.reward` for the DDQN methods,
        `agent.maddpg.reward` for MADDPG. Checkpoints saved before rewards were a choice
        learnt the paper's ("paper"; MADDPG: "interference-free")."""
        return reward_of(self.method, next(iter(self.agents.values()))["hyperparameters"] or {})

    @property
    def neighbours(self) -> str:
        """CMAD-DDQN's view of a neighbour it learnt with (`agent.state.neighbours`); the
        paper's distance form for a checkpoint saved before that was a choice."""
        hyper = next(iter(self.agents.values()))["hyperparameters"] or {}
        return str((hyper.get("state") or {}).get("neighbours", OLD_NEIGHBOURS))

    def refuse_other_reward(self, cfg: AgentConfig) -> None:
        """A CheckpointError when this run would go on learning with another reward than the
        one the networks learnt (their values estimate that reward's return, not this one's),
        or, for CMAD-DDQN, with another state form (its first layer reads the other one)."""
        if self.method == "cmad" and cfg.state.neighbours != self.neighbours:
            raise CheckpointError(
                f"{self.directory}: learnt with agent.state.neighbours = {self.neighbours!r}, "
                f"this run sets {cfg.state.neighbours!r}: a learner goes on only with the state "
                f"it learnt (set agent.state.neighbours = {self.neighbours!r}, or train anew)"
            )
        wanted = reward_of(self.method, to_mapping(cfg))
        if wanted != self.reward:
            name = "agent." + ".".join(REWARD_FIELD[self.method][0])
            raise CheckpointError(
                f"{self.directory}: learnt with {name} = {self.reward!r}, this run sets "
                f"{wanted!r}: a learner goes on only with the reward it learnt (set {name} = "
                f"{self.reward!r}, or train anew)"
            )

    def config(self) -> AgentConfig:
        hyper = next(iter(self.agents.values()))["hyperparameters"]
        cfg = from_mapping(AgentConfig, hyper) if hyper else AgentConfig()
        cfg.state.neighbours = self.neighbours  # the default changed; the checkpoint's holds
        return cfg

    def policy(self, agent_id: int, cfg: AgentConfig | None = None) -> Policy:
        """Agent `agent_id`'s policy with its learner state restored (learning off). `cfg`
        defaults to the hyperparameters it was trained with."""
        if agent_id not in self.agents:
            raise CheckpointError(
                f"{self.directory}: no checkpoint for agent {agent_id} (has {sorted(self.agents)})"
            )
        st = self.agents[agent_id]
        cfg = cfg or self.config()
        if self.method == "maddpg":  # the networks' own form, whatever the run sets
            form = state_form(st["learner"])
            cfg = dataclasses.replace(cfg, maddpg=dataclasses.replace(cfg.maddpg, action_form=form))
        if self.method == "cmad":  # the same for CMAD-DDQN's view of its neighbours
            view = dataclasses.replace(cfg.state, neighbours=self.neighbours)
            cfg = dataclasses.replace(cfg, state=view)
        pol = make_policy(self.method, agent_id, self.n_agents, st["seed"], cfg)
        if getattr(pol, "state_size", 0) != self.state_size:
            raise CheckpointError(
                f"{self.directory}: state size differs: checkpoint {self.state_size}, "
                f"this configuration builds {pol.state_size}"
            )
        learner = getattr(pol, "learner", None)
        if learner is not None:
            learner.load_learner_state(st["learner"])
        return pol

    def policies(self, cfg: AgentConfig | None = None) -> list[Policy]:
        return [self.policy(j, cfg) for j in sorted(self.agents)]


def _diff(have: dict, want: dict, prefix: str = "") -> list[str]:
    out = []
    for key in sorted(set(have) | set(want)):
        a, b = have.get(key, _ABSENT), want.get(key, _ABSENT)
        name = f"{prefix}{key}"
        if isinstance(a, dict) and isinstance(b, dict):
            out.extend(_diff(a, b, name + "."))
        elif a != b:
            out.append(f"{name}: checkpoint {_show(a)}, this run {_show(b)}")
    return out


_ABSENT = object()


def _show(v: Any) -> str:
    return "(none)" if v is _ABSENT else repr(v)


def _read(path: Path, sums: dict[str, str] | None = None) -> dict[str, Any]:
    _verify(path, sums)
    try:
        st = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any failure to read is the same to the user
        raise CheckpointError(f"{path}: not a readable checkpoint ({one_line(exc)})") from None
    if not isinstance(st, dict) or st.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a skycell agent checkpoint")
    if st.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint version {st.get('version')!r}, need {VERSION}")
    for key, tp in _FIELDS.items():
        if not isinstance(st.get(key), tp) or isinstance(st.get(key), bool):
            raise CheckpointError(
                f"{path}: field {key!r} is {st.get(key)!r:.60}, not a {tp.__name__}"
            )
    _check_finite(path, st)
    return st


_FIELDS = {"method": str, "agent_id": int, "n_agents": int, "state_size": int, "seed": int,
           "learner": dict, "scenario": dict}  # fmt: skip


def load_checkpoint(
    directory: str | Path,
    expect_method: str | None = None,
    n_agents: int | None = None,
    state_size: int | None = None,
    agents: Sequence[int] | None = None,
    world_model: dict | None = None,
    allow_model_mismatch: bool = False,
    allow_unverified: bool | None = None,
) -> Checkpoint:
    """Read the files in `directory` (all of them, or only `agents`: an agent process reads
    its own) and refuse, naming what differs, a method, fleet size, state size or world model
    (unless `allow_model_mismatch`) other than expected, or a set of files that disagree
    among themselves. A directory that holds a `checkpoint/` folder (what `skycell train
    --out` writes) stands for that folder. One without a manifest is refused unless
    `allow_unverified` (None: whether --allow-unverified was given)."""
    d = Path(directory)
    if not d.is_dir():
        raise CheckpointError(f"{d}: no such checkpoint directory")
    if (d / "checkpoint").is_dir() and not any(_NAME.match(p.name) for p in d.iterdir()):
        d = d / "checkpoint"
    if agents is None:
        files = sorted(p for p in d.iterdir() if _NAME.match(p.name))
    else:
        files = [agent_file(d, j) for j in agents]
        missing = [str(f.name) for f in files if not f.is_file()]
        if missing:
            raise CheckpointError(f"{d}: missing {', '.join(missing)}")
    if not files:
        raise CheckpointError(f"{d}: holds no agent-NNN.pt files")
    sums = read_manifest(d)
    if sums is None:
        unverified(d, "its agent-NNN.pt files", allow_unverified)
    states = {}
    for f in files:
        st = _read(f, sums)
        states[int(st["agent_id"])] = st
    first = states[min(states)]
    for j, st in states.items():
        for key in ("method", "n_agents", "state_size"):
            if st[key] != first[key]:
                raise CheckpointError(
                    f"{d}: files disagree on {key}: agent {min(states)} has {first[key]!r}, "
                    f"agent {j} has {st[key]!r}"
                )
    ck = Checkpoint(d, first["method"], first["n_agents"], first["state_size"], states)
    problems = []
    if expect_method is not None and ALIASES.get(expect_method, expect_method) != ck.method:
        problems.append(f"method: checkpoint has {ck.method!r}, expected {expect_method!r}")
    if n_agents is not None and n_agents != ck.n_agents:
        problems.append(f"number of agents: checkpoint has {ck.n_agents}, expected {n_agents}")
    if state_size is not None and state_size != ck.state_size:
        problems.append(f"state size: checkpoint has {ck.state_size}, expected {state_size}")
    if problems:
        raise CheckpointError(f"{d}: checkpoint does not fit: " + "; ".join(problems))
    if world_model is not None:
        ck.check_world_model(world_model, allow_model_mismatch)
    if agents is None and sorted(states) != list(range(ck.n_agents)):
        have = sorted(states)
        raise CheckpointError(f"{d}: {ck.n_agents} agents expected, files for agents {have}")
    return ck
