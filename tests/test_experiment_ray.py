"""`skycell experiment NAME --ray ADDRESS`: a campaign's cells on a real Ray cluster
(tools/experiment/cluster.py), against the same campaign run with `--workers 2`.

The cluster: a head and a second node, each started with `ray start` in its own network
namespace (tests/_netns.py: hosts 10.77.0.1 and 10.77.0.2 on a switch of their own, so nothing
listens on this machine's interfaces), each with its own Ray temp dir and its own TMPDIR (the
cells' scratch folders), so no file is shared by accident; the driver runs on the head's host,
as `skycell experiment` would. The campaign: the smoke schedule of `channel` with MAD-DDQN and
the random policy (3 points x (2 training seeds + 1) = 9 cells, seconds each).

1. The cells on two nodes: cells.csv's result columns are the `--workers 2` run's, both nodes
   appear in its node column, and the driver's folder is whole with the worker's scratch
   deleted: the report rebuilds from it and `--workers` finds nothing to compute.
2. A cell failing on its own (a damaged greedy.csv it resumes from) stops the campaign with
   that cell's error in one line, cells.csv untouched; a GPU campaign on a cluster with no
   GPU is refused in one line before anything is written.
3. The driver killed after some cells: rerun, it computes only the others.
4. The second node killed while it runs a cell: the campaign completes, the same cells.csv,
   that cell rerun on the head.
Bad input that needs no cluster (`--ray` with `--workers`, no cluster at the address, a
device that is not one) is checked without one. The cluster tests need root (network
namespaces) and Ray, and skip saying why where either is missing; they stop only the Ray
processes they started (their process groups, then whatever is left in their namespaces) and
check nothing of theirs is left running. About 4 minutes on a shared 2-core machine.
"""

from __future__ import annotations

import csv
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from _netns import NOT_SELECTED, Network, selected, unavailable

from skycell.tools.cli import main
from skycell.tools.experiment.runner import run_experiment

pytestmark = pytest.mark.skipif(not selected(), reason=NOT_SELECTED)

BIN = Path(sys.executable).parent
EXP = ["channel", "--schedule", "smoke", "--methods", "mad,random"]
CELLS = 9
# cells.csv's provenance columns: where and when a cell ran; every other column is a result
PROVENANCE = {"commit", "cell_wall_s", "cpu", "node", "python", "torch", "device"}
PORT = 6379  # in the namespaces of this test only


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


def _results(path: Path) -> list[dict[str, str]]:
    return [{k: v for k, v in r.items() if k not in PROVENANCE} for r in _rows(path)]


def _done(out: Path) -> list[Path]:
    return sorted((out / "cells").glob("*/*/seed-*/eval.json"))


class RayCluster:
    """A head and a second node (`ray start --block`, each its own process group, namespace,
    Ray temp dir and TMPDIR), and the driver on the head's host."""

    def __init__(self, root: Path):
        self.root = root
        self.net = Network(["head", "second"])
        self.address = f"{self.net.addr('head')}:{PORT}"
        self.env = {
            **os.environ,
            "RAY_AUTH_TOKEN": secrets.token_hex(32),  # Ray's token auth, this cluster's own
            "RAY_USAGE_STATS_ENABLED": "0",
            "RAY_health_check_period_ms": "1000",  # a killed node is seen dead in seconds
            "RAY_health_check_failure_threshold": "3",
        }
        self.procs: dict[str, subprocess.Popen] = {}
        self.start("head")
        self.start("second")

    def dirs(self, host: str) -> tuple[Path, Path]:
        """(the node's Ray temp dir, its TMPDIR: where its cells' scratch folders go)."""
        return self.root / host, self.root / f"{host}-tmp"

    def start(self, host: str) -> None:
        temp, tmp = self.dirs(host)
        temp.mkdir(exist_ok=True)
        tmp.mkdir(exist_ok=True)
        argv = [str(BIN / "ray"), "start", "--block", "--num-cpus", "1", "--temp-dir", str(temp)]
        argv += ["--node-ip-address", self.net.addr(host), "--node-name", host]
        argv += ["--disable-usage-stats", "--object-store-memory", str(100 * 2**20)]
        if host == "head":
            argv += ["--head", "--port", str(PORT), "--include-dashboard", "false"]
        else:
            argv += ["--address", self.address]
        log = self.root / f"{host}.log"
        self.procs[host] = subprocess.Popen(
            self.net.cmd(host, argv),
            env={**self.env, "TMPDIR": str(tmp)},
            stdout=log.open("w"),
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        deadline = time.monotonic() + 120
        while "Ray runtime started" not in log.read_text():
            if self.procs[host].poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"ray start on {host} failed:\n{log.read_text()[-3000:]}")
            time.sleep(0.3)

    def driver(self, out: Path, *extra: str) -> subprocess.Popen:
        argv = [str(BIN / "skycell"), "experiment", *EXP, "--out", str(out), "--quiet"]
        return subprocess.Popen(
            self.net.cmd("head", [*argv, "--ray", self.address, *extra]),
            env=self.env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )

    def run(self, out: Path, *extra: str, timeout: float = 300) -> tuple[int, str, str]:
        p = self.driver(out, *extra)
        try:
            stdout, stderr = p.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            stdout, stderr = p.communicate()
            raise AssertionError(f"the driver hung:\n{stderr[-3000:]}") from None
        return p.returncode, stdout, stderr

    def kill(self, host: str) -> None:
        """The node lost: every process on its host killed at once."""
        for pid in self.net.pids(host):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        self.procs[host].wait(timeout=30)

    def close(self) -> None:
        for p in self.procs.values():  # `ray start --block` stops its node on SIGTERM
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in self.procs.values():
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=10)
        self.net.close()  # and whatever is still in the namespaces


def _ours(root: Path) -> list[str]:
    """Processes whose command line names this test's folders (its nodes' temp dirs)."""
    left = []
    for proc in Path("/proc").iterdir():
        try:
            cmd = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if str(root) in cmd and proc.name.isdigit() and int(proc.name) != os.getpid():
            left.append(f"{proc.name}: {cmd[:120]}")
    return left


@pytest.fixture(scope="module")
def cluster():
    pytest.importorskip("ray", reason="Ray is not installed: pip install -e '.[cluster]'")
    why = unavailable()
    if why:
        pytest.skip(f"the cluster runs in network namespaces: {why}")
    # short: Ray's unix sockets live under the temp dir (a path of at most 107 bytes)
    root = Path(tempfile.mkdtemp(prefix="skr-", dir="/tmp"))
    c = None
    try:
        c = RayCluster(root)
        yield c
    finally:
        if c is not None:
            c.close()
        left = _ours(root)
        shutil.rmtree(root, ignore_errors=True)
        assert not left, f"left running: {left}"


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The same campaign with --workers 2 on this machine."""
    out = tmp_path_factory.mktemp("ref") / "channel-smoke"
    run_experiment("channel", "smoke", out=out, workers=2, methods=["mad", "random"],
                   progress=False)  # fmt: skip
    return out


@pytest.mark.slow
def test_cells_on_two_nodes_are_the_local_run_s_and_come_back_whole(
    cluster, reference, tmp_path, capsys
):
    out = tmp_path / "ray"
    rc, stdout, stderr = cluster.run(out)
    assert rc == 0, stderr[-3000:]
    assert f"{CELLS} cells ({CELLS} computed now)" in stdout
    assert _results(out / "cells.csv") == _results(reference / "cells.csv")
    nodes = {r["node"].split(":")[1] for r in _rows(out / "cells.csv")}
    assert nodes == {"head", "second"}, nodes
    # the workers' scratch is gone and their TMPDIRs can go too: the driver's folder is whole
    for host in ("head", "second"):
        tmp = cluster.dirs(host)[1]
        assert not list(tmp.glob("skycell-cell-*"))
        shutil.rmtree(tmp)
        tmp.mkdir()
    for done in _done(reference):
        cell = done.parent
        want = {p.relative_to(cell) for p in cell.rglob("*") if p.is_file()}
        want = {p for p in want if p.parts[0] != "replay"}  # kept on the worker (docstring)
        mine = cell.relative_to(reference)
        assert {p.relative_to(out / mine) for p in (out / mine).rglob("*") if p.is_file()} == want
        for name in ("cell.json", "greedy.csv"):
            if (cell / name).is_file():
                assert (out / mine / name).read_bytes() == (cell / name).read_bytes(), mine
    before = (out / "cells.csv").read_bytes()
    assert main(["experiment", *EXP, "--out", str(out), "--report-only", "--quiet"]) == 0
    assert (out / "cells.csv").read_bytes() == before
    capsys.readouterr()
    # the other runner resumes the folder: nothing left to compute
    assert main(["experiment", *EXP, "--out", str(out), "--workers", "2"]) == 0
    assert f"{CELLS} cells, {CELLS} done, nothing to compute" in capsys.readouterr().err


@pytest.mark.slow
def test_a_cell_failing_on_its_own_stops_the_campaign_with_its_error(cluster, reference, tmp_path):
    out = tmp_path / "damaged"
    shutil.copytree(reference, out)
    cell = out / "cells" / "a2g-ee" / "mad" / "seed-1"
    (cell / "eval.json").unlink()  # unfinished: resumed from its files, one of them damaged
    (cell / "greedy.csv").write_text("episode,runs\nhalf,written\n")
    before = (out / "cells.csv").read_bytes()
    t0 = time.monotonic()
    rc, _, stderr = cluster.run(out, timeout=120)
    assert rc == 2 and time.monotonic() - t0 < 120
    errors = [ln for ln in stderr.splitlines() if ln.startswith("skycell: error:")]
    assert len(errors) == 1 and "Traceback" not in stderr, stderr[-3000:]
    assert "cell = 'a2g-ee/mad/seed-1': failed on" in errors[0]
    assert f"{cell / 'greedy.csv'}" in errors[0] and "is damaged" in errors[0]
    assert (out / "cells.csv").read_bytes() == before
    assert not (cell / "eval.json").exists()


@pytest.mark.slow
def test_a_gpu_campaign_on_a_cluster_without_gpu_is_refused_before_anything_is_written(
    cluster, tmp_path
):
    out = tmp_path / "gpu"
    rc, _, stderr = cluster.run(out, "--device", "cuda", timeout=120)
    errors = [ln for ln in stderr.splitlines() if ln.startswith("skycell: error:")]
    assert rc == 2 and len(errors) == 1, stderr[-3000:]
    assert "--device = 'cuda'" in errors[0] and "has no GPU" in errors[0]
    assert not out.exists()


@pytest.mark.slow
def test_a_driver_killed_after_some_cells_resumes_computing_only_the_others(
    cluster, reference, tmp_path
):
    out = tmp_path / "resumed"
    p = cluster.driver(out)
    deadline = time.monotonic() + 240
    while len(_done(out)) < 3:
        assert p.poll() is None and time.monotonic() < deadline, p.communicate()[1][-3000:]
        time.sleep(0.05)
    os.killpg(p.pid, signal.SIGKILL)  # the driver, killed: its tasks die with it
    p.communicate()
    done = _done(out)
    assert 3 <= len(done) < CELLS
    kept = {str(f): (f.stat().st_mtime_ns, f.stat().st_size) for d in done
            for f in d.parent.rglob("*") if f.is_file()}  # fmt: skip
    # cells.csv is written as the cells arrive: the finished ones, less at most the one whose
    # eval.json had landed when the driver died
    with (out / "cells.csv").open() as f:
        rows = {(r["point"], r["method"], int(r["seed"])) for r in csv.DictReader(f)}
    finished = {(d.parts[-4], d.parts[-3], int(d.parts[-2].split("-")[1])) for d in done}
    assert rows <= finished and len(finished) - 1 <= len(rows)
    rc, stdout, stderr = cluster.run(out)
    assert rc == 0, stderr[-3000:]
    assert f"{CELLS} cells ({CELLS - len(done)} computed now)" in stdout
    assert {f: (Path(f).stat().st_mtime_ns, Path(f).stat().st_size) for f in kept} == kept
    assert _results(out / "cells.csv") == _results(reference / "cells.csv")


@pytest.mark.slow
def test_the_second_node_killed_mid_campaign_costs_only_its_cell(cluster, reference, tmp_path):
    out = tmp_path / "killed"
    p = cluster.driver(out)
    scratch = cluster.dirs("second")[1]
    deadline = time.monotonic() + 240
    while not (running := list(scratch.glob("skycell-cell-*-mad-seed-*"))):
        assert p.poll() is None and time.monotonic() < deadline, p.communicate()[1][-3000:]
        time.sleep(0.02)
    cluster.kill("second")  # while it trains a MAD-DDQN cell (seconds long)
    point, seed = running[0].name.removeprefix("skycell-cell-").split("-mad-seed-")
    seed = seed.split("-")[0]
    try:
        stdout, stderr = p.communicate(timeout=300)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        raise AssertionError(f"the driver hung:\n{p.communicate()[1][-3000:]}") from None
    assert p.returncode == 0, stderr[-3000:]
    assert _results(out / "cells.csv") == _results(reference / "cells.csv")
    rerun = next(
        r
        for r in _rows(out / "cells.csv")
        if (r["point"], r["method"], r["seed"]) == (point, "mad", seed)  # fmt: skip
    )
    assert ":head:" in rerun["node"], rerun["node"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize(
    "extra, field, says",
    [
        (["--ray", "auto", "--workers", "2"], "--workers", "give --ray or --workers, not both"),
        (["--device", "gpu"], "--device", "allowed: cpu, cuda or cuda:N"),
        (["--ray", "auto", "--device", "cuda:1"], "--device", "with --ray give cuda"),
        (["--ray", "nowhere"], "--ray", "allowed: HOST:PORT of a cluster's head, auto or local"),
    ],
)
def test_bad_ray_input_is_refused_in_one_line_and_nothing_is_written(
    tmp_path, capsys, extra, field, says
):
    if extra[:2] == ["--ray", "nowhere"]:
        pytest.importorskip("ray")
    out = tmp_path / "out"
    assert main(["experiment", *EXP, "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"error: {field} = " in err and says in err, err
    assert not out.exists()


def test_no_cluster_at_the_address_is_refused_in_one_line(tmp_path, capsys):
    pytest.importorskip("ray")
    out = tmp_path / "out"
    address = f"127.0.0.1:{_free_port()}"
    assert main(["experiment", *EXP, "--out", str(out), "--ray", address]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"--ray = '{address}': no Ray cluster answers" in err, err
    assert not out.exists()


def test_a_gpu_campaign_on_a_machine_without_one_is_refused(tmp_path, capsys):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has a CUDA device")
    out = tmp_path / "out"
    assert main(["experiment", *EXP, "--out", str(out), "--device", "cuda"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--device = 'cuda': this machine has no CUDA device" in err
    assert not out.exists()
