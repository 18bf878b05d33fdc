"""tools/bench/channel.py compares numpy's channel with a torch version of its core: the
comparison means something only if both compute the same thing, which is what is tested here
(the timings live in docs/BENCHMARKS.md)."""

from __future__ import annotations

import numpy as np
import torch

from skycell.hub import channel as ch
from skycell.tools.bench import channel as bench


def test_the_torch_core_serves_the_users_numpy_serves():
    w = bench._world(6)
    k, pos = w.consts, w.pos
    cols = ch.user_columns(w.user_xy)
    rows = np.empty((6, pos.shape[1], 4))
    rows[..., :2] = -2.0 * pos[..., :2]
    rows[..., 2] = 1.0
    rows[..., 3] = (pos * pos).sum(axis=2)
    h2 = torch.from_numpy((pos[..., 2:3] ** 2).astype(np.float32))
    counts = bench.torch_core(torch.from_numpy(rows), torch.from_numpy(cols), h2, k).numpy()
    score = ch.compute_channel(w.user_xy, pos, w.alive, k, True, cols).score
    assert counts.shape == score.shape == (6, 8)
    assert counts.sum() > 0  # someone is served: the comparison is not of two zeros
    assert (counts == score).all()


def test_the_tile_cases_leave_the_channel_as_they_found_it():
    saved = ch.TILE_ELEMENTS, ch.THREADS
    cases = bench.tiles(4, repeats=1, rounds=1)
    assert (ch.TILE_ELEMENTS, ch.THREADS) == saved
    assert sorted((t, n) for t, n, _ in cases) == sorted(
        (1 << e, n) for e in (16, 18, 20) for n in (1, 2)
    )
    assert all(s > 0 for _, _, s in cases)
