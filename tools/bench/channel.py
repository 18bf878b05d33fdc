"""Benchmark of two choices the channel code makes (hub/channel.py): the tile size its batch is
cut into, and numpy rather than torch for the world.

`run(quick)` returns a Markdown section; `python -m skycell.tools.bench.channel [--quick]`
prints it. Both comparisons alternate their cases in one process, round by round, and report
medians and the per-round ratio, so the load of a shared machine falls on every case alike.

- Tiles: the heavy (runs x UAVs x users) part is computed tile by tile on the hub's worker
  threads. Small tiles leave the numpy calls' Python overhead (taken under the GIL) to
  serialise the threads; large ones fall out of the caches. The section times
  `compute_channel` at 2000 runs of 8 x 400 with `TILE_ELEMENTS` at 2^16, 2^18 (the default)
  and 2^20, on one thread and on two.
- float32 against float64 for the elementwise functions the channel (acos, exp2) and the users'
  mobility (cos, sin) call: numpy vectorises the float32 ones, which is why both compute in
  float32 (hub/channel.py, hub/mobility.py).
- numpy against torch: the channel's core (squared distances as one matrix product per run,
  float32 a2g gains, strongest link, SINR, connectivity and per-UAV counts) written in torch on
  the CPU with as many threads as the hub uses, against numpy's `compute_channel` on the same
  positions (which does all of that and more). The world stays numpy whatever this shows: its
  bit-for-bit guarantees (a batch equals its single runs, docs/MODEL.md) are built on numpy's
  elementwise float32 functions; this records what the choice costs or saves.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from skycell.hub import channel as ch
from skycell.hub.config import WorldConfig
from skycell.hub.world import World


def _world(R: int) -> World:
    cfg = WorldConfig()  # 8 UAVs, 400 users, a2g urban: the default scenario's world
    w = World(cfg, list(range(R)))
    w.reset()
    rng = np.random.default_rng(0)
    for _ in range(5):  # off the start grid: UAVs at assorted heights and places
        w.step_discrete(rng.integers(0, 7, (R, cfg.uavs.count)))
    return w


def _time(fn, repeats: int) -> float:
    fn()  # warm: buffers, thread pool
    per = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        per.append(time.perf_counter() - t0)
    return float(np.median(per))


def tiles(R: int, repeats: int, rounds: int) -> list[tuple[int, int, float]]:
    """(tile elements, threads, median seconds per compute_channel) per case."""
    w = _world(R)
    args = (w.user_xy, w.pos, w.alive, w.consts, True, ch.user_columns(w.user_xy))
    cases = [(1 << e, t) for t in (1, 2) for e in (16, 18, 20)]
    saved = ch.TILE_ELEMENTS, ch.THREADS
    times: dict[tuple[int, int], list[float]] = {c: [] for c in cases}
    try:
        for _ in range(rounds):
            for tile, threads in cases:
                ch.TILE_ELEMENTS, ch.THREADS = tile, threads
                times[(tile, threads)].append(_time(lambda: ch.compute_channel(*args), repeats))
    finally:
        ch.TILE_ELEMENTS, ch.THREADS = saved
    return [(t, n, float(np.median(times[(t, n)]))) for t, n in cases]


def torch_core(rows: torch.Tensor, cols: torch.Tensor, h2: torch.Tensor, k) -> torch.Tensor:
    """The channel's core in torch (float64 distances, float32 gains): per-UAV served counts.
    rows (R, U, 4), cols (R, 4, N), h2 (R, U, 1) squared altitudes."""
    d2 = torch.bmm(rows, cols)
    g = d2.reciprocal().to(torch.float32)
    v = (g * (2.0 * h2) - 1.0).clamp_(-1.0, 1.0).arccos_()
    v.mul_(k.a2g_m32).exp2_().add_(k.a2g_inv2c32)
    g.mul_(torch.exp2(k.a2g_d32 / v))
    gmax, who = g.max(dim=1)
    sinr = gmax / (g.sum(dim=1) - gmax + k.noise32)
    conn = sinr > k.threshold32
    served = torch.where(conn, who, torch.full_like(who, g.shape[1]))
    counts = torch.zeros((g.shape[0], g.shape[1] + 1), dtype=torch.int64)
    counts.scatter_add_(1, served, torch.ones_like(served))
    return counts[:, :-1]


def numpy_torch(R: int, repeats: int, rounds: int) -> tuple[float, float, bool]:
    """(numpy s, torch s per call, the two agree on every run's per-UAV served counts)."""
    w = _world(R)
    k = w.consts
    pos = w.pos
    cols = ch.user_columns(w.user_xy)
    rows = np.empty((R, pos.shape[1], 4))
    rows[..., :2] = -2.0 * pos[..., :2]
    rows[..., 2] = 1.0
    rows[..., 3] = (pos * pos).sum(axis=2)
    t_rows, t_cols = torch.from_numpy(rows), torch.from_numpy(cols)
    h2 = torch.from_numpy((pos[..., 2:3] ** 2).astype(np.float32))
    threads = torch.get_num_threads()
    torch.set_num_threads(ch.THREADS)
    try:
        same = bool(
            (torch_core(t_rows, t_cols, h2, k).numpy() == ch.compute_channel(
                w.user_xy, pos, w.alive, k, True, cols).score).all()
        )  # fmt: skip
        n_t, t_t = [], []
        for _ in range(rounds):
            n_t.append(
                _time(lambda: ch.compute_channel(w.user_xy, pos, w.alive, k, True, cols),
                      repeats)
            )  # fmt: skip
            t_t.append(_time(lambda: torch_core(t_rows, t_cols, h2, k), repeats))
    finally:
        torch.set_num_threads(threads)
    return float(np.median(n_t)), float(np.median(t_t)), same


def precisions(n: int, repeats: int, rounds: int) -> list[tuple[str, float, float]]:
    """(function, float32 s, float64 s) of each elementwise function over n values."""
    x64 = np.random.default_rng(0).uniform(-1.0, 1.0, n)
    x32 = x64.astype(np.float32)
    funcs = (("arccos", np.arccos), ("exp2", np.exp2), ("cos", np.cos), ("sin", np.sin))
    out = []
    for name, f in funcs:
        t32, t64 = [], []
        o32, o64 = np.empty_like(x32), np.empty_like(x64)
        for _ in range(rounds):
            t32.append(_time(lambda f=f, o=o32: f(x32, out=o), repeats))
            t64.append(_time(lambda f=f, o=o64: f(x64, out=o), repeats))
        out.append((name, float(np.median(t32)), float(np.median(t64))))
    return out


def run(quick: bool = False) -> str:
    R, repeats, rounds = (200, 3, 2) if quick else (2000, 5, 3)
    lines = [
        "## Channel choices: tile size, numpy against torch",
        "",
        f"`compute_channel` (hub/channel.py) on {R} runs of 8 UAVs x 400 users, `a2g` urban, "
        f"UAVs moved 5 random steps off their start; median of {repeats} calls per case, "
        f"cases alternated over {rounds} rounds. Command: `python -m skycell.tools.bench "
        f"--only channel`.{' Quick run: small, noisy.' if quick else ''}",
        "",
        "| tile (runs x UAVs x users) | 1 thread | 2 threads | 2 threads / 1 |",
        "| --- | ---: | ---: | ---: |",
    ]
    res = {(t, n): s for t, n, s in tiles(R, repeats, rounds)}
    for t in sorted({t for t, _ in res}):
        default = " (default)" if t == ch.TILE_ELEMENTS else ""
        lines.append(
            f"| 2^{t.bit_length() - 1}{default} | {res[(t, 1)] * 1e3:.1f} ms | "
            f"{res[(t, 2)] * 1e3:.1f} ms | {res[(t, 2)] / res[(t, 1)]:.2f} |"
        )
    n = R * 8 * 400
    lines += [
        "",
        f"Elementwise functions on {n:,} values (a batch's links), numpy {np.__version__}:",
        "",
        "| function | float32 | float64 | float64 / float32 |",
        "| --- | ---: | ---: | ---: |",
    ]
    for name, t32, t64 in precisions(n, repeats, rounds):
        lines.append(f"| `{name}` | {t32 * 1e3:.2f} ms | {t64 * 1e3:.2f} ms | {t64 / t32:.1f} |")
    n_s, t_s, same = numpy_torch(R, repeats, rounds)
    lines += [
        "",
        f"The channel's core in torch ({ch.THREADS} CPU thread(s), torch {torch.__version__}) "
        f"against numpy's whole `compute_channel` on the same positions (per-UAV served "
        f"counts {'equal' if same else 'NOT equal'} on every run):",
        "",
        "| | per call | torch / numpy |",
        "| --- | ---: | ---: |",
        f"| numpy, `compute_channel` (everything the step needs) | {n_s * 1e3:.1f} ms | |",
        f"| torch, the core only (gains, SINR, counts) | {t_s * 1e3:.1f} ms | {t_s / n_s:.2f} |",
        "",
    ]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="200 runs, 2 rounds")
    print(run(quick=ap.parse_args().quick))


if __name__ == "__main__":
    main()
