"""The `spread` reference policy (docs/MODEL.md, Reference policies): a floor a learner has to
clear, built only from what every agent is told (the area, its id, the fleet size).

Every UAV flies straight to its own cell centre of a rows x cols grid over the area and hovers
there for the rest of the episode. No messages, no learning, no randomness: what is left of a
learner's energy efficiency above it is what learning bought beyond "spread out and stay".

The pure functions here serve both the agent (SpreadPolicy, one UAV) and the evaluator
(tools/learn/evaluate.py, R runs x U UAVs at once); `spread_moves` uses only operations that numpy
rounds correctly elementwise (+, -, *, /, sqrt, comparisons), so one UAV's move is the same
float whether it is computed alone or in a batch, and the batch reproduces the swarm bit for bit.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import ClassVar

import numpy as np

from skycell.agent.config import AgentConfig, SpreadConfig, StateConfig
from skycell.agent.policy import MOVE_SLACK, Policy
from skycell.protocol.config import ConfigError
from skycell.protocol.messages import Action, Observation, Telemetry
from skycell.protocol.methods import SENDS

HOVER_INDEX = 6  # the discrete hover (docs/MODEL.md, Kinematics; agent/methods.py HOVER)
MAX_STRETCH = 2.0  # a grid's cells may be at most this much longer than the squarest grid's
ARRIVED_M = 0.01  # this close (3D) to its target a UAV sends (0, 0, 0): it hovers
SLACK = MOVE_SLACK  # limits are shrunk by it (agent/policy.py)
BAND_MARGIN_M = 1e-3  # a target altitude at h_min/h_max is held this far inside the band, so
# the last step's rounding cannot carry it out of the box (a refused move, forever)


def _aspect(rows: int, cols: int, width: float, height: float) -> float:
    """How elongated a cell is: its long side over its short side (1: square)."""
    w, h = width / cols, height / rows
    return max(w / h, h / w)


def spread_grid(n: int, width: float, height: float, grid: Sequence[int] = ()) -> tuple[int, int]:
    """(rows, cols) of the placement of `n` UAVs on a width x height area.

    `grid` = [rows, cols] is taken as given (refused when it has fewer places than UAVs).
    Empty: among the grids with at least n places and no empty row, the automatic choice keeps
    those whose cells are at most MAX_STRETCH times as elongated as the squarest such grid's
    (the area's aspect ratio decides what "square" allows), then takes the fewest wasted
    places (an empty cell is a hole in the coverage), then the squarer cells, then more rows.
    8 UAVs on 1000 x 1000 m: 3 x 3 has the squarest cells but wastes a place; 4 x 2 and 2 x 4
    waste none with cells twice as long as wide, and 4 x 2 has more rows. On 2000 x 1000 m
    it is 2 x 4, square cells and no place wasted."""
    if n < 1:
        raise ConfigError("uavs.count", n, "a spread placement needs at least one UAV")
    if grid:
        rows, cols = (int(v) for v in grid)
        if rows * cols < n:
            raise ConfigError(
                "agent.spread.grid",
                [rows, cols],
                f"a spread placement that cannot be built (more UAVs than places): "
                f"{rows} x {cols} = {rows * cols} places for {n} UAVs; allowed: rows x cols "
                f">= {n}, or [] (automatic)",
            )
        return rows, cols
    cands = [
        (r, c)
        for r in range(1, n + 1)
        for c in range(1, n + 1)
        if r * c >= n and (r - 1) * c < n  # enough places, no row left empty
    ]
    best = min(_aspect(r, c, width, height) for r, c in cands)
    fit = [(r, c) for r, c in cands if _aspect(r, c, width, height) <= MAX_STRETCH * best + 1e-9]
    return min(fit, key=lambda rc: (rc[0] * rc[1] - n, _aspect(*rc, width, height), -rc[0]))


def spread_placement(
    n: int, width: float, height: float, altitude: float, grid: Sequence[int] = ()
) -> np.ndarray:
    """(n, 3) targets: UAV j takes cell j of the grid in row-major order (row 0 at y = 0),
    at the cell's centre, at `altitude`."""
    rows, cols = spread_grid(n, width, height, grid)
    j = np.arange(n)
    row, col = j // cols, j % cols
    x = (col + 0.5) * (width / cols)
    y = (row + 0.5) * (height / rows)
    return np.stack([x, y, np.full(n, float(altitude))], axis=-1)


def spread_targets(n: int, cfg: AgentConfig) -> np.ndarray:
    """The (n, 3) targets the agents of a fleet of n fly to, from their configuration (the
    area and altitude band are the state's; the altitude is spread.flight_altitude)."""
    st, sp = cfg.state, cfg.spread
    out = spread_placement(n, st.width, st.height, sp.flight_altitude, sp.grid)
    out[:, 2] = np.clip(out[:, 2], st.h_min + BAND_MARGIN_M, st.h_max - BAND_MARGIN_M)
    return out


def check_spread(sp: SpreadConfig, n: int, st: StateConfig, d_col: float) -> None:
    """The checks that need the world (tools/scenario.py derive calls it): the altitude in the
    world's band, a grid with a place for every UAV, cells at least d_col apart (0: a run that
    does not fly the placement, where the spacing does not matter)."""
    if not st.h_min <= sp.flight_altitude <= st.h_max:
        unset = sp.altitude is None
        raise ConfigError(
            "world.uavs.initial_altitude" if unset else "agent.spread.altitude",
            sp.flight_altitude,
            f"the spread altitude must be within the world's altitude band "
            f"[{st.h_min:g}, {st.h_max:g}] m (world.area.h_min, world.area.h_max)",
        )
    rows, cols = spread_grid(n, st.width, st.height, sp.grid)
    gap = min(st.width / cols, st.height / rows)
    if gap < d_col:
        raise ConfigError(
            "agent.spread.grid",
            list(sp.grid) or [rows, cols],
            f"a spread placement that cannot be flown: its cells are {gap:g} m apart, closer "
            f"than d_col = {d_col:g} m (world.uavs.d_col); allowed: fewer rows or columns",
        )


def spread_moves(
    pos: np.ndarray,
    target: np.ndarray,
    refused: np.ndarray,
    alive: np.ndarray,
    xy_step: float,
    z_step: float,
) -> np.ndarray:
    """The moves (..., 3) towards `target` from `pos` (the float32 positions the agents are
    told), already rounded to float32 as Action.move carries them.

    A direct move goes straight at the target: horizontally at most xy_step, vertically at most
    z_step, and no longer in 3D than the world's largest step (hub/kinematics.py refuses a
    longer one); the step that can reach the target lands on it exactly, and from ARRIVED_M
    on the UAV sends (0, 0, 0). A refused move (the UAV's observation says `executed` false,
    `refused` counts such steps in a row) means another UAV, or the border, is in the way: the
    next step is a level sidestep, to the left of the direct heading, then to the right, then
    back, then direct again, so two UAVs meeting head-on pass each other and one that finds a
    hovering UAV on its line goes round it. A dead UAV does not move."""
    pos = np.asarray(pos, dtype=np.float64)
    d = np.asarray(target, dtype=np.float64) - pos
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    k = np.asarray(refused) % 4
    detour = k != 0
    xs, zs = xy_step * (1.0 - SLACK), z_step * (1.0 - SLACK)
    ms = max(xy_step, z_step) * (1.0 - SLACK)
    mz = np.where(detour, 0.0, np.clip(dz, -zs, zs))
    budget = np.minimum(xs, np.sqrt(np.maximum(ms * ms - mz * mz, 0.0)))
    h2 = dx * dx + dy * dy
    length = np.sqrt(h2)
    # the direction, turned by 90 degrees left (k = 1), right (2) or back (3) on a detour
    ux = np.where(k == 1, -dy, np.where(k == 2, dy, np.where(k == 3, -dx, dx)))
    uy = np.where(k == 1, dx, np.where(k == 2, -dx, np.where(k == 3, -dy, dy)))
    h = np.where(detour, budget, np.minimum(length, budget))
    scale = np.divide(h, length, out=np.zeros_like(length), where=length > 0.0)
    move = np.stack([ux * scale, uy * scale, mz], axis=-1)
    there = h2 + dz * dz <= ARRIVED_M * ARRIVED_M
    move[there | ~np.asarray(alive, dtype=bool)] = 0.0
    return move.astype(np.float32).astype(np.float64)


class SpreadPolicy(Policy):
    """docs/MODEL.md, Reference policies: fly to cell `agent_id` of the spread placement and
    hover there; no messages, no learning."""

    method: ClassVar[str] = "spread"
    sends = SENDS["spread"]

    def __init__(self, agent_id: int, n_agents: int, seed: int, cfg: AgentConfig | None = None):
        super().__init__(agent_id, n_agents, seed)
        cfg = cfg if cfg is not None else AgentConfig()
        self.target = spread_targets(n_agents, cfg)[agent_id]
        self.xy_step = cfg.maddpg.max_distance  # world.uavs.xy_step, derived
        self.z_step = cfg.state.z_step
        self.state_size = 0
        self.refused = 0  # steps in a row whose move the world refused (obs.executed false)

    def act(self, obs: Observation, inbox: Mapping[int, Telemetry]) -> Action:
        self.refused = 0 if obs.executed else self.refused + 1
        if not obs.alive:
            return Action(agent=obs.agent, episode=obs.episode, step=obs.step, index=HOVER_INDEX)
        move = spread_moves(
            np.asarray(obs.pos, dtype=np.float64),
            self.target,
            np.asarray(self.refused),
            np.asarray(True),
            self.xy_step,
            self.z_step,
        )
        return Action(
            agent=obs.agent, episode=obs.episode, step=obs.step, move=tuple(map(float, move))
        )
