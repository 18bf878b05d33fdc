"""ANR neighbour lists (docs/MODEL.md, Neighbours and telemetry): alive UAVs within the
communication range, nearest first.

Ties in distance go to the lower id (stable sort), so lists are deterministic. A dead UAV has
no neighbours and is nobody's neighbour: it has landed and stopped transmitting.
"""

from __future__ import annotations

import threading

import numpy as np

from skycell.hub.kinematics import c_einsum

_NOT_SELF: dict[int, np.ndarray] = {}
_LOCAL = threading.local()


def _not_self(U: int) -> np.ndarray:
    m = _NOT_SELF.get(U)
    if m is None:
        m = _NOT_SELF[U] = ~np.eye(U, dtype=bool)[None]
    return m


def neighbour_lists(
    pos: np.ndarray,
    alive: np.ndarray,
    range_m: float,
    k: int,
    d2: np.ndarray | None = None,
    all_alive: bool | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(R, U, K) neighbour ids (-1 padded) and their distances (inf padded). `d2`, the
    (R, U, U) squared distances einsum("rjkc,rjkc->rjk") of the pairwise differences, and
    `all_alive` may be given when the caller has them."""
    R, U, _ = pos.shape
    if k == 0 or U == 1:
        return np.full((R, U, k), -1, dtype=np.int64), np.full((R, U, k), np.inf)
    if d2 is None:
        d = pos[:, :, None, :] - pos[:, None, :, :]
        d2 = c_einsum("rjkc,rjkc->rjk", d, d)
    ok = d2 <= range_m * range_m
    ok &= _not_self(U)
    if all_alive is None:
        all_alive = bool(alive.all())
    if not all_alive:
        ok &= alive[:, :, None]
        ok &= alive[:, None, :]
    key = np.where(ok, d2, np.inf)
    order = key.argsort(axis=2, kind="stable")[:, :, :k]
    # the k smallest keys, which are the keys in `order` (sorted values are unique)
    key.sort(axis=2)
    dist = np.sqrt(key[:, :, :k])
    ids = np.where(np.isfinite(dist), order, -1)
    if ids.shape[2] < k:
        pad = k - ids.shape[2]
        ids = np.concatenate([ids, np.full((R, U, pad), -1, dtype=ids.dtype)], axis=2)
        dist = np.concatenate([dist, np.full((R, U, pad), np.inf)], axis=2)
    return (ids if ids.dtype == np.int64 else ids.astype(np.int64)), dist


def neighbourhood_score(score: np.ndarray, neighbours: np.ndarray) -> np.ndarray:
    """(R, U): own score plus the neighbours' scores (C_o of docs/MODEL.md, State and reward)."""
    R, U = score.shape
    # each run's scores and a 0 for "no neighbour": id -1 of run r lands on the 0 that ends
    # run r - 1 (run 0's on the last), so padding adds nothing without a mask
    cache = getattr(_LOCAL, "padded", None)
    if cache is None:
        cache = _LOCAL.padded = {}
    padded = cache.get((R, U, score.dtype))
    if padded is None:  # per-thread scratch: its last column stays 0
        if len(cache) > 8:
            cache.clear()
        padded = cache[(R, U, score.dtype)] = np.zeros((R, U + 1), dtype=score.dtype)
    padded[:, :U] = score
    idx = neighbours if R == 1 else neighbours + (np.arange(R) * (U + 1))[:, None, None]
    return np.add(score, np.add.reduce(padded.take(idx), 2))
