"""Episode figures (docs/MODEL.md: Connectivity and fairness, Energy, Evaluation) on hand-made
numbers."""

from __future__ import annotations

import numpy as np
import pytest
from _world_helpers import small_cfg

from skycell.hub.metrics import EpisodeMetrics, jain
from skycell.hub.world import World


def test_jain():
    assert jain(np.zeros(5)) == 0.0
    assert jain(np.ones(4)) == pytest.approx(1.0)
    assert jain(np.array([1.0, 0, 0, 0])) == pytest.approx(0.25)
    assert jain(np.array([1.0, 2, 3])) == pytest.approx(36 / 42)
    x = np.array([[1.0, 2.0, 99.0], [0.0, 0.0, 5.0]])
    m = np.array([[True, True, False], [True, True, False]])
    np.testing.assert_allclose(jain(x, m), [9 / 10, 0.0])


def test_episode_figures_by_hand():
    m = EpisodeMetrics(R=1, U=2, N=3)
    # step 1: UAV rates 3 and 1 bit/s, energies 2 and 2 J; users 0, 1 connected
    m.update(
        np.array([[3.0, 1.0]]),
        np.array([[2.0, 2.0]]),
        np.array([[1, 1, 0]], bool),
        np.array([[2, 0]]),
        np.array([[True, True]]),
        np.array([[False, False]]),
        1.0,
    )
    # step 2: only UAV 0 alive (UAV 1 died): rate 6, energy 4 + 0; user 0 connected
    m.update(
        np.array([[6.0, 0.0]]),
        np.array([[4.0, 0.0]]),
        np.array([[1, 0, 0]], bool),
        np.array([[1, 0]]),
        np.array([[True, False]]),
        np.array([[False, True]]),
        1.0,
    )
    s = m.summary()
    assert s["total_bits"][0] == 10.0
    assert s["total_energy_j"][0] == 8.0
    assert s["energy_efficiency_bits_per_joule"][0] == pytest.approx(10 / 8)
    assert s["coverage_pct"][0] == pytest.approx(100 * (2 / 3 + 1 / 3) / 2)
    # users' time-averaged coverage: 1, 0.5, 0 -> (1.5)^2 / (3 * 1.25)
    assert s["fairness_users"][0] == pytest.approx(2.25 / 3.75)
    # load: step 1 Jain([2, 0]) = 0.5; step 2 Jain([1]) over the alive UAV = 1
    assert s["fairness_load"][0] == pytest.approx(0.75)
    assert s["deaths"][0] == 1 and s["steps"][0] == 2


def test_world_summary_is_consistent_with_steps():
    cfg = small_cfg(uavs=3, users=50, mobility="rw")
    w = World(cfg, [1, 2])
    w.reset()
    bits = np.zeros(2)
    energy = np.zeros(2)
    rng = np.random.default_rng(0)
    for _ in range(20):
        info = w.step(World.discrete_moves(rng.integers(0, 7, (2, 3)), cfg))
        bits += info.rate.sum(axis=1) * cfg.dt
        energy += info.energy.sum(axis=1)
        np.testing.assert_array_equal(info.score.sum(axis=1), (info.serving >= 0).sum(axis=1))
    s = w.episode_summary()
    np.testing.assert_allclose(s["total_bits"], bits)
    np.testing.assert_allclose(s["energy_efficiency_bits_per_joule"], bits / energy)
    assert set(s) == {
        "energy_efficiency_bits_per_joule",
        "coverage_pct",
        "total_energy_j",
        "total_bits",
        "fairness_users",
        "fairness_load",
        "deaths",
        "steps",
    }
    assert all(v.shape == (2,) for v in s.values())
