"""A batch equals its single runs, bit for bit; same seed same run; seeds differ."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from _world_helpers import mixed_cfg
from _world_helpers import trajectory as world_trajectory

from skycell.hub import channel
from skycell.hub.world import StepInfo, World

FIELDS = [f.name for f in dataclasses.fields(StepInfo)]


def trajectory(seeds, rows=None, steps=25, episodes=2):
    """The mixed world's random-action runs (_world_helpers.trajectory)."""
    return world_trajectory(mixed_cfg(), seeds, rows, steps, episodes)


def test_batch_equals_single_runs():
    seeds = [3, 1, 4, 7, 5]
    batch, bsum = trajectory(seeds)
    for r, s in enumerate(seeds):
        single, ssum = trajectory([s], rows=[r])
        for b, o in zip(batch, single, strict=True):
            assert b.step == o.step
            for f in FIELDS:
                x, y = getattr(b, f), getattr(o, f)
                if isinstance(x, np.ndarray):
                    np.testing.assert_array_equal(x[r], y[0], err_msg=f)
        for k in bsum:
            assert bsum[k][r] == ssum[k][0], k


def test_channel_tiling_does_not_change_results(monkeypatch):
    seeds = [9, 8, 7]
    ref, _ = trajectory(seeds, steps=5, episodes=1)
    monkeypatch.setattr(channel, "TILE_ELEMENTS", 16)  # forces user-axis tiles and threads
    monkeypatch.setattr(channel, "FAST_ELEMENTS", 0)
    tiled, _ = trajectory(seeds, steps=5, episodes=1)
    for a, b in zip(ref, tiled, strict=True):
        for f in ("serving", "sinr", "score", "score_free"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
        # per-UAV rates are sums over user tiles: the same up to rounding
        np.testing.assert_allclose(a.rate, b.rate, rtol=1e-12)


def test_same_seed_same_run_different_seed_differs():
    a, _ = trajectory([42, 42, 43], steps=10, episodes=1)
    b, _ = trajectory([42, 42, 43], rows=[0, 0, 0], steps=10, episodes=1)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.user_pos, y.user_pos)  # users ignore the UAVs
    for x in a:
        np.testing.assert_array_equal(x.user_pos[0], x.user_pos[1])
    assert not np.array_equal(a[-1].user_pos[1], a[-1].user_pos[2])
    assert not np.array_equal(a[0].pos[1], a[0].pos[2])


def test_episodes_differ():
    w = World(mixed_cfg(), [1])
    p0 = w.reset().user_pos
    p1 = w.reset().user_pos
    assert not np.array_equal(p0, p1)


def _all_fields_equal(a, b):
    for x, y in zip(a, b, strict=True):
        assert x.step == y.step
        for f in FIELDS:
            p, q = getattr(x, f), getattr(y, f)
            if isinstance(p, np.ndarray):
                assert p.dtype == q.dtype, f
                np.testing.assert_array_equal(p, q, err_msg=f)


def test_fast_paths_equal_general_paths(monkeypatch):
    """Every small-size shortcut gives the general path's numbers bit for bit: the one-tile
    channel, per-user edge tables, blocks of mobility normals, the energy memos, and mobility
    shards on threads."""
    from skycell.hub import energy, mobility, world

    seeds = [3, 1, 4, 7, 5]
    for cfg_seeds in (seeds, [seeds[1]]):
        fast, fsum = trajectory(cfg_seeds, steps=30)
        with monkeypatch.context() as m:
            m.setattr(channel, "FAST_PATH", False)
            m.setattr(mobility.GaussMarkov, "HEAD_TABLE_USERS", 0)
            m.setattr(mobility.GaussMarkov, "NOISE_ELEMENTS", 0)
            m.setattr(energy.StepEnergy, "SMALL", 0)
            m.setattr(energy.StepEnergy, "MEMO_LIMIT", 0)
            m.setattr(world, "MOBILITY_SHARD_MIN", 0)
            slow, ssum = trajectory(cfg_seeds, steps=30)
        _all_fields_equal(fast, slow)
        for k in fsum:
            np.testing.assert_array_equal(fsum[k], ssum[k], err_msg=k)


def test_fast_channel_equals_tiled_channel_all_models(monkeypatch):
    """The one-tile channel against the general tile, per coverage model, with dead UAVs."""
    rng = np.random.default_rng(7)
    from skycell.hub.config import ChannelConfig

    models = [(m, True) for m in ("a2g", "los", "disk")] + [(m, False) for m in ("a2g", "los")]
    for model, interference in models:
        cfg = ChannelConfig(model=model, interference=interference)
        k = channel.ChannelConstants.from_config(cfg)
        for R, U, N in ((1, 8, 400), (3, 5, 37), (1, 1, 10)):
            user_xy = rng.uniform(0, 1000, (R, N, 2))
            pos = np.concatenate(
                [rng.uniform(0, 1000, (R, U, 2)), rng.uniform(50, 300, (R, U, 1))], axis=2
            )
            for alive in (np.ones((R, U), bool), rng.random((R, U)) < 0.6):
                a = channel.compute_channel(user_xy, pos, alive, k)
                with monkeypatch.context() as m:
                    m.setattr(channel, "FAST_PATH", False)
                    b = channel.compute_channel(user_xy, pos, alive, k)
                for f in dataclasses.fields(channel.ChannelResult):
                    x, y = getattr(a, f.name), getattr(b, f.name)
                    if x is not None and y is not None:
                        assert x.dtype == y.dtype, f.name
                        np.testing.assert_array_equal(x, y, err_msg=f.name)


@pytest.mark.parametrize(
    ("model", "environment", "interference"),
    [
        ("a2g", "urban", True),
        ("a2g", "highrise-urban", True),
        ("a2g", "suburban", False),
        ("los", "urban", True),
        ("disk", "urban", True),
    ],
)
def test_channel_batch_equals_single_runs_paper_size(monkeypatch, model, environment, interference):
    """8 UAVs x 400 users (the distance matrix product per run): a batch of R runs, in one
    tile, in several tiles or on threads, gives each run's numbers bit for bit as alone."""
    rng = np.random.default_rng(11)
    monkeypatch.setattr(channel, "TILE_ELEMENTS", 1 << 16)  # 27 runs: two tiles
    cfg = mixed_cfg().channel
    cfg.model, cfg.environment, cfg.interference = model, environment, interference
    k = channel.ChannelConstants.from_config(cfg)
    R, U, N = 27, 8, 400
    user_xy = rng.uniform(0, 1000, (R, N, 2))
    pos = np.concatenate([rng.uniform(0, 1000, (R, U, 2)), rng.uniform(50, 300, (R, U, 1))], 2)
    alive = rng.random((R, U)) < 0.8
    alive[::3] = True
    singles = [
        channel.compute_channel(user_xy[r : r + 1], pos[r : r + 1], alive[r : r + 1], k)
        for r in range(R)
    ]
    for n in (R, 5):  # 27 runs: two tiles on threads; 5 runs: one tile
        b = channel.compute_channel(user_xy[:n], pos[:n], alive[:n], k)
        for r in range(n):
            for f in (
                "serving",
                "sinr",
                "nearest",
                "free_connected",
                "score",
                "score_free",
                "uav_rate",
                "n_connected",
            ):
                np.testing.assert_array_equal(getattr(b, f)[r], getattr(singles[r], f)[0], f)


def test_rng_blocks_of_steps_equal_step_by_step_draws():
    """bits_steps (the mobility noise's blocks) gives each step's bits() exactly, and each
    salt is the Python-integer SplitMix64 of its coordinates."""
    from skycell.hub import rng as rngmod

    r = rngmod.RunRNG([0, 5, 2**63 + 7])
    block = r.bits_steps(3, 2048, 17, 9, 11)  # (R, steps, n)
    for s in range(9):
        np.testing.assert_array_equal(block[:, s], r.bits(3, 2048, 17 + s, 11))
    key = rngmod.mix_int((2**63 + 7) ^ rngmod._K0)
    first = rngmod.mix_int(((key ^ rngmod.salt(3, 2048, 20)) + rngmod.GOLDEN) & rngmod.MASK64)
    assert int(block[2, 3, 0]) == first
