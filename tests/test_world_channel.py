"""SINR, association and rates against hand computations (SPEC 1.1)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from _world_helpers import small_cfg

from skycell.hub.channel import db_to_linear, dbm_to_watt
from skycell.hub.world import World

C = 299_792_458.0


def hand(cfg, uavs, user):
    """Received powers in watts, by the book: beta P d^-2 with beta = (c / 4 pi f)^2."""
    beta = (C / (4 * math.pi * cfg.channel.carrier_hz)) ** 2
    p = 10 ** ((cfg.channel.tx_power_dbm - 30) / 10)
    noise = 10 ** ((cfg.channel.noise_dbm - 30) / 10)
    pw = [beta * p / ((u[0] - user[0]) ** 2 + (u[1] - user[1]) ** 2 + u[2] ** 2) for u in uavs]
    return pw, noise


def world_at(cfg, uavs, users):
    w = World(cfg, [0])
    w.reset()
    return w.set_positions(np.array([uavs], float), np.array([users], float))


def test_db_conversions():
    assert dbm_to_watt(20.0) == pytest.approx(0.1)
    assert dbm_to_watt(-130.0) == pytest.approx(1e-16)
    assert db_to_linear(5.0) == pytest.approx(3.16227766)
    assert db_to_linear(0.0) == 1.0


def test_beta_is_free_space_gain():
    assert small_cfg().channel.beta == pytest.approx(1.4239e-4, rel=1e-3)


def test_two_uavs_sinr_association_rate():
    cfg = small_cfg(uavs=2, users=3)
    uavs = [(100.0, 100.0, 100.0), (400.0, 100.0, 100.0)]
    users = [(100.0, 100.0), (250.0, 100.0), (390.0, 120.0)]
    info = world_at(cfg, uavs, users)
    thr = 10 ** (5 / 10)
    exp_serving, exp_rate = [], np.zeros(2)
    for i, u in enumerate(users):
        pw, noise = hand(cfg, uavs, u)
        j = int(np.argmax(pw))
        sinr = pw[j] / (sum(pw) - pw[j] + noise)
        assert info.sinr[0, i] == pytest.approx(sinr, rel=1e-5)
        conn = sinr > thr
        exp_serving.append(j if conn else -1)
        if conn:
            exp_rate[j] += 1e6 * math.log2(1 + sinr)
    # user 0 right below UAV 0: SINR = 1e-4 / 1e-5 = 10 (noise negligible)
    assert info.sinr[0, 0] == pytest.approx(10.0, rel=1e-4)
    # user 1 half way: SINR 1 (0 dB) < 5 dB: not connected
    assert exp_serving == [0, -1, 1]
    np.testing.assert_array_equal(info.serving[0], exp_serving)
    np.testing.assert_allclose(info.rate[0], exp_rate, rtol=1e-5)
    assert info.rate[0, 0] == pytest.approx(1e6 * math.log2(11), rel=1e-4)
    np.testing.assert_array_equal(info.score[0], [1, 1])
    # interference-free: every user connected to its nearest UAV (noise is tiny); the tie at
    # user 1 goes to the lower id
    np.testing.assert_array_equal(info.score_free[0], [2, 1])
    assert info.coverage[0] == pytest.approx(2 / 3)


def test_three_uavs_two_interferers():
    cfg = small_cfg(uavs=3, users=2)
    uavs = [(500.0, 500.0, 100.0), (700.0, 500.0, 150.0), (500.0, 800.0, 50.0)]
    users = [(520.0, 510.0), (650.0, 700.0)]
    info = world_at(cfg, uavs, users)
    for i, u in enumerate(users):
        pw, noise = hand(cfg, uavs, u)
        j = int(np.argmax(pw))
        sinr = pw[j] / (sum(pw) - pw[j] + noise)
        assert info.sinr[0, i] == pytest.approx(sinr, rel=1e-5)
        assert info.serving[0, i] == (j if sinr > db_to_linear(5) else -1)


def test_interference_free_model():
    cfg = small_cfg(uavs=2, users=1)
    cfg.channel.model = "interference-free"
    uavs = [(100.0, 100.0, 100.0), (250.0, 100.0, 100.0)]
    info = world_at(cfg, uavs, [(175.0, 100.0)])  # equidistant: SINR model would refuse
    pw, noise = hand(cfg, uavs, (175.0, 100.0))
    assert info.sinr[0, 0] == pytest.approx(pw[0] / noise, rel=1e-5)
    assert info.serving[0, 0] == 0
    assert info.rate[0, 0] == pytest.approx(1e6 * math.log2(1 + pw[0] / noise), rel=1e-5)


def test_noise_matters_far_away():
    """One UAV, a user far enough that SNR falls below 5 dB: not connected, even alone."""
    cfg = small_cfg(uavs=1, users=2)
    cfg.area.width = cfg.area.height = 1e6
    pw, noise = hand(cfg, [(0.0, 0.0, 100.0)], (300_000.0, 0.0))
    assert pw[0] / noise < db_to_linear(5)
    info = world_at(cfg, [(0.0, 0.0, 100.0)], [(300_000.0, 0.0), (100_000.0, 0.0)])
    pw2, _ = hand(cfg, [(0.0, 0.0, 100.0)], (100_000.0, 0.0))
    assert pw2[0] / noise > db_to_linear(5)
    np.testing.assert_array_equal(info.serving[0], [-1, 0])


def test_disk_model():
    cfg = small_cfg(uavs=2, users=4)
    cfg.channel.model = "disk"
    uavs = [(500.0, 500.0, 100.0), (560.0, 500.0, 200.0)]
    # radii: 100 * sqrt(1.21^2 - 1) = 68.1 m and 136.3 m
    users = [(530.0, 500.0), (450.0, 500.0), (640.0, 500.0), (800.0, 500.0)]
    info = world_at(cfg, uavs, users)
    # 530: both cover, A nearer; 450: both cover (B at 110 m < 136), A nearer;
    # 640: A is nearer in 3D (172 m vs 215 m) but does not cover (140 m > 68 m): B;
    # 800: nobody covers
    np.testing.assert_array_equal(info.serving[0], [0, 0, 1, -1])
    pw, noise = hand(cfg, uavs, users[2])
    assert info.sinr[0, 2] == pytest.approx(pw[1] / (pw[0] + noise), rel=1e-5)
    assert info.rate[0, 1] == pytest.approx(1e6 * math.log2(1 + pw[1] / (pw[0] + noise)), 1e-5)
    np.testing.assert_array_equal(info.score[0], [2, 1])
