"""User mobility (docs/MODEL.md, Ground users)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from _world_helpers import small_cfg

from skycell.hub.world import World


def run_users(cfg, steps, seeds=(0,)):
    w = World(cfg, list(seeds))
    track = [w.reset().user_pos]
    hover = np.zeros((len(seeds), cfg.uavs.count, 3))
    for _ in range(steps):
        track.append(w.step(hover).user_pos)
    return np.stack(track)  # (T+1, R, N, 2)


@pytest.mark.parametrize("model", ["static", "rw", "rwp", "gmm"])
@pytest.mark.parametrize("size", [(60.0, 40.0), (50.0, 50.0)])  # a square: GMM's 5-zone table
def test_users_stay_in_area(model, size):
    cfg = small_cfg(uavs=1, users=60, mobility=model)
    width, height = size
    cfg.area.width, cfg.area.height = width, height  # small: borders are hit all the time
    cfg.area.h_min = 10.0
    tr = run_users(cfg, 300, seeds=(1, 2))
    assert (tr[..., 0] >= 0).all() and (tr[..., 0] <= width).all()
    assert (tr[..., 1] >= 0).all() and (tr[..., 1] <= height).all()
    step = np.linalg.norm(np.diff(tr, axis=0), axis=-1)
    assert step.max() <= cfg.mobility.speed_max * cfg.dt * (1 + 1e-6)  # float32 headings
    if model == "static":
        assert step.max() == 0.0
    else:
        assert step.mean() > 0.05


def test_gmm_alpha_one_moves_in_straight_lines():
    cfg = small_cfg(uavs=1, users=50, mobility="gmm")
    cfg.area.width = cfg.area.height = 100_000.0
    cfg.mobility.gmm_alpha = 1.0
    tr = run_users(cfg, 80)[:, 0]  # (T+1, N, 2)
    far = (tr[0] > 500).all(axis=1) & (tr[0] < 99_500).all(axis=1)
    assert far.sum() > 40
    d = np.diff(tr[:, far], axis=0)
    np.testing.assert_allclose(d, np.broadcast_to(d[0], d.shape), atol=1e-9)
    assert (np.linalg.norm(d[0], axis=-1) > 0).mean() > 0.9


def _mean_x_after(edge_fraction: float, steps: int = 60) -> float:
    cfg = small_cfg(uavs=1, users=400, mobility="gmm")
    cfg.mobility.gmm_edge_fraction = edge_fraction
    w = World(cfg, [5])
    w.reset()
    xy = np.stack([np.full(400, 20.0), np.linspace(300, 700, 400)], axis=-1)[None]
    w.set_positions(user_pos=xy)
    for _ in range(steps):
        info = w.step(np.zeros((1, 1, 3)))
    return float(info.user_pos[0, :, 0].mean())


def test_gmm_edge_rule_turns_users_inwards():
    """Users starting 20 m from the left border head right (+x) under Camp's edge rule; without
    it they mill about near the border (about 27 m after 60 s, against about 62 m)."""
    with_rule, without = _mean_x_after(0.1), _mean_x_after(0.0)
    assert with_rule > 50.0 and without < 40.0


@pytest.mark.parametrize("table", [True, False])  # the per-user heading table, or not
def test_gmm_users_stay_spread_after_an_episode(table, monkeypatch):
    """Model version 2: the inward heading persists after a user leaves the border band. World
    v1 fell back to the initial heading there and walked every user back to the border: after
    1500 steps about half of them were in the 10 % band and none in the central quarter."""
    from skycell.hub import mobility

    if not table:
        monkeypatch.setattr(mobility.GaussMarkov, "HEAD_TABLE_USERS", 0)
    cfg = small_cfg(uavs=1, users=200, mobility="gmm")
    cfg.users[0].placement = "blocks"  # as paper-gmm starts them
    tr = run_users(cfg, 1500, seeds=(0, 1, 2))
    assert (tr >= 0).all() and (tr <= 1000).all()
    x, y = tr[-1, ..., 0], tr[-1, ..., 1]
    centre = ((x >= 250) & (x <= 750) & (y >= 250) & (y <= 750)).mean()
    band = ((x < 100) | (x > 900) | (y < 100) | (y > 900)).mean()
    assert centre >= 0.15
    assert band < 0.36  # below the band's share of the area: nobody piles on the border


def test_gmm_mean_heading_persists_after_the_band():
    """A user sent out of the left band keeps heading right (+x) on average for the whole
    crossing; one that never met a border keeps its own heading."""
    cfg = small_cfg(uavs=1, users=400, mobility="gmm")
    w = World(cfg, [5])
    w.reset()
    xy = np.stack([np.full(400, 20.0), np.linspace(300, 700, 400)], axis=-1)[None]
    w.set_positions(user_pos=xy)
    for _ in range(400):  # ~400 m at 1 m/s: well past the band (100 m)
        info = w.step(np.zeros((1, 1, 3)))
    x = info.user_pos[0, :, 0]
    assert np.median(x) > 300.0


def test_rwp_mean_speed_does_not_decay():
    cfg = small_cfg(uavs=1, users=300, mobility="rwp")
    tr = run_users(cfg, 4000)[:, 0]
    speed = np.linalg.norm(np.diff(tr, axis=0), axis=-1).mean(axis=1)  # per step
    early, late = speed[500:1500].mean(), speed[3000:4000].mean()
    assert late > 0.2
    assert 0.75 < late / early < 1.33


def test_rw_directions_uniform_and_in_radians():
    cfg = small_cfg(uavs=1, users=4000, mobility="rw")
    cfg.area.width = cfg.area.height = 100_000.0
    w = World(cfg, [11])
    w.reset()
    xy = np.full((1, 4000, 2), 50_000.0)
    w.set_positions(user_pos=xy)
    info = w.step(np.zeros((1, 1, 3)))
    d = info.user_pos[0] - 50_000.0
    ang = np.mod(np.arctan2(d[:, 1], d[:, 0]), 2 * math.pi)
    counts, _ = np.histogram(ang, bins=16, range=(0, 2 * math.pi))
    chi2 = ((counts - 250.0) ** 2 / 250.0).sum()
    assert chi2 < 37.7  # chi-square, 15 dof, p = 0.001
    speed = np.linalg.norm(d, axis=1)
    assert speed.max() <= 2.0
    scounts, _ = np.histogram(speed, bins=10, range=(0, 2))
    assert ((scounts - 400.0) ** 2 / 400.0).sum() < 27.9  # 9 dof, p = 0.001
