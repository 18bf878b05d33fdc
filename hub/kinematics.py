"""UAV moves (docs/MODEL.md, Kinematics): which desired displacements are executed, resolved
deterministically.

Rule: a move is rejected (the UAV hovers, executed=False) when its target leaves the box
[0, width] x [0, height] x [h_min, h_max], when its norm exceeds the largest step
(max(xy_step, z_step) + 1e-9), or when the target is closer than d_col (3D) to another alive
UAV. UAVs are resolved in id order, each against the *final* positions of the UAVs already
resolved and the *current* positions of the rest. Because a hovering UAV stays where it was and
every accepted target clears everyone's position at the time it is checked, every alive pair is
still >= d_col apart after the step (by induction from a valid start). Dead UAVs never move and
take no part in collision checks (they have landed).

Speed: the sequential rule is evaluated in one vectorised pass whenever no target comes within
d_col of any other UAV's current *or* target position (then the order cannot matter); only the
runs where some target is contested go through the id-order loop, and only over the contested
ids (_sequential_contested; tests check it against the plain loop, _sequential).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from skycell.hub.config import WorldConfig

try:  # the kernel behind np.einsum, without its Python wrapper (same arithmetic)
    from numpy._core.multiarray import c_einsum
except ImportError:  # pragma: no cover - other numpy layouts
    c_einsum = np.einsum

_BOXES: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}


def _box(cfg: WorldConfig) -> tuple[np.ndarray, np.ndarray]:
    a = cfg.area
    key = (a.width, a.height, a.h_min, a.h_max)
    b = _BOXES.get(key)
    if b is None:
        b = _BOXES[key] = (np.array([0.0, 0.0, a.h_min]), np.array([a.width, a.height, a.h_max]))
    return b


def box_ok(target: np.ndarray, cfg: WorldConfig) -> np.ndarray:  # (resolve_moves inlines it)
    """(R, U) bool: targets inside the area and the altitude band."""
    lo, hi = _box(cfg)
    inside = target >= lo
    inside &= target <= hi
    return np.logical_and.reduce(inside, axis=-1)


def max_step(cfg: WorldConfig) -> float:
    return max(cfg.uavs.xy_step, cfg.uavs.z_step) + 1e-9


_OTHERS: dict[int, np.ndarray] = {}


def _others(U: int) -> np.ndarray:
    """(1, U, 2U) bool: k != j, for the [current | target] columns of the contest check."""
    m = _OTHERS.get(U)
    if m is None:
        ne = ~np.eye(U, dtype=bool)
        m = _OTHERS[U] = np.concatenate((ne, ne), axis=1)[None]
    return m


def clear_separation(cfg: WorldConfig) -> float:
    """A separation of alive UAVs beyond which no move can be contested: every target is
    within max_step of its UAV, so two UAVs more than d_col + 2 max_step apart can neither
    aim within d_col of each other nor of each other's position (1 m of margin absorbs any
    rounding of the distance it is compared with)."""
    return cfg.uavs.d_col + 2.0 * max_step(cfg) + 1.0


@dataclass(frozen=True)
class MoveLimits:
    """The configuration's kinematic limits in the form the step compares against (a
    caller that steps often builds them once)."""

    lo: np.ndarray  # (3,) lower corner of the box
    hi: np.ndarray  # (3,) upper corner
    max_step2: float  # max_step(cfg) squared
    d2col: float  # d_col squared
    clear: float  # clear_separation(cfg)

    @staticmethod
    def from_config(cfg: WorldConfig) -> MoveLimits:
        lo, hi = _box(cfg)
        ms = max_step(cfg)
        d = cfg.uavs.d_col
        return MoveLimits(lo, hi, ms * ms, d * d, clear_separation(cfg))


def resolve_moves(
    pos: np.ndarray,
    moves: np.ndarray,
    alive: np.ndarray,
    cfg: WorldConfig,
    all_alive: bool | None = None,
    min_separation: float = 0.0,
    limits: MoveLimits | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """New positions (R, U, 3) and executed (R, U) for desired displacements `moves`.

    `min_separation`: a lower bound on the distance between any two alive UAVs of every
    run at `pos`, when the caller knows one (the world has it from the neighbour lists);
    above clear_separation(cfg) nothing can be contested and the contest check is skipped
    (the same result, fewer numpy calls). `limits`: MoveLimits.from_config(cfg), when the
    caller keeps them."""
    moves = np.asarray(moves, dtype=np.float64)
    if moves.shape != pos.shape:
        raise ValueError(f"moves must have shape {pos.shape}, got {moves.shape}")
    lim = MoveLimits.from_config(cfg) if limits is None else limits
    target = pos + moves
    norm2 = c_einsum("ruk,ruk->ru", moves, moves)
    if all_alive is None:
        all_alive = bool(alive.all())
    # inside the box, and norm2 <= ms^2 (which also rules out NaN and inf)
    inside = target >= lim.lo
    inside &= target <= lim.hi
    ok = np.logical_and.reduce(inside, 2)
    ok &= norm2 <= lim.max_step2
    if not all_alive:
        ok &= alive
    d2col = lim.d2col
    R, U, _ = pos.shape
    if U == 1 or d2col == 0.0 or min_separation > lim.clear:
        return np.where(ok[..., None], target, pos), ok
    # Contested: j's target within d_col of another alive k's current or target position.
    both = np.concatenate((pos, target), axis=1)  # (R, 2U, 3)
    dd = target[:, :, None, :] - both[:, None, :, :]
    near = c_einsum("rjkc,rjkc->rjk", dd, dd) < d2col  # (R, U, 2U)
    if all_alive:
        near &= _others(U)
    else:
        other = alive[:, None, :] & ~np.eye(U, dtype=bool)[None]
        near &= np.concatenate((other, other), axis=2)
    contested = np.logical_or.reduce(near, axis=2)
    contested &= ok
    new = np.where(ok[..., None], target, pos)
    executed = ok
    if contested.any():
        runs = np.flatnonzero(contested.any(axis=1))
        p_new, ex = _sequential_contested(
            pos[runs], new[runs], target[runs], ok[runs], alive[runs], contested[runs], d2col
        )
        new[runs] = p_new
        executed[runs] = ex
    return new, executed


def _sequential(
    pos: np.ndarray, target: np.ndarray, ok: np.ndarray, alive: np.ndarray, d2col: float
) -> tuple[np.ndarray, np.ndarray]:
    """The id-order rule itself, vectorised over runs only."""
    cur = pos.copy()
    executed = np.zeros(ok.shape, dtype=bool)
    U = pos.shape[1]
    for j in range(U):
        d = target[:, j : j + 1, :] - cur
        clash = (np.einsum("rkc,rkc->rk", d, d) < d2col) & alive
        clash[:, j] = False
        accept = ok[:, j] & ~clash.any(axis=1)
        cur[accept, j] = target[accept, j]
        executed[:, j] = accept
    return cur, executed


def _sequential_contested(
    pos: np.ndarray,
    new: np.ndarray,
    target: np.ndarray,
    ok: np.ndarray,
    alive: np.ndarray,
    contested: np.ndarray,
    d2col: float,
) -> tuple[np.ndarray, np.ndarray]:
    """_sequential's result, looping only over the ids contested in some run. An
    uncontested UAV is accepted iff ok (its target clears every current and target
    position); an uncontested accepted target also clears every other target, so UAV j's
    check sees: resolved finals for k < j (`new` holds them, the uncontested ones already
    right), current positions for k > j."""
    cur = new.copy()
    executed = ok.copy()
    U = pos.shape[1]
    ids = np.arange(U)[None, :, None]
    for j in np.flatnonzero(contested.any(axis=0)).tolist():
        seen = np.where(ids < j, cur, pos)
        d = target[:, j : j + 1, :] - seen
        clash = (np.einsum("rkc,rkc->rk", d, d) < d2col) & alive
        clash[:, j] = False
        accept = ok[:, j] & ~clash.any(axis=1)
        cur[:, j] = np.where(accept[:, None], target[:, j], pos[:, j])
        executed[:, j] = accept
    return cur, executed
