"""UAV moves (SPEC 1.4): which desired displacements are executed, resolved deterministically.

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
runs where some target is contested go through the id-order loop.
"""

from __future__ import annotations

import numpy as np

from skycell.hub.config import WorldConfig

try:  # the kernel behind np.einsum, without its Python wrapper (same arithmetic)
    from numpy._core.multiarray import c_einsum
except ImportError:  # pragma: no cover - other numpy layouts
    c_einsum = np.einsum

FULL_TABLE_MAX = 1 << 12  # R U^2 up to which resolve_moves_d2 computes the full table

_BOXES: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}


def _box(cfg: WorldConfig) -> tuple[np.ndarray, np.ndarray]:
    a = cfg.area
    key = (a.width, a.height, a.h_min, a.h_max)
    b = _BOXES.get(key)
    if b is None:
        b = _BOXES[key] = (np.array([0.0, 0.0, a.h_min]), np.array([a.width, a.height, a.h_max]))
    return b


def box_ok(target: np.ndarray, cfg: WorldConfig) -> np.ndarray:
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


def resolve_moves(
    pos: np.ndarray, moves: np.ndarray, alive: np.ndarray, cfg: WorldConfig
) -> tuple[np.ndarray, np.ndarray]:
    """New positions (R, U, 3) and executed (R, U) for desired displacements `moves`."""
    new, executed, _ = resolve_moves_d2(pos, moves, alive, cfg)
    return new, executed


def resolve_moves_d2(
    pos: np.ndarray,
    moves: np.ndarray,
    alive: np.ndarray,
    cfg: WorldConfig,
    all_alive: bool | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """resolve_moves, plus the (R, 2U, 2U) squared distances between all of [current |
    target] positions that the contest check computes (None when it computes none, or
    only the target rows, for R U^2 > FULL_TABLE_MAX): every
    new position is its UAV's current or target one, so the new positions' pairwise squared
    distances are entries of it (see new_pair_d2), the very floats a fresh einsum gives."""
    moves = np.asarray(moves, dtype=np.float64)
    if moves.shape != pos.shape:
        raise ValueError(f"moves must have shape {pos.shape}, got {moves.shape}")
    target = pos + moves
    norm2 = c_einsum("ruk,ruk->ru", moves, moves)
    ms = max_step(cfg)
    if all_alive is None:
        all_alive = bool(alive.all())
    # norm2 <= ms^2 also rules out NaN and inf
    ok = box_ok(target, cfg)
    ok &= norm2 <= ms * ms
    if not all_alive:
        ok &= alive
    d2col = cfg.uavs.d_col * cfg.uavs.d_col
    R, U, _ = pos.shape
    if U == 1 or d2col == 0.0:
        return np.where(ok[..., None], target, pos), ok, None
    # Contested: j's target within d_col of another alive k's current or target position.
    both = np.concatenate((pos, target), axis=1)  # (R, 2U, 3)
    if R * U * U <= FULL_TABLE_MAX:
        # small: the whole [current | target] table, which also gives the neighbour lists
        dd = both[:, :, None, :] - both[:, None, :, :]
        d2 = c_einsum("rjkc,rjkc->rjk", dd, dd)  # (R, 2U, 2U)
        near = d2[:, U:] < d2col  # target j against current (k < U) and target (k >= U)
    else:  # large: only the target rows (a quarter less work than the table)
        dd = target[:, :, None, :] - both[:, None, :, :]
        near = c_einsum("rjkc,rjkc->rjk", dd, dd) < d2col
        d2 = None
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
        p_new, ex = _sequential(pos[runs], target[runs], ok[runs], alive[runs], d2col)
        new[runs] = p_new
        executed[runs] = ex
    return new, executed, d2


def new_pair_d2(d2: np.ndarray, executed: np.ndarray) -> np.ndarray:
    """(R, U, U) squared distances between the new positions, from resolve_moves_d2's
    (R, 2U, 2U) table: UAV j stands at its target (row U + j) when executed, else at its
    current position (row j)."""
    R, U = executed.shape
    sel = np.arange(U) + U * executed
    if R == 1:
        s = sel[0]
        return d2[0][s[:, None], s[None, :]][None]
    return d2[np.arange(R)[:, None, None], sel[:, :, None], sel[:, None, :]]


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
