"""`skycell ship OUT`: make a trained run one of the agents the project ships.

It reads the checkpoint that `skycell train --out OUT` wrote, evaluates it greedily on seeded
runs that training never saw (tools/learn/evaluate.py; the random, hover and spread policies on the
very same runs beside it, so the comparison is paired), and writes
`checkpoints/<scenario>/<reward set>/<method>/` (the set the reward it learnt with belongs to,
agent/shipped.py REWARD_SETS):
- the agents' files as they fly, `save_checkpoint(flight=True)` (agent/checkpoint.py): the
  acting networks only, no targets, critics or optimiser state, so MADDPG's eight agents take
  a fraction of a megabyte instead of 8 MB; with the manifest of checksums;
- `shipped.json` (agent/shipped.py): the reward, the exact train and ship commands as a user
  types them and their commits, the scenario, the world-model fingerprint, the episodes and
  every evaluation with its 95 % CI.
`skycell up`, `skycell agent` and the Docker image then fly them wherever the run fits
(agent/shipped.py says what "fits" means).
"""

from __future__ import annotations

import datetime as dt
import json
import shutil
import sys
from pathlib import Path
from typing import Any

from skycell.agent import shipped
from skycell.agent.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from skycell.hub.recording.identity import git_commit
from skycell.tools.args import typed_command
from skycell.tools.learn.evaluate import evaluate
from skycell.tools.summary import METRIC_KEYS

EVAL_KEYS = (*METRIC_KEYS, "overhead_bits_per_uav_step")  # what shipped.json records
REFERENCES = ("random", "hover", "spread")  # evaluated beside it on the same runs


def _figures(ev: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {"runs": ev["runs"], "seed": ev["seed"], "steps": ev["steps"]}
    for k in EVAL_KEYS:
        out[k] = {"mean": ev[k], "ci95": ev.get(f"{k}_ci95", 0.0)}
    return out


def ship(
    train_out: str | Path,
    dest: str | Path | None = None,
    runs: int = 100,
    seed: int | None = None,
    progress: bool = True,
    steps: int | None = None,
) -> Path:
    """Evaluate the checkpoint in `train_out` (on episodes of `steps` steps, default the
    training's) and write it under `dest` (default: the package's checkpoints folder);
    returns the folder written."""
    from skycell.tools import scenario as sc

    if runs < 1:
        raise ValueError(f"--runs {runs}: must be >= 1")
    src = Path(train_out)
    ck = load_checkpoint(src)
    if steps is not None and steps < 1:
        raise ValueError(f"--steps {steps}: must be >= 1")
    length = [f"steps={steps}"] if steps is not None else []
    scenario = sc.load(data=ck.scenario, overrides=length)
    scenario.method = ck.method
    ck.check_world_model(scenario.world.model_fingerprint())
    policies = ck.policies()
    trained = evaluate(scenario, policies, runs=runs, seed=seed, progress=progress)
    references = {}
    for method in REFERENCES:  # the same seeded runs, so every comparison is paired
        ref = sc.load(data=ck.scenario, overrides=length)
        ref.method = method
        references[method] = evaluate(ref, None, runs=runs, seed=trained["seed"], progress=progress)
    reward = shipped.reward_of(ck.method, ck.scenario)
    progress_file = src / "progress.json"
    done = json.loads(progress_file.read_text()) if progress_file.is_file() else {}
    episodes = done.get("episodes_done")
    base = Path(dest) if dest is not None else shipped.root()
    folder = base / scenario.name / shipped.set_of(ck.method, reward) / ck.method
    tmp = folder.with_name(folder.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    save_checkpoint(tmp, policies, ck.scenario, ck.command, ck.world_model, flight=True)
    info = {
        "format": shipped.SHIPPED_FORMAT,
        "method": ck.method,
        "reward": reward,
        "reward_set": folder.parent.name,
        "train_command": ck.command,
        "commit": git_commit(),
        "train_commit": done.get("commit", "unknown"),
        "shipped_utc": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "episodes": episodes,
        "steps_per_episode": ck.scenario["world"]["steps"],
        "scenario": ck.scenario,
        "world_model": ck.world_model,
        "evaluation": _figures(trained),
        "random_on_the_same_runs": _figures(references["random"]),
        "references_on_the_same_runs": {m: _figures(ev) for m, ev in references.items()},
        "ship_command": typed_command(),
    }
    (tmp / shipped.SHIPPED_INFO).write_text(json.dumps(info, indent=1, sort_keys=True) + "\n")
    if folder.exists():
        shutil.rmtree(folder)
    tmp.rename(folder)
    return folder


def cmd_ship(args: Any) -> int:
    try:
        folder = ship(
            args.train_out, args.dest, args.runs, args.eval_seed, not args.quiet, args.steps
        )
    except (CheckpointError, ValueError) as exc:
        print(f"skycell ship: {exc}", file=sys.stderr)
        return 2
    info = json.loads((folder / shipped.SHIPPED_INFO).read_text())
    ev, refs = info["evaluation"], info["references_on_the_same_runs"]
    key = "energy_efficiency_bits_per_joule"
    beside = ", ".join(f"{m} {r[key]['mean']:,.0f}" for m, r in refs.items())
    print(
        f"shipped {info['method']} (reward {info['reward']!r}) to {folder}: EE "
        f"{ev[key]['mean']:,.0f} ± {ev[key]['ci95']:,.0f} bit/J ({beside}) over "
        f"{ev['runs']} runs; coverage {ev['coverage_pct']['mean']:.1f} %"
    )
    return 0


def register(sub: Any) -> None:
    from skycell.tools.args import positive_int, runs_int

    p = sub.add_parser("ship", help="evaluate a trained run and make it one of the shipped agents")
    p.add_argument("train_out", help="the folder `skycell train --out` wrote")
    p.add_argument("--dest", default=None, help="default: the package's checkpoints/ folder")
    p.add_argument("--runs", type=runs_int, default=100, help="evaluation runs (default 100)")
    p.add_argument(
        "--eval-seed",
        type=int,
        default=None,
        help="run r is seeded EVAL_SEED + r (default: scenario seed + 1000000)",
    )
    p.add_argument("--steps", type=positive_int, default=None,
                   help="steps per evaluation episode (default: the training's)")  # fmt: skip
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_ship)
