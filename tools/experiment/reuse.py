"""`skycell experiment NAME --reuse-from DIR`: take the finished cells of another campaign that
compute exactly what a cell of this one would, instead of computing them again.

Several experiments share cells: uav-count's 8-UAV points, mobility's Gauss-Markov points and
channel's a2g points all train the same learners on the same 8-UAV paper-gmm world with the
same seeds, so (determinism: same seed, same run) they give the same files. A cell of DIR
stands for a cell of OUT only when all of this holds, checked before anything is copied:

- both campaigns are of the same schema, and the source cell was computed at the commit OUT
  is pinned to (experiment.json's `commit`): other code may compute another result;
- the same method, training seed, user CSV and budget (episodes, steps, evaluation runs,
  greedy marks and runs, evaluation steps);
- the same training and evaluation scenarios, compared field by field as loaded
  (`Scenario.__eq__`): the overrides may be spelled differently (`uavs.count=8` against a
  point that keeps the scenario's 8), the world and the agents they give may not differ.

The copy is what the source's CPU computed (its provenance says which): the same training seed
on another CPU model is another sample of the same training (docs/MODEL.md), as it is for any
cell of a campaign resumed elsewhere. DIR's files are checked against its cells.sha256.json
first. The copy is OUT's cell: its
cell.json is OUT's recipe, its eval.json the source's result with OUT's recipe as `cell` and
`reused_from` saying where it came from (the campaign, the cell folder, the SHA-256 of the
eval.json copied); greedy.csv and curves.csv as they were; never the checkpoint. The
provenance and `cell_wall_s` stay the source's (where and how long it was computed), and the
report says how many cells are reused, so the compute is not counted twice unawares. A cell
of OUT already finished is never replaced; one unfinished (a stopped training) is replaced by
the finished copy, and the count of those is printed.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

from skycell.protocol.config import ConfigError
from skycell.tools.experiment import files, spec
from skycell.tools.experiment.files import MANIFEST, read_json, write_json

BUDGET = ("method", "seed", "csv", "episodes", "steps", "runs", "greedy_every", "greedy_runs",
          "eval_steps")  # fmt: skip


def check_source(src: Path) -> dict[str, Any]:
    """`src`'s experiment.json, or one line saying why it is no campaign to reuse from."""
    if src.is_file() or not (src / MANIFEST).is_file():
        raise ConfigError("--reuse-from", str(src), f"holds no {MANIFEST}: give a campaign folder")
    held = read_json(src / MANIFEST)
    if held.get("schema", 1) != spec.SCHEMA:
        raise ConfigError(
            "--reuse-from",
            str(src),
            f"holds cells of campaign schema {held.get('schema', 1)}; this skycell reads "
            f"schema {spec.SCHEMA}",
        )
    return held


class _Scenarios:
    """Each recipe's training and evaluation scenarios, loaded once."""

    def __init__(self) -> None:
        self.held: dict[tuple, tuple] = {}

    def __call__(self, cell: spec.Cell) -> tuple:
        key = (cell.scenario, tuple(cell.overrides), cell.csv, cell.method, cell.seed,
               cell.episodes, cell.steps, cell.run_steps)  # fmt: skip
        if key not in self.held:
            self.held[key] = (cell.load(), cell.load_eval())
        return self.held[key]


def matches(
    todo: list[spec.Cell], src: Path, commit: str
) -> tuple[dict[Path, str], dict[str, int]]:
    """The cells of `todo` (by folder) that a finished cell of `src` (its folder) computes,
    and how many of `src`'s finished cells were passed over for another commit (by commit):
    the one reason a user is told about when nothing matches."""
    check_source(src)
    folders = files.finished(src)
    files.check(src, folders)
    scenarios = _Scenarios()
    by_budget: dict[tuple, list[tuple[spec.Cell, str]]] = {}
    passed: dict[str, int] = {}
    for folder in folders:
        result = read_json(src / folder / "eval.json")
        if result.get("commit") != commit:
            key = str(result.get("commit", "?"))
            passed[key] = passed.get(key, 0) + 1
            continue
        try:
            cell = spec.Cell(**read_json(src / folder / "cell.json"))
        except TypeError as exc:
            raise ConfigError(
                "--reuse-from", str(src / folder / "cell.json"), f"is no cell recipe ({exc})"
            ) from None
        key = tuple(getattr(cell, k) for k in BUDGET)
        by_budget.setdefault(key, []).append((cell, folder))
    found: dict[Path, str] = {}
    for cell in todo:
        for other, folder in by_budget.get(tuple(getattr(cell, k) for k in BUDGET), []):
            if scenarios(cell) == scenarios(other):
                found[cell.folder] = folder
                break
    return found, passed


def reuse(out: Path, todo: list[spec.Cell], src: Path, hashed: bool) -> tuple[list[spec.Cell], str]:
    """Copy into `out` every cell of `todo` that a finished cell of `src` computes; returns
    the cells still to compute and a line saying what was reused."""
    from skycell.agent.checkpoint import sha256_file

    commit = read_json(out / MANIFEST).get("commit", "")
    found, passed = matches(todo, src, commit)
    experiment = read_json(src / MANIFEST).get("experiment")
    replaced = 0
    for cell in todo:
        folder = found.get(cell.folder)
        if folder is None:
            continue
        dest = out / cell.folder
        if dest.exists():  # unfinished (todo): its stopped training gives way to the copy
            shutil.rmtree(dest)
            replaced += 1
        dest.mkdir(parents=True)
        result = read_json(src / folder / "eval.json")
        result["cell"] = cell.recipe()
        result["reused_from"] = {
            "experiment": experiment,
            "campaign": str(src),
            "cell": folder,
            "eval_sha256": sha256_file(src / folder / "eval.json"),
        }
        for name in ("greedy.csv", "curves.csv"):
            if (src / folder / name).is_file():
                shutil.copy2(src / folder / name, dest / name)
        write_json(dest / "cell.json", cell.recipe())
        write_json(dest / "eval.json", result)  # last: the mark of a finished cell
        if hashed:
            files.record(out, cell.folder)
    rest = [c for c in todo if c.folder not in found]
    line = (
        f"experiment: {len(found)} cell(s) reused from {src} (experiment {experiment!r}, "
        f"commit {commit[:12]}), {replaced} of them replacing an unfinished training; "
        f"{len(rest)} to compute"
    )
    if passed:
        at = ", ".join(f"{n} at {c[:12]}" for c, n in sorted(passed.items()))
        line += (
            f"; passed over for another commit: {at} (a cell is reused only from the commit "
            "this campaign runs: run it from a worktree of that commit to reuse them)"
        )
    return rest, line
