"""Small world configurations for the hub tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from skycell.hub.config import UserGroup, WorldConfig
from skycell.hub.world import World

DRUMCONDRA = Path(__file__).resolve().parents[2] / "shared/data/drumcondra_bins_126.csv"


def small_cfg(uavs: int = 2, users: int = 1, mobility: str = "static", **kw) -> WorldConfig:
    cfg = WorldConfig(users=[UserGroup(count=users, placement="uniform", mobility=mobility)])
    cfg.uavs.count = uavs
    for k, v in kw.items():
        setattr(cfg, k, v)
    return cfg


def mixed_cfg(uavs: int = 4) -> WorldConfig:
    """Every placement and mobility model at once, small."""
    cfg = WorldConfig(
        users=[
            UserGroup(count=10, placement="uniform", mobility="static"),
            UserGroup(count=12, placement="blocks", mobility="gmm"),
            UserGroup(count=9, placement="clusters", mobility="rw", clusters=3),
            UserGroup(count=11, placement="uniform", mobility="rwp"),
        ]
    )
    cfg.uavs.count = uavs
    return cfg


def trajectory(cfg: WorldConfig, seeds, rows=None, steps: int = 25, episodes: int = 2):
    """Run `seeds` with random actions; run r takes row rows[r] of a fixed action table, so a
    single run can be given exactly the actions its twin had in a batch. Returns every step's
    info and the episode summary."""
    rows = list(range(len(seeds))) if rows is None else rows
    w = World(cfg, seeds)
    rng = np.random.default_rng(123)
    out = []
    for _ in range(episodes):
        out.append(w.reset())
        for _ in range(steps):
            a = rng.integers(0, 7, (8, cfg.uavs.count))
            out.append(w.step(World.discrete_moves(a[rows], cfg)))
    return out, w.episode_summary()
