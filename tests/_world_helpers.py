"""Small world configurations for the hub tests."""

from __future__ import annotations

from pathlib import Path

from skycell.hub.config import UserGroup, WorldConfig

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
