"""The run's plausibility bounds (protocol/bounds.py), derived from the world the hub runs.

The hub is the only side that knows the physics, so it works out what no honest message can
exceed (the area, the battery, the largest energy one step can cost) and hands it to every
agent in its Welcome; the agents check their neighbours' telemetry and the hub's observations
against it without ever seeing the world.
"""

from __future__ import annotations

import numpy as np

from skycell.hub.config import WorldConfig
from skycell.hub.energy import StepEnergy
from skycell.protocol.bounds import Bounds

_GRID = 41  # points per axis of the displacement disc searched for the costliest step


def largest_step_energy(world: WorldConfig) -> float:
    """The most energy (J) any displacement the world executes in one step can cost: the
    maximum over a grid of the disc |d| <= reach (horizontal and vertical parts; the level
    power is not monotone in speed, so the rim alone is not enough), plus 1 % for the grid."""
    reach = max(world.uavs.xy_step, world.uavs.z_step)
    h = np.linspace(0.0, reach, _GRID)
    v = np.linspace(-reach, reach, 2 * _GRID - 1)
    hh, vv = np.meshgrid(h, v)
    keep = hh**2 + vv**2 <= reach**2 * (1 + 1e-12)
    moves = np.stack([hh[keep], np.zeros(int(keep.sum())), vv[keep]], axis=-1)
    return 1.01 * StepEnergy(world.dt, world.energy).largest(moves)


def bounds_of(world: WorldConfig, episodes: int) -> Bounds:
    """What the hub of this world welcomes its agents with under "bounds"."""
    a = world.area
    return Bounds(
        width=float(a.width),
        height=float(a.height),
        h_min=float(a.h_min),
        h_max=float(a.h_max),
        battery_j=float(world.uavs.battery_j),
        step_energy_max=largest_step_energy(world),
        reach=float(max(world.uavs.xy_step, world.uavs.z_step)),
        steps=int(world.steps),
        episodes=int(episodes),
        n_users=int(sum(g.count for g in world.users)),
    )
