"""Benchmark of recording and replay (a section of `make bench`).

1. What recording costs the in-process swarm: steps per second of 8 random agents with and
   without the MCAP Recorder, runs interleaved and repeated, best of each (target <= 10 %).
2. Replay conversion (`skycell replay --save`) of a 1500-step, 8-UAV, 400-user episode.
3. File size per step.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path


def _scenario(method: str, steps: int, agents: int = 8):
    from skycell.tools import scenario as sc

    return sc.load(
        "paper-gmm", [f"steps={steps}", f"method={method}", f"uavs.count={agents}", "episodes=1"]
    )


def _rate(scenario, log: Path | None) -> tuple[float, float]:
    from skycell.tools.up import run_up

    out = run_up(
        scenario, transport="local", progress=False, log=str(log) if log is not None else None
    )
    return out["steps_per_second"], out["wall_s"]


def run(quick: bool = False) -> str:
    from skycell.tools.mcap_read import open_recording
    from skycell.tools.replay import save_rrd

    tmp = Path(tempfile.mkdtemp(prefix="skycell-bench-record-"))
    lines = ["## Recording and replay", ""]
    steps = 300 if quick else 1500
    reps = 3 if quick else 5
    rows = []
    for method in ("random",) if quick else ("random", "cmad"):
        sc = _scenario(method, steps if method == "random" else max(steps // 5, 100))
        _rate(sc, None)  # warm-up: imports, caches
        off, on = [], []
        for r in range(reps):
            off.append(_rate(sc, None)[0])
            on.append(_rate(sc, tmp / f"{method}-{r}.mcap")[0])
        best_off, best_on = max(off), max(on)
        slow = 100.0 * (best_off / best_on - 1.0)
        rows.append(
            f"| {method} | {sc.world.steps} | {best_off:,.0f} | {best_on:,.0f} | {slow:+.1f} % |"
        )
    lines += [
        "Steps per second of the in-process swarm (8 agents, 400 users), best of "
        f"{reps} interleaved runs each; target: recording costs <= 10 %.",
        "",
        "| method | steps | no recording | recording | slowdown |",
        "| --- | ---: | ---: | ---: | ---: |",
        *rows,
        "",
    ]
    # replay conversion of a paper-sized episode
    ep = _scenario("random", 1500)
    mcap = tmp / "episode.mcap"
    _rate(ep, mcap)
    size = mcap.stat().st_size
    rec = open_recording(mcap)
    counts = rec.counts()
    n_world = counts.get("/world", 0)
    t0 = time.perf_counter()
    stats = save_rrd(mcap, tmp / "episode.rrd")
    conv = time.perf_counter() - t0
    rrd_size = (tmp / "episode.rrd").stat().st_size
    t0 = time.perf_counter()
    n = sum(1 for _ in rec.messages())
    read = time.perf_counter() - t0
    lines += [
        "One episode of 1500 steps, 8 UAVs, 400 users (random policy):",
        "",
        "| figure | value |",
        "| --- | ---: |",
        f"| MCAP file | {size / 1e6:.2f} MB ({sum(counts.values()):,} messages) |",
        f"| file size per step | {size / max(n_world, 1) / 1024:.2f} KiB |",
        f"| read back every message (tools/mcap_read.py) | {read:.2f} s ({n:,} messages) |",
        f"| replay conversion to .rrd | {conv:.2f} s ({stats['steps']} steps) |",
        f"| .rrd file | {rrd_size / 1e6:.2f} MB |",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    import sys

    print(run(quick="--quick" in sys.argv))
