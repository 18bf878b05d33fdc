"""`skycell experiment NAME --ray ADDRESS`: a campaign's cells as tasks on a Ray cluster.

Why Ray: the `paper` schedule is days of CPU per experiment (experiments/schedules.toml), far
past one machine, and Ray is what RL sweeps run on; `--workers N` stays the one-machine runner
and both fill the same campaign folder, so either resumes the other's.

What travels, and why the worker's disk is never the result: the driver sends each task the
cell's recipe (plain data) and, for a cell an earlier run left unfinished in OUT, the files of
its folder (so its training resumes where it stopped, as with `--workers`). The task trains
and evaluates in a scratch folder under its node's TMPDIR, deleted when the task ends, and
returns every file the cell made as {path relative to the cell folder: bytes}: cell.json,
eval.json, greedy.csv, curves.csv/png, progress.json, manifest.json and checkpoint/. Only
`replay/` stays behind: the replay buffers serve to resume an unfinished training, which on a
cluster restarts from the driver's copy of the cell, and at the paper's budget they are the
bulk of a cell (hundreds of MB). The driver writes the files into OUT/<cell> as each task
finishes, eval.json last: eval.json marks a cell done, exactly as the local runner leaves it.

Faults: a task whose node or worker process dies is rerun by Ray elsewhere (`RETRIES`); the
tasks die with the driver, and a restarted driver recomputes only the cells without eval.json;
a cell that fails on its own (its own error, not a lost node) is not retried: the campaign
stops at once with that cell's error in one line, the other tasks cancelled.

Code: the workers run the skycell installed on their node (the project's image, or `pip
install skycell[cluster]`, docs/CLUSTER.md); each node is probed before any cell runs: it must
import skycell and its sources must hash to the driver's (`hash_sources`), so a node with
other code is refused by name instead of mixing two versions of the code in one campaign. Each
cell's eval.json records the hash it ran (`provenance.source`) beside the driver's.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import logging
import os
import platform
import shutil
import socket
import tempfile
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

from skycell.protocol import atomic
from skycell.protocol.config import ConfigError
from skycell.tools.experiment import spec

# How often Ray reruns a cell whose worker or node died (not a cell's own error)
RETRIES = 3
PROBE_TIMEOUT_S = 120.0
# the folders a cell's task does not send back (see the module docstring)
KEPT_ON_WORKER = ("replay",)
# the sources a cell runs: hashed on the driver and on every worker
SOURCE_PACKAGES = (
    "skycell.agent",
    "skycell.hub",
    "skycell.protocol",
    "skycell.tools",
    "skycell.scenarios",
    "skycell.experiments",
)
INSTALL_HINT = (
    "install skycell on every node (pip install 'skycell[cluster]' from this checkout) or run "
    "the nodes from the project's image (docs/CLUSTER.md)"
)


class CellError(ConfigError):
    """A cell that failed on its own on the cluster: one line, naming the cell and its node."""

    def __init__(self, cell: spec.Cell, node: str, what: str):
        super().__init__(
            "cell",
            f"{cell.point}/{cell.method}/seed-{cell.seed}",
            f"failed on {node}: {what}; the cells finished before it are in the folder, a rerun "
            "resumes",
        )


@cache
def source_hash() -> str:
    """`hash_sources()` once per process: a worker's is the code it imported when it started,
    not edits made after."""
    return hash_sources()


def hash_sources() -> str:
    """sha256 of the sources a cell runs (every .py and .toml of the skycell packages, by
    path relative to its package): equal on two machines when they run the same code, whether
    installed from a checkout (editable) or in an image."""
    h = hashlib.sha256()
    for name in SOURCE_PACKAGES:
        root = Path(importlib.import_module(name).__file__).resolve().parent
        for path in sorted(p for ext in ("*.py", "*.toml") for p in root.rglob(ext)):
            if "__pycache__" in path.parts:
                continue
            h.update(f"{name}/{path.relative_to(root).as_posix()}\0".encode())
            h.update(path.read_bytes())
    return h.hexdigest()[:16]


def _node_label() -> tuple[str, str]:
    """(the label cells.csv's node column gets: host, Ray node name, node id; the node id)."""
    import ray

    node_id = ray.get_runtime_context().get_node_id()
    name = next((n.get("NodeName", "") for n in ray.nodes() if n["NodeID"] == node_id), "")
    return f"{platform.node()} ray:{name}:{node_id[:12]}", node_id


def _probe() -> dict[str, Any]:
    """What a node runs, for `Cluster._probe` (a zero-CPU task: it waits for no cell)."""
    import torch

    return {
        "source": source_hash(),
        "node": _node_label()[0],
        "cuda": torch.cuda.is_available(),
        "python": platform.python_version(),
    }


def _cell_task(
    run_cell: Callable[..., dict[str, Any]],
    recipe: dict[str, Any],
    commit: str,
    shipped: dict[str, bytes],
    source: str,
    shown_out: str,
) -> dict[str, Any]:
    """One cell on a worker: {"files": {relative path: bytes}} or {"error": one line}. Errors
    come back as data, not exceptions, so Ray never retries a cell's own failure and the
    driver's message needs nothing unpickled from the worker. `run_cell` is
    tools/experiment/runner.py's, handed over by the driver (pickled by reference) so that this
    module does not import the one that imports it."""
    import torch

    from skycell.tools.experiment.files import write_json

    torch.set_num_threads(1)  # as --workers: one torch thread per cell
    cell = spec.Cell(**recipe)
    node, node_id = _node_label()
    tag = f"skycell-cell-{cell.point}-{cell.method}-seed-{cell.seed}-"
    scratch = Path(tempfile.mkdtemp(prefix=tag))  # under the node's TMPDIR
    folder = scratch / cell.folder
    try:
        for rel, data in shipped.items():  # an unfinished cell's folder, to resume it
            path = folder / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(data)
        result = run_cell(recipe, str(scratch), commit, shown_out=shown_out)
        # the sources it ran, beside the driver's: the probe checked them equal when the
        # campaign started; a checkout edited since shows here, as it would with --workers
        result["provenance"].update(
            node=node, ray_node_id=node_id, runner="ray", source=source_hash(), driver=source
        )
        write_json(folder / "eval.json", result)
        files = {}
        for path in sorted(folder.rglob("*")):
            rel = path.relative_to(folder)
            if path.is_file() and rel.parts[0] not in KEPT_ON_WORKER:
                files[rel.as_posix()] = path.read_bytes()
        return {"node": node, "files": files}
    except Exception as exc:  # the cell's own failure: one line, paths as the driver's
        where = traceback.extract_tb(exc.__traceback__)[-1]
        line = (str(exc).splitlines() or [""])[0].replace(str(scratch), shown_out)
        at = f"{Path(where.filename).parent.name}/{Path(where.filename).name}:{where.lineno}"
        return {"node": node, "error": f"{type(exc).__name__}: {line} (at {at})"}
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def _reachable(address: str) -> None:
    """A HOST:PORT that accepts no connection is refused in a second or two, before Ray's own
    connect would wait out its reconnection timeout."""
    hostport = address.removeprefix("ray://")
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        raise ConfigError("--ray", address, "allowed: HOST:PORT of a cluster's head, auto or local")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=3.0):
            pass
    except OSError as exc:
        raise ConfigError(
            "--ray",
            address,
            f"no Ray cluster answers there ({exc.strerror or type(exc).__name__}): start one "
            "(`ray start --head`, docs/CLUSTER.md), or give auto (the cluster this machine "
            "belongs to) or local (start one here)",
        ) from None


@dataclass
class Cluster:
    """A connected Ray cluster: its address, what it has, and the driver's source hash."""

    address: str
    nodes: int = 0
    cpus: float = 0.0
    gpus: float = 0.0
    gpu: bool = False  # learner cells ask for one GPU each
    source: str = field(default_factory=source_hash)

    def __str__(self) -> str:
        return (
            f"on the Ray cluster at {self.address} ({self.nodes} node(s), {self.cpus:g} CPUs, "
            f"{self.gpus:g} GPUs)"
        )

    def close(self) -> None:
        import ray

        if ray.is_initialized():
            ray.shutdown()

    def _probe(self) -> None:
        """Every node with CPUs imports skycell and runs the driver's sources, or the
        campaign is refused naming the node, before any cell runs."""
        import ray
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        probe = ray.remote(num_cpus=0, max_retries=0)(_probe)
        nodes = [n for n in ray.nodes() if n["Alive"] and n["Resources"].get("CPU", 0) > 0]
        refs = {
            probe.options(
                scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False)
            ).remote(): n
            for n in nodes
        }
        for ref, n in refs.items():
            name = f"node {n.get('NodeName', '?')} ({n['NodeID'][:12]})"
            try:
                got = ray.get(ref, timeout=PROBE_TIMEOUT_S)
            except ray.exceptions.GetTimeoutError:
                raise ConfigError(
                    "--ray", self.address, f"{name} ran no probe in {PROBE_TIMEOUT_S:.0f} s"
                ) from None
            except ray.exceptions.RayError as exc:
                why = _one_line(exc)
                hint = INSTALL_HINT if "No module named" in why else "see its Ray logs"
                raise ConfigError(
                    "--ray", self.address, f"{name} cannot run skycell ({why}): {hint}"
                ) from None
            if got["source"] != self.source and got["source"] == hash_sources():
                self.source = got["source"]  # this checkout was edited since the driver read it
            if got["source"] != self.source:
                raise ConfigError(
                    "--ray",
                    self.address,
                    f"{name} runs other skycell sources (hash {got['source']}, the driver's "
                    f"{self.source}): {INSTALL_HINT}",
                )

    def run(
        self,
        todo: list[spec.Cell],
        out: Path,
        commit: str,
        cell_done: Callable[[spec.Cell, dict[str, Any]], None],
        run_cell: Callable[..., dict[str, Any]],
    ) -> None:
        """Every cell as a task (1 CPU; 1 GPU for a learner when `gpu`) running `run_cell`
        (tools/experiment/runner.py's), each written into `out` as it finishes; the first cell that
        fails on its own stops the campaign."""
        import ray

        task = ray.remote(_cell_task)
        refs: dict[Any, spec.Cell] = {}
        for cell in todo:
            opts = {"num_cpus": 1, "max_retries": RETRIES, "retry_exceptions": False}
            if self.gpu and cell.learner:
                opts["num_gpus"] = 1
            opts["name"] = f"skycell cell {cell.point}/{cell.method}/seed-{cell.seed}"
            shipped = _unfinished(out / cell.folder)
            args = (run_cell, cell.recipe(), commit, shipped, self.source, str(out))
            ref = task.options(**opts).remote(*args)
            refs[ref] = cell
        pending = list(refs)
        try:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                for ref in ready:
                    cell = refs.pop(ref)
                    try:
                        got = ray.get(ref)
                    except ray.exceptions.RayError as exc:  # its worker died RETRIES + 1 times
                        raise CellError(
                            cell, "the cluster", f"lost {RETRIES + 1} times: {_one_line(exc)}"
                        ) from None
                    if "error" in got:
                        raise CellError(cell, got["node"], got["error"])
                    cell_done(cell, _write_cell(out / cell.folder, got["files"]))
        finally:
            for ref in pending:  # a failed cell or an interrupted driver: nothing left running
                ray.cancel(ref, force=True)


def _one_line(exc: BaseException) -> str:
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    last = next((ln for ln in reversed(lines) if "Error" in ln), lines[-1] if lines else "")
    return f"{type(exc).__name__}: {last[:300]}"


def _unfinished(folder: Path) -> dict[str, bytes]:
    """The files of a cell an earlier run left without eval.json (none for a new cell)."""
    if not folder.is_dir():
        return {}
    return {
        p.relative_to(folder).as_posix(): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and not p.name.endswith(atomic.TMP_SUFFIX)
    }


def _write_cell(folder: Path, files: dict[str, bytes]) -> dict[str, Any]:
    """A finished cell's files into the campaign folder, each whole (a temporary file
    renamed), eval.json last; returns eval.json's data."""
    if "eval.json" not in files:
        raise ConfigError("cell", str(folder), "came back without eval.json")
    for rel in sorted(files, key=lambda r: r == "eval.json"):
        path = folder / rel
        if not path.resolve().is_relative_to(folder.resolve()):
            raise ConfigError("cell", rel, "a path outside its cell folder")
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic.write_bytes(path, files[rel])
    return json.loads(files["eval.json"])


def connect(address: str, gpu_device: str | None = None) -> Cluster:
    """Connect to the cluster at `address` (HOST:PORT, auto, local) and check it can run the
    campaign: Ray installed here, the cluster reachable, a GPU when learner cells need one,
    skycell with the driver's sources on every node. One-line ConfigErrors, nothing written."""
    if not isinstance(address, str) or not address:
        raise ConfigError("--ray", address, "allowed: HOST:PORT of a cluster's head, auto, local")
    try:
        import ray
    except ImportError:
        raise ConfigError(
            "--ray", address, "needs Ray on this machine: pip install 'skycell[cluster]'"
        ) from None
    if address not in ("auto", "local"):
        _reachable(address)
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    kwargs: dict[str, Any] = {"logging_level": logging.WARNING, "log_to_driver": False}
    if address == "local":
        kwargs["include_dashboard"] = False
    try:
        ray.init(address=address, **kwargs)
    except Exception as exc:  # ConnectionError, AuthenticationError, a version mismatch...
        raise ConfigError("--ray", address, f"cannot connect: {_one_line(exc)}") from None
    cluster = Cluster(address=address)
    try:
        res = ray.cluster_resources()
        cluster.nodes = sum(1 for n in ray.nodes() if n["Alive"])
        cluster.cpus, cluster.gpus = res.get("CPU", 0.0), res.get("GPU", 0.0)
        if cluster.cpus < 1:
            raise ConfigError("--ray", address, "the cluster has no CPU to run a cell on")
        if gpu_device is not None:
            if cluster.gpus < 1:
                raise ConfigError(
                    "--device",
                    gpu_device,
                    f"the Ray cluster at {address} has no GPU ({cluster.nodes} node(s), "
                    f"{cluster.cpus:g} CPUs, 0 GPUs): give --device cpu, or add a node with "
                    "one (`ray start --num-gpus 1`, docs/CLUSTER.md)",
                )
            cluster.gpu = True
        cluster._probe()
    except BaseException:
        cluster.close()
        raise
    return cluster
