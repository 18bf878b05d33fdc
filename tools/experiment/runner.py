"""`skycell experiment NAME --schedule smoke|cpu|paper`: the paper's comparisons, trained and
evaluated end to end, cell by cell, resumable.

The experiments are files (`experiments/*.toml`, tools/experiment/spec.py): `uav-count` (Fig.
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
rebuilds on any machine without its checkpoints). `--ray ADDRESS` runs every cell as a task
on a Ray cluster instead (tools/experiment/cluster.py, docs/CLUSTER.md): the files a cell makes come
back to OUT, so a campaign resumes with either runner; `--device cuda` trains the learners on
the GPU (the cell's recipe then says so: a cuda cell is not a cpu cell's result).

`OUT/experiment.json` says whose cells a folder holds: another experiment's or another
schedule's folder, or a non-empty folder that is no experiment's, is refused before anything is
written. Outputs (tools/experiment/report.py): `cells.csv` (one row per cell), `summary.csv`
(over training seeds: mean, IQM, bootstrap interval), the figures, the learning curves and
`report.md`.

Integrity (tools/experiment/files.py): `OUT/cells.sha256.json` holds the SHA-256 of
experiment.json and of every finished cell's committed files (cell.json, eval.json,
greedy.csv, curves.csv), added as each cell finishes; a run, `--report-only` and `--export`
check them before reading any, and refuse a changed, missing or unlisted one in one line
naming it (`--allow-unverified` adopts unlisted cells, with a warning). A folder with no
such manifest (a campaign of an older skycell) is read with a warning, and `--export DEST`
writes DEST's manifest from the files it copies.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import multiprocessing
import os
import sys
import time
from pathlib import Path
from typing import Any

from skycell.hub.recording.identity import git_commit
from skycell.protocol import atomic
from skycell.protocol.config import ConfigError
from skycell.tools.experiment import files, report, spec
from skycell.tools.experiment.claims import report_markdown
from skycell.tools.experiment.files import (  # noqa: F401 (some re-exported)
    COMMITTED,
    MANIFEST,
    TABLES,
    export_cells,
    read_json,
    write_json,
)
from skycell.tools.progress import LineProgress, progress_bar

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


def provenance(commit: str, device: str = "cpu") -> dict[str, str]:
    """Where a cell was computed: only these columns may differ between two runs of one cell
    (a cuda cell's device names the GPU it trained on)."""
    import platform

    import torch

    if device != "cpu" and torch.cuda.is_available():
        device = f"{device} ({torch.cuda.get_device_name(torch.device(device))})"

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
        "device": device,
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


def _episodes_done(folder: Path, episodes: int) -> int:
    """How far the cell's training got (tools/learn/train.py's own check of progress.json)."""
    from skycell.tools.learn.train import episodes_done

    path = folder / "progress.json"
    return episodes_done(path, episodes) if path.is_file() else 0


def _training_wall(path: Path, episodes: int) -> float:
    """Seconds the first `episodes` training episodes took (curves.csv's wall_s): what an
    earlier, stopped run of a resumed cell spent training, so its cell wall is not this run's
    alone."""
    import csv

    if episodes == 0 or not path.is_file():
        return 0.0
    with path.open() as f:
        try:
            rows = [r for r in csv.DictReader(f) if int(r["episode"]) < episodes]
            return sum(float(r["wall_s"]) for r in rows)
        except (KeyError, TypeError, ValueError, csv.Error) as exc:
            raise ConfigError(
                "--out", str(path), f"is damaged ({exc}); delete its cell folder to redo it"
            ) from None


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

    with atomic.atomic_path(path) as tmp, tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(GREEDY_FIELDS))
        w.writeheader()
        w.writerows(rows)


def _policies(scenario, folder: Path, episodes_done: int):
    from skycell.agent.checkpoint import load_checkpoint
    from skycell.tools.swarm.local_swarm import build_policies

    if episodes_done == 0:  # the untrained agents training starts from (same seeds)
        return build_policies(scenario, scenario.world.uavs.count, learn=False)
    ck = load_checkpoint(
        folder / "checkpoint",
        expect_method=scenario.method,
        n_agents=scenario.world.uavs.count,
        world_model=scenario.world.model_fingerprint(),
    )
    return ck.policies(scenario.agent)


def run_cell(
    recipe: dict[str, Any], out: str, commit: str, shown_out: str | None = None
) -> dict[str, Any]:
    """Train (resuming), evaluate greedily along the way, evaluate; returns eval.json's data.
    Runs in a worker process: everything it needs comes as plain data. `shown_out` is the
    campaign folder the training manifest names when `out` is a Ray task's scratch folder."""
    from skycell.tools.learn.evaluate import evaluate
    from skycell.tools.learn.train import train

    cell = spec.Cell(**recipe)
    folder = Path(out) / cell.folder
    greedy_path = folder / "greedy.csv"
    greedy = _read_greedy(greedy_path)  # damage refused before anything is written
    folder.mkdir(parents=True, exist_ok=True)
    write_json(folder / "cell.json", cell.recipe())
    scenario = cell.load()
    eval_scenario = cell.load_eval()  # the same world, run for the evaluation's steps
    t0 = time.perf_counter()
    resumed_at = _episodes_done(folder, cell.episodes) if cell.learner else 0
    earlier_s = _training_wall(folder / "curves.csv", resumed_at)
    policies = None
    if cell.learner:
        command = (
            f"skycell experiment {cell.experiment} --schedule {cell.schedule} "
            f"--out {shown_out or out} "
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
    run_wall = time.perf_counter() - t0
    result.update(
        cell=cell.recipe(),
        commit=commit,
        provenance=provenance(commit, _device(scenario) if cell.learner else "cpu"),
        eval_seeds=[cell.eval_seed(scenario), cell.eval_seed(scenario) + cell.runs - 1],
        # a resumed cell: this run's wall and the training episodes an earlier run did
        # (their greedy evaluations before the stop are not counted: nothing recorded them)
        run_wall_s=run_wall,
        cell_wall_s=run_wall + earlier_s,
        resumed_at_episode=resumed_at,
        finished=dt.datetime.now().isoformat(timespec="seconds"),
    )
    write_json(folder / "eval.json", result)
    return result


def _device(scenario) -> str:
    """The torch device the cell's learners trained on."""
    agent = scenario.agent
    return agent.maddpg.device if scenario.method == "maddpg" else agent.ddqn.device


DEVICE_HELP = "cpu, cuda or cuda:N (the learners' torch device)"


def check_device(device: str) -> None:
    if not isinstance(device, str) or not (
        device in ("cpu", "cuda") or (device.startswith("cuda:") and device[5:].isdigit())
    ):
        raise ConfigError("--device", device, "allowed: " + DEVICE_HELP)


def on_device(cells: list[spec.Cell], device: str) -> list[spec.Cell]:
    """The learner cells trained on `device` (their overrides say so, so a cuda cell's folder
    is never resumed as a cpu cell's); the reference policies run no torch and stay as they
    are. cpu leaves every recipe unchanged (the folders of earlier campaigns resume)."""
    if device == "cpu":
        return cells
    extra = [f"ddqn.device={device}", f"maddpg.device={device}"]
    return [
        dataclasses.replace(c, overrides=[*c.overrides, *extra]) if c.learner else c for c in cells
    ]


def _init_worker() -> None:
    os.environ["OMP_NUM_THREADS"] = "1"
    import torch

    torch.set_num_threads(1)


def _run_task(task: tuple[dict[str, Any], str, str]) -> dict[str, Any]:
    return run_cell(*task)


class Progress:
    """The cells done, weighted by their cost so that the ETA means something: a tqdm bar on a
    terminal, elsewhere (a log) one line per finished cell with its result and the ETA; both
    from tools/progress.py (SKYCELL_PROGRESS=lines|bar forces one)."""

    def __init__(self, todo: list[spec.Cell], enabled: bool):
        self.total = sum(c.cost() for c in todo) or 1.0
        self.n, self.count, self.done = 0, len(todo), 0.0
        self.t0 = time.perf_counter()
        self.enabled = enabled
        self.bar = progress_bar(
            total=self.total, desc="cells", disable=not enabled, every_pct=100.0,
            bar_format="{l_bar}{bar}| [{elapsed}<{remaining}{postfix}]",
        )  # fmt: skip
        self.lines = isinstance(self.bar, LineProgress)  # a line per cell, not per 10 %
        self.bar.set_postfix_str(f"0/{self.count} cells")

    def cell_done(self, cell: spec.Cell, result: dict[str, Any]) -> None:
        self.n += 1
        self.done += cell.cost()
        what = (
            f"{cell.point} {cell.method} seed {cell.seed}: EE "
            f"{result['energy_efficiency_bits_per_joule']:,.0f} bit/J, coverage "
            f"{result['coverage_pct']:.1f} % ({result['cell_wall_s']:.0f} s)"
        )
        self.bar.update(cell.cost())
        self.bar.set_postfix_str(f"{self.n}/{self.count} cells, last {what}")
        if self.lines and self.enabled:
            el = time.perf_counter() - self.t0
            eta = el * (self.total - self.done) / self.done
            self.bar.write(
                f"experiment: [{self.n}/{self.count}] {what}; {el:.0f} s elapsed, ETA {eta:.0f} s"
            )

    def close(self) -> None:
        if self.lines:
            self.bar.disable = True  # its lines were the cells'; no summary line of its own
        self.bar.close()


def run_experiment(
    name: str,
    schedule: str,
    out: str | Path | None = None,
    workers: int | None = None,
    methods: list[str] | None = None,
    csv: str | None = None,
    progress: bool = True,
    report_only: bool = False,
    ray: str | None = None,
    device: str = "cpu",
    allow_unverified: bool | None = None,
    reuse_from: str | Path | None = None,
) -> dict[str, Any]:
    """Run every cell not yet done (in `workers` processes, default 1, or as tasks on the Ray
    cluster at `ray`; none with `report_only`), then write the tables, figures and report from
    the cells done, their files checked against the folder's cells.sha256.json first
    (tools/experiment/files.py; `allow_unverified`, None: whether --allow-unverified was
    given, adopts unlisted cells). `reuse_from`: first copy the cells another campaign
    folder has already computed (tools/experiment/reuse.py). Returns counts and paths."""
    if ray is not None and workers is not None:
        raise ConfigError(
            "--workers",
            workers,
            "runs cells in processes of this machine; with --ray every cell is a Ray task of "
            "one CPU: give --ray or --workers, not both",
        )
    workers = 1 if workers is None else workers
    if not isinstance(workers, int) or workers < 1:
        raise ConfigError("--workers", workers, "must be a whole number >= 1 (processes)")
    check_device(device)
    if ray is not None and device.startswith("cuda:"):
        raise ConfigError(
            "--device", device, "with --ray give cuda: Ray gives each learner cell its own GPU"
        )
    exp = spec.load_experiment(name)
    if schedule not in spec.SCHEDULES:
        raise ConfigError("--schedule", schedule, "allowed: " + ", ".join(spec.SCHEDULES))
    all_cells = on_device(spec.cells(exp, schedule, methods, csv), device)
    out = Path(out) if out is not None else Path("results") / f"{exp.name}-{schedule}"
    commit = git_commit()  # HEAD, with -dirty when tracked files differ
    if report_only and not (out / MANIFEST).is_file():
        raise ConfigError(
            "--out", str(out), f"holds no {MANIFEST}: --report-only needs a campaign folder"
        )
    todo = [c for c in all_cells if not (out / c.folder / "eval.json").is_file()]
    if reuse_from is not None:  # refused before anything is written
        from skycell.tools.experiment.reuse import check_source

        check_source(Path(reuse_from))
    cluster = None
    if not report_only and todo:
        gpu = device != "cpu" and any(c.learner for c in todo)
        if ray is not None:  # connected (and checked) before anything is written
            from skycell.tools.experiment import cluster as experiment_ray

            cluster = experiment_ray.connect(ray, device if gpu else None)
        elif gpu:
            _check_local_gpu(device)
    try:
        return _run(exp, schedule, out, commit, all_cells, todo, workers, cluster, progress,
                    report_only, allow_unverified, reuse_from)  # fmt: skip
    finally:
        if cluster is not None:
            cluster.close()


def _check_local_gpu(device: str) -> None:
    import torch

    if not torch.cuda.is_available():
        raise ConfigError(
            "--device",
            device,
            "this machine has no CUDA device (torch.cuda.is_available() is False, torch "
            f"{torch.__version__}); allowed here: cpu, or --ray with a cluster that has GPUs",
        )


def _run(exp, schedule, out, commit, all_cells, todo, workers, cluster, progress, report_only,
         allow, reuse_from=None):  # fmt: skip
    """run_experiment once its input is checked (and its cluster, if any, connected)."""
    prepare_out(out, exp, schedule, commit)
    # every finished cell's files as the manifest says before one is read (or a warning that
    # the folder has none); a run into a folder with no finished cell yet starts one
    hashed = files.check(out, [c.folder for c in all_cells if c not in todo], allow)
    for cell in all_cells:
        check_cell_folder(out, cell)
    if not report_only:
        hashed = files.start(out)
    if reuse_from is not None and todo:
        from skycell.tools.experiment.reuse import reuse

        todo, line = reuse(out, todo, Path(reuse_from), hashed)
        if progress:
            print(line, file=sys.stderr, flush=True)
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
        where = f", {min(workers, len(todo))} worker(s)" if cluster is None else f" {cluster}"
        print(
            f"experiment {exp.name} ({schedule}): {len(all_cells)} cells, {done} done, {state}"
            + (where if todo else "")
            + f"; in {out}",
            file=sys.stderr,
            flush=True,
        )
    bar = Progress(todo, progress)
    tasks = [(c.recipe(), str(out), commit) for c in todo]
    finished = [c for c in all_cells if c not in todo]

    def cell_done(cell: spec.Cell, result: dict[str, Any]) -> None:
        """Count it, and write cells.csv again with every cell finished so far: a campaign
        stopped at any point has the table of what it finished (whichever runner)."""
        bar.cell_done(cell, result)
        if hashed:
            files.record(out, cell.folder)
        finished.append(cell)
        done = [c for c in all_cells if c in finished]
        rows = report.tidy_rows(exp, done, [read_json(out / c.folder / "eval.json") for c in done])
        report.write_csv(out / "cells.csv", rows)

    try:
        if cluster is not None:
            cluster.run(todo, out, commit, cell_done, run_cell)
        elif workers == 1 or len(todo) <= 1:
            for cell, task in zip(todo, tasks, strict=True):
                cell_done(cell, _run_task(task))
        else:
            ctx = multiprocessing.get_context("spawn")
            by_key = {c.folder: c for c in todo}
            pool = ctx.Pool(min(workers, len(todo)), initializer=_init_worker)
            try:
                for result in pool.imap_unordered(_run_task, tasks):
                    cell_done(by_key[spec.Cell(**result["cell"]).folder], result)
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
    (tools/experiment/report.py, tools/experiment/stats.py, tools/experiment/claims.py)."""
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
    report.write_csv(summary_csv, agg, digits=12)
    figures = report.plot_figures(exp, agg, out, rows)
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
