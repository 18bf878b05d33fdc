"""Cells on one Ray node against two: `python -m skycell.tools.bench.cluster`.

Why: `skycell experiment --ray` (tools/experiment/cluster.py) is only worth its machinery if a
campaign's wall time falls with the nodes given to it; this measures it on the cells of one
point of an experiment: a head with one CPU alone, then a head and a second node with one CPU
each (`ray start --num-cpus 1`, each its own temp dir), the same cells, the same driver. The
ratio of the two wall times is the speed-up (2 is the ideal: it falls short by the cells'
granularity, the last cell running alone, and the start of each node's worker processes).
The cells.csv of both runs must agree in every result column (checked).

Not part of `make bench` (it needs Ray and minutes). The nodes run on this machine and listen
on its interfaces as `ray start` does, guarded by a token of this run (Ray's token
authentication); only the processes it started are stopped (their process groups). The
result is printed as a Markdown section for docs/BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import csv
import os
import platform
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from skycell.tools.experiment import spec

BIN = Path(sys.executable).parent
PROVENANCE = {"commit", "cell_wall_s", "cpu", "node", "python", "torch", "device"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(root: Path, name: str, env: dict[str, str], head: str | None) -> subprocess.Popen:
    temp = root / name
    temp.mkdir()
    argv = [str(BIN / "ray"), "start", "--block", "--num-cpus", "1", "--temp-dir", str(temp)]
    argv += ["--node-name", name, "--disable-usage-stats"]
    if head is None:
        argv += ["--head", "--port", head_port(env), "--include-dashboard", "false"]
        argv += ["--dashboard-port", str(_free_port())]
    else:
        argv += ["--address", head]
    log = root / f"{name}.log"
    p = subprocess.Popen(
        argv, env=env, stdout=log.open("w"), stderr=subprocess.STDOUT, start_new_session=True
    )
    deadline = time.monotonic() + 120
    while "Ray runtime started" not in log.read_text():
        if p.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"ray start {name} failed:\n{log.read_text()[-2000:]}")
        time.sleep(0.3)
    return p


def head_port(env: dict[str, str]) -> str:
    return env["SKYCELL_BENCH_PORT"]


def _stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def _results(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return [{k: v for k, v in r.items() if k not in PROVENANCE} for r in csv.DictReader(f)]


def campaign(root: Path, nodes: int, exp_file: Path, args) -> tuple[float, Path]:
    """The cells on `nodes` nodes of one CPU each: (the driver's wall time, its folder)."""
    env = {**os.environ, "RAY_AUTH_TOKEN": secrets.token_hex(32), "RAY_USAGE_STATS_ENABLED": "0"}
    env["RAY_worker_niceness"] = "0"  # Ray runs cells at nice 15 otherwise: as --workers here
    env["SKYCELL_BENCH_PORT"] = str(_free_port())
    run = root / f"{nodes}-node"
    run.mkdir()
    procs = [_start(run, "head", env, None)]
    try:
        address = f"127.0.0.1:{head_port(env)}"
        for k in range(1, nodes):
            procs.append(_start(run, f"node-{k}", env, address))
        out = run / "out"
        argv = [str(BIN / "skycell"), "experiment", str(exp_file), "--schedule", args.schedule]
        argv += ["--methods", args.methods, "--out", str(out), "--ray", address, "--quiet"]
        t0 = time.perf_counter()
        res = subprocess.run(argv, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if res.returncode != 0:
            raise RuntimeError(f"{nodes} node(s): {res.stderr[-2000:]}")
        return wall, out
    finally:
        _stop(procs)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--experiment", default="channel")
    ap.add_argument("--point", default="a2g-ee")
    ap.add_argument("--schedule", default="cpu")
    ap.add_argument("--methods", default="cmad,mad,maddpg,random,hover,spread")
    args = ap.parse_args(argv)
    exp = spec.load_experiment(args.experiment)
    text = Path(exp.source).read_text()
    if f"[schedules.{args.schedule}]" in text:
        raise SystemExit(f"bench: {exp.source} refines {args.schedule}: pick another schedule")
    root = Path(tempfile.mkdtemp(prefix="skb-", dir="/tmp"))  # short: Ray's socket paths
    try:
        exp_file = root / f"{args.experiment}.toml"  # the experiment at its one point
        exp_file.write_text(f'{text}\n[schedules.{args.schedule}]\npoints = ["{args.point}"]\n')
        walls, outs = {}, {}
        for nodes in (1, 2):
            print(f"bench cluster: {nodes} node(s) ...", file=sys.stderr, flush=True)
            walls[nodes], outs[nodes] = campaign(root, nodes, exp_file, args)
            print(f"bench cluster: {nodes} node(s): {walls[nodes]:.0f} s", file=sys.stderr)
        same = _results(outs[1] / "cells.csv") == _results(outs[2] / "cells.csv")
        with (outs[1] / "cells.csv").open() as f:
            rows = list(csv.DictReader(f))
        cell_s = sum(float(r["cell_wall_s"]) for r in rows)
        print(
            f"## Experiment cells on a Ray cluster: 1 node against 2 (`--ray`)\n\n"
            f"`python -m skycell.tools.bench.cluster --experiment {args.experiment} --point "
            f"{args.point} --schedule {args.schedule} --methods {args.methods}` on "
            f"{time.strftime('%Y-%m-%d')} ({platform.machine()}, {os.cpu_count()} cores, "
            f"shared): the {len(rows)} cells of point {args.point}, on a head with one CPU, "
            f"then on a head and a second node with one CPU each (both on this machine).\n\n"
            f"| nodes x CPUs | campaign wall (driver) | speed-up |\n| --- | ---: | ---: |\n"
            f"| 1 x 1 | {walls[1]:.0f} s | 1.00x |\n"
            f"| 2 x 1 | {walls[2]:.0f} s | {walls[1] / walls[2]:.2f}x |\n\n"
            f"The cells' own wall times sum to {cell_s:.0f} s on one node; cells.csv's result "
            f"columns of the two runs are {'identical' if same else 'DIFFERENT'}."
        )
        return 0 if same else 1
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
