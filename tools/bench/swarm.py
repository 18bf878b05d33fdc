"""Benchmark of the Zenoh swarm beside the in-process swarm (docs/ZENOH.md "Performance").

`run(quick)` returns a Markdown section: steps/s with inference only (CMAD-DDQN, learning off,
fresh weights) for 2, 4, 8, 12 agents over Zenoh and in-process in the same run (medians of
`repeats` runs each, interleaved, since the machine is shared); a per-step breakdown (hub world
step, fan-out, waits, agent compute) and where the CPU goes (each process's main thread and
its Zenoh threads), so the next bottleneck is visible; the in-process swarm with the random
policy; the same with learning on (batch 1024, timed over an episode during which every step
learns); memory per agent process; the secure default against --insecure (security_section).

    python -m skycell.tools.bench.swarm [--quick] [--repeats N] [--security]
"""

from __future__ import annotations

import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from skycell.tools import scenario as sc
from skycell.tools.swarm.local_swarm import run_local
from skycell.tools.swarm.zenoh_swarm import Swarm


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


def zenoh_run(s: sc.Scenario, learn: bool = False, secure: bool = True) -> dict[str, Any]:
    """One Zenoh swarm run timed between the hub's barriers (start-up excluded); secure (the
    default of `skycell up`) or with --insecure."""
    with tempfile.TemporaryDirectory(prefix="skycell-bench-") as d:
        bar = Path(d) / "barrier"
        bar.mkdir()
        hub_args = ["--barrier", str(bar)]
        with Swarm(s, workdir=d, learn=learn, hub_args=hub_args, secure=secure) as sw:
            sw.start()
            _wait(bar / "ready")
            (bar / "go").touch()
            _wait(bar / "done", timeout=600)
            mem = [_mem_kib(a.pid) for a in sw.agents]
            (bar / "end").touch()
            out = sw.wait(timeout=120)
    out["agent_mem_kib"] = mem
    return out


def local_sps(s: sc.Scenario) -> float:
    ref = run_local(s)
    return ref.hub.counters.world_steps / ref.wall_s


def _breakdown(out: dict[str, Any]) -> dict[str, float]:
    """Milliseconds per step: the hub's phases, and per agent and step its waits, compute
    and CPU (main thread; whole process, Zenoh's threads included)."""
    steps = max(1, out["steps"])
    h = out["hub_timing_s"]
    a = out["agent_timing_s"]
    agent_steps = max(1.0, a.get("steps", 0.0))
    n = max(1, out.get("agent_reports", 1))
    wall = out["steps"] / out["steps_per_second"] if out.get("steps_per_second") else 0.0
    cpu_all = h.get("cpu_process_s", 0.0) + a.get("cpu_process_s", 0.0)
    return {
        "world_ms": 1e3 * h["world_s"] / steps,
        "fanout_ms": 1e3 * h["fanout_s"] / steps,
        "put_ms": 1e3 * h.get("put_s", 0.0) / steps,
        "hub_wait_ms": 1e3 * h["wait_s"] / steps,
        "tel_wait_ms": 1e3 * a.get("telemetry_wait_s", 0.0) / agent_steps,
        "compute_ms": 1e3 * a.get("compute_s", 0.0) / agent_steps,
        "hub_cpu_main_ms": 1e3 * h.get("cpu_main_s", 0.0) / steps,
        "hub_cpu_ms": 1e3 * h.get("cpu_process_s", 0.0) / steps,
        "agent_cpu_main_ms": 1e3 * a.get("cpu_main_s", 0.0) / steps / n,
        "agent_cpu_ms": 1e3 * a.get("cpu_process_s", 0.0) / steps / n,
        "cores": cpu_all / wall if wall > 0 else float("nan"),
    }


def _median_run(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The run whose steps/s is the median (its breakdown goes with it)."""
    runs = sorted(runs, key=lambda o: o["steps_per_second"])
    return runs[(len(runs) - 1) // 2]


def security_section(n: int = 8, steps: int = 500, repeats: int = 5) -> list[str]:
    """The secure default (mutual TLS + access control, protocol/security.py) against the same
    swarm with --insecure: steps/s, interleaved in pairs, and the bytes security adds to each
    telemetry message. Target: the secure swarm keeps >= 85 % of the insecure one's steps/s."""
    s = _scenario(n, steps)
    sec, ins = [], []
    for _ in range(repeats):
        ins.append(zenoh_run(s, secure=False))
        sec.append(zenoh_run(s, secure=True))
    ratios = sorted(
        x["steps_per_second"] / y["steps_per_second"] for x, y in zip(sec, ins, strict=True)
    )
    med = statistics.median(ratios)

    def cpu_ms(o: dict[str, Any]) -> float:  # the whole swarm's CPU per step (hub + agents)
        b = _breakdown(o)
        return b["hub_cpu_ms"] + n * b["agent_cpu_ms"]

    cpu_sec = statistics.median(cpu_ms(o) for o in sec)
    cpu_ins = statistics.median(cpu_ms(o) for o in ins)
    o = _median_run(sec)
    per_uav_step = o["overhead_security_bits"] / max(1, n * (o["steps"] + o["episodes"]))
    return [
        "",
        "## Security: the secure default against --insecure",
        "",
        f"The swarm above ({n} agents, CMAD-DDQN, {steps} steps, loopback, peer mode) with its "
        "default credentials (mutual TLS on every link, access control on every key: "
        'docs/ZENOH.md, "Security") and with `--insecure` (plain TCP), '
        f"{repeats} interleaved pairs, medians; ratio: median of the paired ratios (range). "
        "Security bytes: what TLS and the sender-naming key add to one telemetry message on "
        "the wire, counted apart from the payload and the Zenoh framing. Swarm CPU: the hub's "
        "and every agent's process CPU per step (steadier than steps/s on a shared machine).",
        "",
        "| agents | secure steps/s | insecure steps/s | secure / insecure | swarm CPU ms/step "
        "secure / insecure | security bytes / message | security bits / UAV / step "
        "| payload bits / UAV / step | missed actions |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        f"| {n} | {statistics.median(o['steps_per_second'] for o in sec):.0f} "
        f"| {statistics.median(o['steps_per_second'] for o in ins):.0f} "
        f"| {med:.3f} ({ratios[0]:.3f}-{ratios[-1]:.3f}) | {cpu_sec:.2f} / {cpu_ins:.2f} "
        f"| {o['security_bytes_per_message']:.1f} | {per_uav_step:.1f} "
        f"| {o['overhead_bits_per_uav_step']:.1f} "
        f"| {sum(x['missed_actions'] for x in sec + ins)} |",
    ]


def run(quick: bool = False, repeats: int | None = None) -> str:
    sizes = [2, 8] if quick else [2, 4, 8, 12]
    steps = 150 if quick else 500
    repeats = repeats or (1 if quick else 3)
    cores = os.cpu_count()
    lines = [
        "## Swarm over Zenoh vs in-process",
        "",
        f"CMAD-DDQN with fresh weights, learning off, paper world (400 users), {steps} steps, "
        f"{cores} CPU core(s); one OS process per agent plus the hub, loopback, peer mode, "
        "secure (the default; the last section compares --insecure). "
        f"Steps/s: median of {repeats} run(s) each, Zenoh and in-process interleaved; the "
        "other columns are the median Zenoh run's. Per step: the hub's world step; its "
        "fan-out (build, encode and put the N observations; the puts alone in brackets); "
        "the hub waiting for actions; per agent: waiting for the neighbours' telemetry, and "
        "compute (decode, state, inference, encode, put).",
        "",
        "| agents | zenoh steps/s | in-process steps/s | world ms | fan-out ms (put) "
        "| hub wait ms | telemetry wait ms | agent compute ms | missed actions "
        "| agent RSS MiB | agent PSS MiB |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    cpu_rows = []
    for n in sizes:
        s = _scenario(n, steps)
        zs, ls = [], []
        for _ in range(repeats):
            zs.append(zenoh_run(s))
            ls.append(local_sps(s))
        out = _median_run(zs)
        z_sps = statistics.median(o["steps_per_second"] for o in zs)
        b = _breakdown(out)
        mem = out["agent_mem_kib"]
        rss = sum(m[0] for m in mem) / len(mem) / 1024
        pss = sum(m[1] for m in mem) / len(mem) / 1024
        lines.append(
            f"| {n} | {z_sps:.0f} | {statistics.median(ls):.0f} | {b['world_ms']:.2f} "
            f"| {b['fanout_ms']:.2f} ({b['put_ms']:.2f}) | {b['hub_wait_ms']:.2f} "
            f"| {b['tel_wait_ms']:.2f} | {b['compute_ms']:.2f} "
            f"| {sum(o['missed_actions'] for o in zs)} | {rss:.0f} | {pss:.0f} |"
        )
        cpu_rows.append(
            f"| {n} | {1e3 / out['steps_per_second']:.2f} | {b['hub_cpu_main_ms']:.2f} "
            f"| {b['hub_cpu_ms'] - b['hub_cpu_main_ms']:.2f} | {b['agent_cpu_main_ms']:.2f} "
            f"| {b['agent_cpu_ms'] - b['agent_cpu_main_ms']:.2f} "
            f"| {b['hub_cpu_ms'] + n * b['agent_cpu_ms']:.2f} | {b['cores']:.2f} |"
        )
    lines += [
        "",
        "Where the CPU goes (the median Zenoh run above; ms of CPU per step): the hub's main "
        "thread (world, observations, codec, puts, the handlers of the actions) and its other "
        "threads (Zenoh's network, rx/tx and callback threads); the same per agent; the whole "
        f"swarm; and the cores that kept busy on average (of {cores}).",
        "",
        "| agents | wall ms/step | hub main | hub Zenoh threads | agent main | "
        "agent Zenoh threads | swarm CPU ms/step | cores busy |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
        *cpu_rows,
    ]
    n_rand = 8
    s = _scenario(n_rand, steps, "random")
    rand = statistics.median(local_sps(s) for _ in range(repeats))
    lines += [
        "",
        f"In-process swarm, random policy, {n_rand} agents (every message encoded, decoded "
        f"and accounted as over Zenoh): {rand:.0f} steps/s (median of {repeats}).",
    ]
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
    lines += security_section(8, steps, 2 if quick else 5)
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    args = sys.argv[1:]
    reps = None
    if "--repeats" in args:
        reps = int(args[args.index("--repeats") + 1])
    if "--security" in args:  # that section alone
        print("\n".join(security_section(repeats=reps or 5)))
    else:
        print(run(quick="--quick" in args, repeats=reps))
