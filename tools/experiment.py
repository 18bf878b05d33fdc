"""`skycell experiment NAME --schedule smoke|cpu|paper`: the paper's comparisons, trained and
evaluated end to end, cell by cell, resumable.

The experiments are files (`experiments/*.toml`, tools/experiment_spec.py): `uav-count` (Fig.
5-6), `mobility` (Fig. 7), `cmad-mobility` (Fig. 8), `channel` (not in the paper: does the
ranking depend on the channel model?) and `dublin` (the Drumcondra positions, `--csv PATH`).
A cell is (point, method, training seed): `skycell train` into `OUT/cells/POINT/METHOD/seed-K/`
with a greedy evaluation of the agents every `greedy_every` episodes (`greedy.csv`, the
markers of the learning curves), then `skycell eval` on the point's evaluation runs
(`eval.json`, written last: a cell with one is done and never recomputed; one without resumes
where its training stopped, since train() resumes from its folder). `--workers N` runs
independent cells in N processes (spawned, one torch thread each), training seed by training
seed, longest first within one. `--report-only` computes nothing: it rewrites the tables,
figures and report from the cells already done (a campaign folder committed under results/
rebuilds on any machine without its checkpoints).

`OUT/experiment.json` says whose cells a folder holds: another experiment's or another
schedule's folder, or a non-empty folder that is no experiment's, is refused before anything is
written. Outputs (tools/experiment_report.py): `cells.csv` (one row per cell), `summary.csv`
(over training seeds: mean, IQM, bootstrap interval), the figures, the learning curves and
`report.md`.
"""

from __future__ import annotations

import datetime as dt
import json
import multiprocessing
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

from skycell.hub.recording.identity import git_commit
from skycell.protocol.config import ConfigError
from skycell.tools import experiment_report as report
from skycell.tools import experiment_spec as spec
from skycell.tools.experiment_claims import report_markdown

MANIFEST = "experiment.json"
# what a campaign folder commits per finished cell (results/README.md): enough to resume
# (a cell with eval.json is never recomputed) and to rebuild every table and figure; never
# its checkpoint, replay buffers or plots
COMMITTED = ("cell.json", "eval.json", "greedy.csv", "curves.csv")
TABLES = ("cells.csv", "summary.csv", "report.md")
GREEDY_FIELDS = (
    "episode",
    "runs",
    "seed",
    "energy_efficiency_bits_per_joule",
    "energy_efficiency_bits_per_joule_ci95",
    "coverage_pct",
    "coverage_pct_ci95",
    "total_energy_j",
    "fairness_users",
    "fairness_load",
)


def provenance(commit: str) -> dict[str, str]:
    """Where a cell was computed: only these columns may differ between two runs of one cell."""
    import platform

    import torch

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "commit": commit,
        "cpu": cpu,
        "node": platform.node(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "device": "cpu",
    }


def prepare_out(out: Path, exp: spec.Experiment, schedule: str, commit: str) -> None:
    """Claim `out` for (experiment, schedule), or refuse it naming whose cells it holds;
    nothing is written unless the folder is new, empty or already this run's."""
    manifest = out / MANIFEST
    if manifest.is_file():
        held = read_json(manifest)
        if held.get("schema", 1) != spec.SCHEMA:
            raise ConfigError(
                "--out",
                str(out),
                f"holds cells of campaign schema {held.get('schema', 1)} (commit "
                f"{held.get('commit', '?')}); this skycell reads and writes schema {spec.SCHEMA}: "
                "give a new folder, or run the commit that wrote it",
            )
        if (held.get("experiment"), held.get("schedule")) != (exp.name, schedule):
            raise ConfigError(
                "--out",
                str(out),
                f"holds the cells of experiment {held.get('experiment')!r} at schedule "
                f"{held.get('schedule')!r}, not {exp.name!r} at {schedule!r}; allowed: a new or "
                "empty folder, or this folder's own experiment and schedule",
            )
        return
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ConfigError(
            "--out",
            str(out),
            f"is not empty and holds no {MANIFEST} (not an experiment's folder); allowed: a new "
            "or empty folder, or one an earlier `skycell experiment` wrote",
        )
    out.mkdir(parents=True, exist_ok=True)
    data = {
        "experiment": exp.name,
        "schedule": schedule,
        "source": exp.source,
        "created": dt.datetime.now().isoformat(timespec="seconds"),
        "commit": commit,
        "schema": spec.SCHEMA,
    }
    manifest.write_text(json.dumps(data, indent=1) + "\n")


def check_cell_folder(out: Path, cell: spec.Cell) -> None:
    """A cell folder made by another recipe (another scenario, override, CSV or budget) is
    refused by name rather than resumed or overwritten."""
    path = out / cell.folder / "cell.json"
    if path.is_file():
        held = read_json(path)
        if held != cell.recipe():
            diff = sorted(k for k in cell.recipe() if held.get(k) != cell.recipe()[k])
            raise ConfigError(
                "--out",
                str(out / cell.folder),
                "holds a cell made with other " + ", ".join(diff) + "; give a new folder",
            )


def read_json(path: Path) -> Any:
    """A campaign file's JSON, or one line naming the file when it is damaged (a cell's
    eval.json is what marks it done: delete the cell's folder to compute it again)."""
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(
            "--out",
            str(path),
            f"is damaged ({type(exc).__name__}: {str(exc).splitlines()[0][:120]}); delete "
            "its cell folder to compute the cell again",
        ) from None


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    tmp.replace(path)  # a killed run never leaves a half-written file


def _episodes_done(folder: Path, episodes: int) -> int:
    """How far the cell's training got (tools/train.py's own check of progress.json)."""
    from skycell.tools.train import episodes_done

    path = folder / "progress.json"
    return episodes_done(path, episodes) if path.is_file() else 0


def _read_greedy(path: Path) -> list[dict[str, float]]:
    import csv

    if not path.is_file():
        return []
    with path.open() as f:
        try:
            return [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
        except (TypeError, ValueError, csv.Error) as exc:
            raise ConfigError(
                "--out", str(path), f"is damaged ({exc}); delete its cell folder to redo it"
            ) from None


def _write_greedy(path: Path, rows: list[dict[str, float]]) -> None:
    import csv

    tmp = path.with_suffix(".tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(GREEDY_FIELDS))
        w.writeheader()
        w.writerows(rows)
    tmp.replace(path)


def _policies(scenario, folder: Path, episodes_done: int):
    from skycell.agent.checkpoint import load_checkpoint
    from skycell.tools.local_swarm import build_policies

    if episodes_done == 0:  # the untrained agents training starts from (same seeds)
        return build_policies(scenario, scenario.world.uavs.count, learn=False)
    ck = load_checkpoint(
        folder / "checkpoint",
        expect_method=scenario.method,
        n_agents=scenario.world.uavs.count,
        world_model=scenario.world.model_fingerprint(),
    )
    return ck.policies(scenario.agent)


def run_cell(recipe: dict[str, Any], out: str, commit: str) -> dict[str, Any]:
    """Train (resuming), evaluate greedily along the way, evaluate; returns eval.json's data.
    Runs in a worker process: everything it needs comes as plain data."""
    from skycell.tools.evaluate import evaluate
    from skycell.tools.train import train

    cell = spec.Cell(**recipe)
    folder = Path(out) / cell.folder
    greedy_path = folder / "greedy.csv"
    greedy = _read_greedy(greedy_path)  # damage refused before anything is written
    folder.mkdir(parents=True, exist_ok=True)
    _write_json(folder / "cell.json", cell.recipe())
    scenario = cell.load()
    eval_scenario = cell.load_eval()  # the same world, run for the evaluation's steps
    t0 = time.perf_counter()
    policies = None
    if cell.learner:
        command = (
            f"skycell experiment {cell.experiment} --schedule {cell.schedule} --out {out} "
            f"(cell {cell.point}/{cell.method}/seed-{cell.seed})"
        )
        marks = sorted({*range(0, cell.episodes, cell.greedy_every), cell.episodes})
        for mark in marks:
            if _episodes_done(folder, cell.episodes) < mark:
                train(scenario, folder, progress=False, command=command, stop_after=mark)
            if any(int(r["episode"]) == mark for r in greedy):
                continue
            res = evaluate(
                eval_scenario,
                _policies(scenario, folder, mark),
                runs=cell.greedy_runs,
                seed=cell.greedy_seed(scenario),
                progress=False,
            )
            greedy.append({"episode": mark, **{k: res[k] for k in GREEDY_FIELDS[1:]}})
            _write_greedy(greedy_path, greedy)
        policies = _policies(scenario, folder, cell.episodes)
    result = evaluate(
        eval_scenario, policies, runs=cell.runs, seed=cell.eval_seed(scenario), progress=False
    )
    result.update(
        cell=cell.recipe(),
        commit=commit,
        provenance=provenance(commit),
        eval_seeds=[cell.eval_seed(scenario), cell.eval_seed(scenario) + cell.runs - 1],
        cell_wall_s=time.perf_counter() - t0,
        finished=dt.datetime.now().isoformat(timespec="seconds"),
    )
    _write_json(folder / "eval.json", result)
    return result


def _init_worker() -> None:
    os.environ["OMP_NUM_THREADS"] = "1"
    import torch

    torch.set_num_threads(1)


def _run_task(task: tuple[dict[str, Any], str, str]) -> dict[str, Any]:
    return run_cell(*task)


class Progress:
    """A tqdm bar over the cells, weighted by their cost so the ETA means something, on a
    terminal; elsewhere (a log) one line per finished cell with its ETA."""

    def __init__(self, todo: list[spec.Cell], enabled: bool):
        self.total = sum(c.cost() for c in todo) or 1.0
        self.n, self.count, self.done = 0, len(todo), 0.0
        self.t0 = time.perf_counter()
        self.enabled = enabled
        self.tty = enabled and sys.stderr.isatty()
        self.bar = None
        if self.tty:
            from tqdm import tqdm

            self.bar = tqdm(
                total=self.total,
                desc="cells",
                file=sys.stderr,
                bar_format="{l_bar}{bar}| [{elapsed}<{remaining}{postfix}]",
            )
            self.bar.set_postfix_str(f"0/{self.count} cells")

    def cell_done(self, cell: spec.Cell, result: dict[str, Any]) -> None:
        self.n += 1
        self.done += cell.cost()
        what = (
            f"{cell.point} {cell.method} seed {cell.seed}: EE "
            f"{result['energy_efficiency_bits_per_joule']:,.0f} bit/J, coverage "
            f"{result['coverage_pct']:.1f} % ({result['cell_wall_s']:.0f} s)"
        )
        if self.bar is not None:
            self.bar.update(cell.cost())
            self.bar.set_postfix_str(f"{self.n}/{self.count} cells, last {what}")
        elif self.enabled:
            el = time.perf_counter() - self.t0
            eta = el * (self.total - self.done) / self.done
            print(
                f"experiment: [{self.n}/{self.count}] {what}; {el:.0f} s elapsed, ETA {eta:.0f} s",
                file=sys.stderr,
                flush=True,
            )

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run_experiment(
    name: str,
    schedule: str,
    out: str | Path | None = None,
    workers: int = 1,
    methods: list[str] | None = None,
    csv: str | None = None,
    progress: bool = True,
    report_only: bool = False,
) -> dict[str, Any]:
    """Run every cell not yet done (in `workers` processes; none with `report_only`), then
    write the tables, figures and report from the cells done. Returns counts and paths."""
    if not isinstance(workers, int) or workers < 1:
        raise ConfigError("--workers", workers, "must be a whole number >= 1 (processes)")
    exp = spec.load_experiment(name)
    if schedule not in spec.SCHEDULES:
        raise ConfigError("--schedule", schedule, "allowed: " + ", ".join(spec.SCHEDULES))
    all_cells = spec.cells(exp, schedule, methods, csv)
    out = Path(out) if out is not None else Path("results") / f"{exp.name}-{schedule}"
    commit = git_commit()  # HEAD, with -dirty when tracked files differ
    if report_only and not (out / MANIFEST).is_file():
        raise ConfigError(
            "--out", str(out), f"holds no {MANIFEST}: --report-only needs a campaign folder"
        )
    prepare_out(out, exp, schedule, commit)
    for cell in all_cells:
        check_cell_folder(out, cell)
    todo = [c for c in all_cells if not (out / c.folder / "eval.json").is_file()]
    if report_only:
        done_cells = [c for c in all_cells if c not in todo]
        if not done_cells:
            raise ConfigError("--out", str(out), "holds no finished cell (eval.json) to report")
        results = [read_json(out / c.folder / "eval.json") for c in done_cells]
        paths = write_outputs(exp, exp.schedule(schedule), out, done_cells, results)
        return {"cells": len(all_cells), "computed": 0, "missing": len(todo), "out": str(out),
                **paths}  # fmt: skip
    # training seed by training seed, longest first within one: an interrupted campaign
    # leaves whole seeds (every method) rather than every seed of the slowest method
    todo.sort(key=lambda c: (c.seed, -c.cost()))
    if progress:
        done = len(all_cells) - len(todo)
        state = "nothing to compute" if not todo else f"{len(todo)} to run"
        print(
            f"experiment {exp.name} ({schedule}): {len(all_cells)} cells, {done} done, {state}"
            + (f", {min(workers, len(todo))} worker(s)" if todo else "")
            + f"; in {out}",
            file=sys.stderr,
            flush=True,
        )
    bar = Progress(todo, progress)
    tasks = [(c.recipe(), str(out), commit) for c in todo]
    try:
        if workers == 1 or len(todo) <= 1:
            for cell, task in zip(todo, tasks, strict=True):
                bar.cell_done(cell, _run_task(task))
        else:
            ctx = multiprocessing.get_context("spawn")
            by_key = {c.folder: c for c in todo}
            pool = ctx.Pool(min(workers, len(todo)), initializer=_init_worker)
            try:
                for result in pool.imap_unordered(_run_task, tasks):
                    bar.cell_done(by_key[spec.Cell(**result["cell"]).folder], result)
                pool.close()  # (terminate() would leave the workers' semaphores behind)
            except BaseException:
                pool.terminate()  # a failed or interrupted cell resumes on the next run
                raise
            finally:
                pool.join()
    finally:
        bar.close()
    results = [read_json(out / c.folder / "eval.json") for c in all_cells]
    paths = write_outputs(exp, exp.schedule(schedule), out, all_cells, results)
    return {"cells": len(all_cells), "computed": len(todo), "out": str(out), **paths}


def write_outputs(
    exp: spec.Experiment,
    sched: spec.Schedule,
    out: Path,
    cells: list[spec.Cell],
    results: list[dict[str, Any]],
) -> dict[str, str]:
    """cells.csv, then everything else from it read back (and the reference policies' runs
    from `results`, their eval.json): summary.csv, figures, report.md
    (tools/experiment_report.py, tools/experiment_stats.py, tools/experiment_claims.py)."""
    cells_csv = out / "cells.csv"
    report.write_csv(cells_csv, report.tidy_rows(exp, cells, results))
    rows = report.read_csv(cells_csv, tuple(a.name for a in exp.axes))
    # the reference policies' intervals and comparisons are over their runs (eval.json)
    per_run = {
        (c.point, c.method, c.seed): r.get("per_run", {})
        for c, r in zip(cells, results, strict=True)
    }
    grp = report.groups(rows, per_run)
    agg = report.aggregate(rows, [a.name for a in exp.axes], grp)
    summary_csv = out / "summary.csv"
    report.write_csv(summary_csv, agg)
    figures = report.plot_figures(exp, agg, out)
    learning = {p: report.curves(out, cells, p) for p in dict.fromkeys(c.point for c in cells)}
    if "curves" in exp.figures:
        figures += report.plot_curves(exp, out, learning)
    report_md = out / "report.md"
    report_md.write_text(report_markdown(exp, sched, rows, agg, grp, learning, figures, out))
    return {
        "cells_csv": str(cells_csv),
        "summary_csv": str(summary_csv),
        "report": str(report_md),
        "figures": [str(p) for p in figures],
    }


def register(sub) -> None:
    p = sub.add_parser(
        "experiment",
        help="the paper's comparisons (experiments/*.toml): train, evaluate, plot, report",
    )
    p.add_argument("name", metavar="NAME", help="one of: " + ", ".join(spec.available()))
    p.add_argument("--schedule", default="smoke", help="smoke, cpu or paper (default: smoke)")
    p.add_argument("--workers", type=int, default=1, help="cells run in parallel processes")
    p.add_argument("--out", default=None, help="default: results/NAME-SCHEDULE")
    p.add_argument("--methods", default=None, help="a comma-separated subset of the file's")
    p.add_argument("--csv", default=None, metavar="PATH", help="user positions (dublin)")
    p.add_argument("--quiet", action="store_true")
    p.add_argument(
        "--report-only",
        action="store_true",
        help="compute nothing: rebuild tables, figures and report from the finished cells",
    )
    p.add_argument(
        "--export",
        default=None,
        metavar="DIR",
        help="then copy what a campaign commits (finished cells without checkpoints, the "
        "tables) to DIR, e.g. results/NAME-SCHEDULE (results/README.md)",
    )
    p.set_defaults(func=_cmd)


def export_cells(out: Path, dest: Path) -> int:
    """Copy what a campaign commits (the manifest, each finished cell's COMMITTED files, the
    tables) from `out` to `dest`; returns the cells copied. `dest` must be new or hold the
    same experiment and schedule; nothing else in it is touched."""
    out, dest = Path(out), Path(dest)
    held = read_json(out / MANIFEST)
    if (dest / MANIFEST).is_file():
        mine = read_json(dest / MANIFEST)
        key = ("experiment", "schedule", "schema")
        if [mine.get(k) for k in key] != [held.get(k) for k in key]:
            raise ConfigError(
                "--export",
                str(dest),
                f"holds experiment {mine.get('experiment')!r} at schedule "
                f"{mine.get('schedule')!r} (schema {mine.get('schema', 1)}), not "
                f"{held.get('experiment')!r} at {held.get('schedule')!r}: give its own folder",
            )
    dest.mkdir(parents=True, exist_ok=True)
    n = 0
    for done in sorted((out / "cells").glob("*/*/seed-*/eval.json")):
        cell = done.parent
        target = dest / cell.relative_to(out)
        target.mkdir(parents=True, exist_ok=True)
        for name in COMMITTED:
            if (cell / name).is_file():
                shutil.copy2(cell / name, target / name)
        n += 1
    for name in (MANIFEST, *TABLES):
        if (out / name).is_file():
            shutil.copy2(out / name, dest / name)
    return n


def _cmd(args) -> int:
    methods = [m.strip() for m in args.methods.split(",")] if args.methods else None
    res = run_experiment(
        args.name,
        args.schedule,
        out=args.out,
        workers=args.workers,
        methods=methods,
        csv=args.csv,
        progress=not args.quiet,
        report_only=args.report_only,
    )
    missing = f", {res['missing']} not yet computed" if res.get("missing") else ""
    if args.export:
        n = export_cells(Path(res["out"]), Path(args.export))
        print(f"experiment: {n} finished cells and the tables exported to {args.export}")
    print(
        f"experiment: {res['cells']} cells ({res['computed']} computed now{missing}); "
        f"{res['cells_csv']}, {res['summary_csv']}, {res['report']} and the figures in {res['out']}"
    )
    return 0
