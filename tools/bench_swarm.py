"""Benchmark of the Zenoh swarm beside the in-process swarm (docs/ZENOH.md "Performance").

`run(quick)` returns a Markdown section: steps/s with inference only (CMAD-DDQN, learning off,
fresh weights) for 2, 4, 8, 12 agents over Zenoh and in-process in the same run; a per-step
breakdown (hub world step, fan-out, telemetry wait, agent compute); the same with learning on
(batch 1024, timed over an episode during which every step learns); memory per agent process.

    python -m skycell.tools.bench_swarm [--quick]
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from skycell.tools import scenario as sc
from skycell.tools.local_swarm import run_local
from skycell.tools.zenoh_swarm import Swarm


def _scenario(n: int, steps: int, method: str = "cmad", extra: list[str] = ()) -> sc.Scenario:
    return sc.load(
        "paper-gmm", [f"method={method}", f"uavs.count={n}", f"steps={steps}", "episodes=1", *extra]
    )


def _mem_kib(pid: int) -> tuple[int, int]:
    """(RSS, PSS) of a process in KiB; forked agents share their imported pages."""
    rss = pss = 0
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                rss = int(line.split()[1])
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith("Pss:"):
                pss = int(line.split()[1])
    except OSError:
        pass
    return rss, pss


def _wait(p: Path, timeout: float = 120.0) -> None:
    t_end = time.monotonic() + timeout
    while not p.exists():
        if time.monotonic() > t_end:
            raise TimeoutError(f"{p} never appeared")
        time.sleep(0.01)


def zenoh_run(s: sc.Scenario, learn: bool = False) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="skycell-bench-") as d:
        bar = Path(d) / "barrier"
        bar.mkdir()
        with Swarm(s, workdir=d, learn=learn, hub_args=["--barrier", str(bar)]) as sw:
            sw.start()
            _wait(bar / "ready")
            (bar / "go").touch()
            _wait(bar / "done", timeout=600)
            mem = [_mem_kib(a.pid) for a in sw.agents]
            (bar / "end").touch()
            out = sw.wait(timeout=120)
    out["agent_mem_kib"] = mem
    return out


def _breakdown(out: dict[str, Any]) -> dict[str, float]:
    steps = max(1, out["steps"])
    h = out["hub_timing_s"]
    a = out["agent_timing_s"]
    agent_steps = max(1.0, a.get("steps", 0.0))
    return {
        "world_ms": 1e3 * h["world_s"] / steps,
        "fanout_ms": 1e3 * h["fanout_s"] / steps,
        "hub_wait_ms": 1e3 * h["wait_s"] / steps,
        "tel_wait_ms": 1e3 * a.get("telemetry_wait_s", 0.0) / agent_steps,
        "compute_ms": 1e3 * a.get("compute_s", 0.0) / agent_steps,
    }


def run(quick: bool = False) -> str:
    sizes = [2, 8] if quick else [2, 4, 8, 12]
    steps = 150 if quick else 500
    lines = [
        "## Swarm over Zenoh vs in-process",
        "",
        f"CMAD-DDQN with fresh weights, learning off, paper world (400 users), {steps} steps, "
        f"{os.cpu_count()} CPU core(s); one OS process per agent plus the hub, loopback, "
        "peer mode. Per-step times: hub world step and fan-out (encode + put of the N "
        "observations), hub waiting for actions; per agent and step: waiting for the "
        "neighbours' telemetry, and compute (decode, state, inference, encode, put).",
        "",
        "| agents | zenoh steps/s | in-process steps/s | world ms | fan-out ms | hub wait ms "
        "| telemetry wait ms | agent compute ms | missed actions | agent RSS MiB | agent PSS MiB |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for n in sizes:
        s = _scenario(n, steps)
        out = zenoh_run(s)
        ref = run_local(s)
        local_sps = ref.hub.counters.world_steps / ref.wall_s
        b = _breakdown(out)
        mem = out["agent_mem_kib"]
        rss = sum(m[0] for m in mem) / len(mem) / 1024
        pss = sum(m[1] for m in mem) / len(mem) / 1024
        lines.append(
            f"| {n} | {out['steps_per_second']:.0f} | {local_sps:.0f} | {b['world_ms']:.2f} "
            f"| {b['fanout_ms']:.2f} | {b['hub_wait_ms']:.2f} | {b['tel_wait_ms']:.2f} "
            f"| {b['compute_ms']:.2f} | {out['missed_actions']} | {rss:.0f} | {pss:.0f} |"
        )
    n_learn = 4 if quick else 8
    batch = 1024
    s = sc.load(
        "paper-gmm",
        [
            "method=cmad",
            f"uavs.count={n_learn}",
            f"steps={batch}",
            "episodes=2",
            f"ddqn.batch_size={batch}",
            f"ddqn.learning_starts={batch}",
        ],
    )
    out = zenoh_run(s, learn=True)
    ep = out.get("episode_wall_s", [])
    learn_sps = (batch + 1) / ep[1] if len(ep) > 1 and ep[1] > 0 else float("nan")
    b = _breakdown(out)
    lines += [
        "",
        f"With learning on (batch {batch}, one gradient step per agent per step once the "
        f"replay holds a batch): {n_learn} agents, 2 episodes of {batch} steps; the second "
        "episode learns at every step.",
        "",
        "| agents | steps/s while learning | steps/s over the run | agent compute ms "
        "(whole run) | missed actions |",
        "|---:|---:|---:|---:|---:|",
        f"| {n_learn} | {learn_sps:.0f} | {out['steps_per_second']:.0f} | "
        f"{b['compute_ms']:.2f} | {out['missed_actions']} |",
        "",
        "RSS counts the pages a forked agent shares with the fork server (torch and the "
        "imports); PSS divides shared pages among the processes sharing them.",
    ]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(run(quick="--quick" in sys.argv[1:]))
