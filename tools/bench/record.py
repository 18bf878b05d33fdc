"""Benchmark of recording and replay (a section of `make bench`).

1. What recording costs the in-process swarm (8 random agents, 400 users): steps per second
   with and without the MCAP Recorder. The machine is shared and noisy, so runs are
   interleaved (the order rotates each repeat), each recording run is paired with the
   no-recording run next to it, and the figure is the median over repeats of the paired
   slowdown. Beside it, the recorder's own time per step, measured directly (the time spent
   inside its calls: message, messages, on_step, event; its telemetry rows are appended by
   the ledger itself) and as a share of the step time
   without recording: the less noisy of the two figures. Target: <= 10 %.
2. File size per step, read-back time and replay conversion (`skycell replay --save`) of a
   1500-step, 8-UAV, 400-user episode.

    python -m skycell.tools.bench.record [--quick] [--reps N] [--steps N]
        [--baseline OLD_recorder.py]    # also run another Recorder, side by side

`--baseline` loads the Recorder of another checkout (`git worktree add /tmp/rec-before
<commit>`; `--baseline /tmp/rec-before/hub/recorder.py`) and runs it interleaved with the
current one, so a change is judged in one run.
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from skycell.hub.recording import Recorder


def _scenario(method: str, steps: int, agents: int = 8):
    from skycell.tools import scenario as sc

    return sc.load(
        "paper-gmm", [f"steps={steps}", f"method={method}", f"uavs.count={agents}", "episodes=1"]
    )


def load_recorder(path: str | Path) -> type:
    """The Recorder class of another checkout's recorder module (a baseline to compare
    against: `git worktree add /tmp/rec-before <commit>`, then
    `--baseline /tmp/rec-before/hub/recorder.py`).

    The module is loaded from its file; the writer process it starts (`python -m
    skycell.hub...`) must import that checkout too, not this one, so its construction runs
    with PYTHONPATH on a `skycell` package whose sub-packages link to the other checkout."""
    import os

    path = Path(path).resolve()
    root = path.parents[1]  # the checkout: hub/recorder.py or hub/recording/__init__.py
    if path.name == "__init__.py":
        root = path.parents[2]
    shim = Path(tempfile.mkdtemp(prefix="skycell-baseline-"))
    (shim / "skycell").mkdir()
    (shim / "skycell" / "__init__.py").write_text("")
    for sub in ("hub", "agent", "protocol", "tools", "scenarios"):
        if (root / sub).is_dir():
            (shim / "skycell" / sub).symlink_to(root / sub)
    spec = importlib.util.spec_from_file_location(f"baseline_recorder_{abs(hash(path))}", path)
    mod = importlib.util.module_from_spec(spec)
    assert spec.loader is not None
    spec.loader.exec_module(mod)
    base = mod.Recorder

    class Baseline(base):  # type: ignore[misc, valid-type]
        def __init__(self, *a: Any, **k: Any) -> None:
            old = os.environ.get("PYTHONPATH")
            os.environ["PYTHONPATH"] = str(shim)  # for the writer process it starts
            try:
                super().__init__(*a, **k)
            finally:
                if old is None:
                    del os.environ["PYTHONPATH"]
                else:
                    os.environ["PYTHONPATH"] = old

    return Baseline


def timed(cls: type) -> type:
    """`cls` with the time spent inside its hub-facing calls summed in `.busy_s`."""
    clock = time.perf_counter

    class Timed(cls):  # type: ignore[misc, valid-type]
        busy_s = 0.0

        def message(self, *a: Any, **k: Any) -> None:
            t0 = clock()
            super().message(*a, **k)
            self.busy_s += clock() - t0

        def on_step(self, *a: Any, **k: Any) -> None:
            t0 = clock()
            super().on_step(*a, **k)
            self.busy_s += clock() - t0

        def event(self, *a: Any, **k: Any) -> None:
            t0 = clock()
            super().event(*a, **k)
            self.busy_s += clock() - t0

        def messages(self, *a: Any, **k: Any) -> None:
            t0 = clock()
            super().messages(*a, **k)
            self.busy_s += clock() - t0

        # tap() is not wrapped: the Recorder's tap only hands the ledger its row list (an
        # append per telemetry message, inside Ledger.record either way), and wrapping the
        # ledger's record() would add two Python calls per message that only the benchmark
        # pays (about 4 % of a CMAD-DDQN step)

    Timed.__name__ = f"Timed{cls.__name__}"
    return Timed


def one_run(scenario, cls: type | None, path: Path | None) -> dict[str, float]:
    """One in-process run (the way `skycell up --transport local` runs it); steps/s from the
    swarm's own clock, recorder busy time, close time and file size."""
    from skycell.tools.swarm.local_swarm import run_local

    rec = None
    if cls is not None:
        rec = timed(cls)(path, scenario.to_dict(), {"transport": "local"}, dt=scenario.world.dt)
    cpu0 = time.thread_time()
    run = run_local(scenario, recorder=rec)
    cpu = time.thread_time() - cpu0  # the swarm's thread: robust to being descheduled
    steps = run.hub.counters.world_steps
    records = steps + run.hub.counters.episodes_done  # on_step calls: resets included
    out = {
        "rate": steps / run.wall_s,
        "step_us": 1e6 * run.wall_s / records,
        "cpu_us": 1e6 * cpu / records,
    }
    if rec is not None:
        t0 = time.perf_counter()
        rec.close({"bench": True})
        out["close_ms"] = 1e3 * (time.perf_counter() - t0)
        # the writer process's CPU (its build, compression and writes; start-up aside)
        out["writer_us"] = 1e6 * getattr(rec, "writer_cpu_s", 0.0) / records
        out["rec_us"] = 1e6 * rec.busy_s / records
        out["bytes_per_step"] = path.stat().st_size / records
    return out


def compare(
    scenario, variants: dict[str, type | None], reps: int, tmp: Path
) -> dict[str, dict[str, Any]]:
    """Interleaved runs of every variant (None: no recording), `reps` times, the order
    rotated each time; per variant the median figures and the median paired slowdown."""
    names = list(variants)
    one_run(scenario, None, None)  # warm-up: imports, caches
    runs: dict[str, list[dict[str, float]]] = {n: [] for n in names}
    for r in range(reps):
        order = names[r % len(names) :] + names[: r % len(names)]
        for name in order:
            cls = variants[name]
            runs[name].append(one_run(scenario, cls, tmp / f"{name}-{r}.mcap" if cls else None))
    off = runs[names[0]]
    out: dict[str, dict[str, Any]] = {}
    for name in names:
        rs = runs[name]
        row: dict[str, Any] = {
            "rate": statistics.median(x["rate"] for x in rs),
            "step_us": statistics.median(x["step_us"] for x in rs),
            "cpu_us": statistics.median(x["cpu_us"] for x in rs),
        }
        if variants[name] is not None:
            paired = [100.0 * (o["rate"] / x["rate"] - 1.0) for o, x in zip(off, rs, strict=True)]
            row["slowdown_pct"] = statistics.median(paired)
            cpu = [100.0 * (x["cpu_us"] / o["cpu_us"] - 1.0) for o, x in zip(off, rs, strict=True)]
            row["cpu_slowdown_pct"] = statistics.median(cpu)
            row["slowdown_range"] = (min(paired), max(paired))
            row["rec_us"] = statistics.median(x["rec_us"] for x in rs)
            # the recorder's own time against the step without it (a direct, quieter figure)
            row["rec_share_pct"] = (
                100.0 * row["rec_us"] / statistics.median(o["step_us"] for o in off)
            )
            row["close_ms"] = statistics.median(x["close_ms"] for x in rs)
            row["writer_us"] = statistics.median(x["writer_us"] for x in rs)
            row["bytes_per_step"] = statistics.median(x["bytes_per_step"] for x in rs)
        out[name] = row
    return out


def replay_figures(scenario, cls: type, tmp: Path, name: str) -> dict[str, float]:
    from skycell.tools.recording.mcap_read import open_recording
    from skycell.tools.recording.replay import save_rrd

    mcap = tmp / f"episode-{name}.mcap"
    one_run(scenario, cls, mcap)
    size = mcap.stat().st_size
    rec = open_recording(mcap)
    t0 = time.perf_counter()
    n = sum(1 for _ in rec.messages())
    read = time.perf_counter() - t0
    n_world = sum(1 for _ in rec.messages(["/world"]))
    rrd = tmp / f"episode-{name}.rrd"
    t0 = time.perf_counter()
    stats = save_rrd(mcap, rrd)
    conv = time.perf_counter() - t0
    return {
        "size": size,
        "messages": n,
        "per_step": size / max(n_world, 1),
        "read_s": read,
        "convert_s": conv,
        "steps": stats["steps"],
        "rrd": rrd.stat().st_size,
    }


def run(
    quick: bool = False,
    baseline: str | Path | None = None,
    reps: int | None = None,
    steps: int | None = None,
) -> str:
    tmp = Path(tempfile.mkdtemp(prefix="skycell-bench-record-"))
    steps = steps or (300 if quick else 1500)
    reps = reps or (3 if quick else 15)
    variants: dict[str, type | None] = {"no recording": None, "recording (mcap Writer)": Recorder}
    if baseline is not None:
        variants[f"baseline: {Path(baseline).parents[2].name}"] = load_recorder(baseline)
    lines = ["## Recording and replay", ""]
    rows = []
    for method in ("random",) if quick else ("random", "cmad"):
        sc = _scenario(method, steps if method == "random" else max(steps * 2 // 3, 100))
        res = compare(sc, variants, reps, tmp)
        for name, r in res.items():
            if "rec_us" not in r:
                rows.append(
                    f"| {method} | {name} | {r['rate']:,.0f} | {r['step_us']:,.0f} | "
                    f"{r['cpu_us']:,.0f} | | | | | | |"
                )
                continue
            lo, hi = r["slowdown_range"]
            rows.append(
                f"| {method} | {name} | {r['rate']:,.0f} | {r['step_us']:,.0f} | "
                f"{r['cpu_us']:,.0f} | {r['slowdown_pct']:+.1f} % ({lo:+.1f} .. {hi:+.1f}) | "
                f"{r['cpu_slowdown_pct']:+.1f} % | {r['rec_us']:.1f} | "
                f"{r['rec_share_pct']:.1f} % | {r['writer_us']:.1f} | "
                f"{r['bytes_per_step'] / 1024:.2f} |"
            )
    lines += [
        f"In-process swarm, 8 agents, 400 users, {steps} steps (cmad: two thirds of them), "
        f"{reps} interleaved repeats, medians. Slowdown: median over repeats of the paired "
        "steps/s ratio (range in brackets). CPU us/step: the swarm thread's CPU time per "
        "step (thread_time: not inflated when other processes take the cores) and its paired "
        "median slowdown. Recorder us/step: time inside the recorder's calls in the swarm's "
        "thread, measured directly; share: that over the step time without recording. Writer "
        "CPU us/step: the writer process (it builds, compresses and writes the chunks on the "
        "other core; its process_time, start-up aside). Target: recording costs <= 10 %.",
        "",
        "| method | run | steps/s | us/step | CPU us/step | slowdown | CPU slowdown "
        "| recorder us/step | share | writer CPU us/step | KiB/step |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
        *rows,
        "",
    ]
    ep = _scenario("random", 1500)
    figs = {
        name: replay_figures(ep, cls, tmp, name.split()[0])
        for name, cls in variants.items()
        if cls is not None
    }
    lines += [
        "One episode of 1500 steps, 8 UAVs, 400 users (random policy):",
        "",
        "| recorder | MCAP file | KiB/step | read back every message | replay to .rrd | .rrd |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for name, f in figs.items():
        lines.append(
            f"| {name} | {f['size'] / 1e6:.2f} MB ({f['messages']:,} messages) | "
            f"{f['per_step'] / 1024:.2f} | {f['read_s']:.2f} s | "
            f"{f['convert_s']:.2f} s ({f['steps']} steps) | {f['rrd'] / 1e6:.2f} MB |"
        )
    lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--baseline", metavar="RECORDER.py", help="another Recorder to compare")
    p.add_argument("--reps", type=int, default=None)
    p.add_argument("--steps", type=int, default=None)
    a = p.parse_args(argv)
    print(run(quick=a.quick, baseline=a.baseline, reps=a.reps, steps=a.steps))


if __name__ == "__main__":
    main()
