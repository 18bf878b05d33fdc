"""ANR neighbour lists (SPEC 2): alive UAVs within the communication range, nearest first.

Ties in distance go to the lower id (stable sort), so lists are deterministic. A dead UAV has
no neighbours and is nobody's neighbour: it has landed and stopped transmitting.
"""

from __future__ import annotations

import numpy as np


def neighbour_lists(
    pos: np.ndarray, alive: np.ndarray, range_m: float, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """(R, U, K) neighbour ids (-1 padded) and their distances (inf padded)."""
    R, U, _ = pos.shape
    if k == 0 or U == 1:
        return np.full((R, U, k), -1, dtype=np.int64), np.full((R, U, k), np.inf)
    d = pos[:, :, None, :] - pos[:, None, :, :]
    d2 = np.einsum("rjkc,rjkc->rjk", d, d)
    ok = alive[:, :, None] & alive[:, None, :] & ~np.eye(U, dtype=bool)[None]
    ok &= d2 <= range_m * range_m
    key = np.where(ok, d2, np.inf)
    order = np.argsort(key, axis=2, kind="stable")[:, :, :k]
    dist = np.sqrt(np.take_along_axis(key, order, axis=2))
    ids = np.where(np.isfinite(dist), order, -1)
    if ids.shape[2] < k:
        pad = k - ids.shape[2]
        ids = np.concatenate([ids, np.full((R, U, pad), -1, dtype=ids.dtype)], axis=2)
        dist = np.concatenate([dist, np.full((R, U, pad), np.inf)], axis=2)
    return ids.astype(np.int64), dist


def neighbourhood_score(score: np.ndarray, neighbours: np.ndarray) -> np.ndarray:
    """(R, U): own score plus the neighbours' scores (C_o of SPEC 3)."""
    valid = neighbours >= 0
    s = np.take_along_axis(
        score[:, None, :].repeat(neighbours.shape[1], 1), np.where(valid, neighbours, 0), axis=2
    )
    return score + np.where(valid, s, 0).sum(axis=2)
