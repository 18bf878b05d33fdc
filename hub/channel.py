"""LoS channel, SINR and association (SPEC 1.1), vectorised over runs, UAVs and users.

Why it is shaped this way: with equal transmit powers and LoS the strongest UAV is the nearest
(3D) one, so a user needs only two reductions over UAVs, the sum and the maximum of the path
gains g_ij = d_ij^-alpha; then SINR = g_max / (sum g - g_max + N0 / (beta P)) and only the
serving link needs a log2. The common factor beta*P is divided out once.

Squared distances come from one matrix product per run, in float64:
d_ij^2 = |p_j|^2 - 2 p_j.u_i + |u_i|^2 with p_j = (x, y, h) and u_i = (x, y, 0), i.e. rows
(-2x_j, -2y_j, 1, |p_j|^2) times columns (x_i, y_i, |u_i|^2, 1). The cancellation costs
about 1e-12 relative (d^2 >= h_min^2); the gains d^-alpha are then float32. The heavy
(runs x UAVs x users) part is computed in tiles of a few runs by a block of users, small enough
to stay in the CPU cache, optionally on two threads. Every per-user number depends only on
that run's UAVs and that user (one matrix product of the same shape per run, reductions over
UAVs in a fixed order), so tiling and threading never change a result: a batch equals its
single runs bit for bit.

Dead UAVs get |p|^2 = DEAD_D2 (finite, so no inf * 0 inside the product) and their gains are
then set to exactly 0 (no service, no interference).

Per-UAV rates are B * sum of log2(1 + SINR) over the users each UAV serves (float64 sums of
float32 logs); the per-user rate is not kept.

Coverage-disk model: a user is covered by an alive UAV whose horizontal distance is at most
h * sqrt(disk_factor^2 - 1); among covering UAVs the nearest (3D) serves it, with rate
B log2(1 + SINR) of that link, interference included. The interference-free figures always use
the nearest UAV and SINR = g_max / noise.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from skycell.hub.config import ChannelConfig
from skycell.hub.kinematics import c_einsum

CHANNEL_DTYPE = np.float32
TILE_ELEMENTS = 1 << 16  # runs x UAVs x users per tile, ~0.5 MB per float32 temporary
THREADS = max(1, min(2, os.cpu_count() or 1))
FAST_PATH = True  # one-tile shortcut for the "sinr" model (tests compare it with the tiles)
_POOL: ThreadPoolExecutor | None = None


def pool() -> ThreadPoolExecutor:
    """The hub's worker threads (numpy releases the GIL inside big ufunc loops)."""
    global _POOL
    if _POOL is None:
        _POOL = ThreadPoolExecutor(max_workers=THREADS, thread_name_prefix="skycell-channel")
    return _POOL


def db_to_linear(db: float) -> float:
    return 10.0 ** (db / 10.0)


def dbm_to_watt(dbm: float) -> float:
    return 10.0 ** ((dbm - 30.0) / 10.0)


@dataclass(frozen=True)
class ChannelConstants:
    """The channel's dB figures converted once to linear units."""

    noise_over_signal: float  # N0 / (beta * P), in units of the path gain d^-alpha
    threshold: float  # linear SINR threshold
    alpha: float
    bandwidth: float
    model: str
    disk_k2: float  # (disk_factor^2 - 1)

    def __post_init__(self) -> None:
        # the float32 forms the channel compares in (built once, not per step)
        f = CHANNEL_DTYPE
        object.__setattr__(self, "noise32", f(self.noise_over_signal))
        object.__setattr__(self, "threshold32", f(self.threshold))
        object.__setattr__(self, "free_threshold32", f(self.threshold * self.noise_over_signal))

    @staticmethod
    def from_config(cfg: ChannelConfig) -> ChannelConstants:
        p = dbm_to_watt(cfg.tx_power_dbm)
        n0 = dbm_to_watt(cfg.noise_dbm)
        return ChannelConstants(
            noise_over_signal=n0 / (cfg.beta * p),
            threshold=db_to_linear(cfg.sinr_threshold_db),
            alpha=cfg.path_loss_exponent,
            bandwidth=cfg.bandwidth_hz,
            model=cfg.model,
            disk_k2=cfg.disk_factor * cfg.disk_factor - 1.0,
        )


@dataclass(slots=True)
class ChannelResult:
    """Per user (R, N): who serves it (-1: nobody), that link's SINR (float32), the nearest
    UAV and its interference-free connectivity. Per UAV (R, U): the connectivity score, the
    interference-free score and the served rate (bit/s)."""

    serving: np.ndarray
    sinr: np.ndarray
    nearest: np.ndarray
    free_connected: np.ndarray
    score: np.ndarray
    score_free: np.ndarray
    uav_rate: np.ndarray
    connected: np.ndarray | None = None  # (R, N) serving >= 0, where computed anyway
    n_connected: np.ndarray | None = None  # (R,) connected users, likewise
    flags: np.ndarray | None = None  # (2, R, N): connected and free_connected stacked, likewise
    n_free: np.ndarray | None = None  # (R,) interference-free connected users, likewise


_LOCAL = threading.local()
_ONE32 = CHANNEL_DTYPE(1.0)
DEAD_D2 = 1e30  # |p|^2 of a dead UAV (finite: no inf * 0 in the product); its gain is zeroed


def _buffers(r: int, U: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The (r, U, 4) UAV rows and (r, 4, n) user columns of the distance product (constant
    entries set), and (r, U, n) float64 and float32 scratch for d^2 and the gains; reused per
    thread and shape (fresh big arrays cost page faults on every call)."""
    cache = getattr(_LOCAL, "bufs", None)
    if cache is None:
        cache = _LOCAL.bufs = {}
    b = cache.get((r, U, n))
    if b is None:
        if len(cache) > 8:
            cache.clear()
        rows = np.empty((r, U, 4))
        rows[..., 2] = 1.0
        cols = np.empty((r, 4, n))
        cols[:, 3] = 1.0
        b = cache[(r, U, n)] = (rows, cols, np.empty((r, U, n)), np.empty((r, U, n), CHANNEL_DTYPE))
    return b


def user_columns(user_xy: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """The (R, 4, N) user side of the distance product, rows x, y, |u|^2, 1 (module
    docstring). A caller that moves only some users keeps one and refreshes those columns
    with set_user_columns."""
    R, N, _ = user_xy.shape
    if out is None:
        out = np.empty((R, 4, N))
        out[:, 3] = 1.0
    out[:, :2] = user_xy.transpose(0, 2, 1)
    c_einsum("rkn,rkn->rn", out[:, :2], out[:, :2], out=out[:, 2])
    return out


def set_user_columns(cols: np.ndarray, xy_planar: np.ndarray) -> None:
    """Write (r, 2, n) planar positions into columns cols (r, 4, n) (a slice of the array
    user_columns made), |u|^2 included, computed as user_columns computes it."""
    cols[:, :2] = xy_planar
    c_einsum("rkn,rkn->rn", xy_planar, xy_planar, out=cols[:, 2])


def squared_distances(
    user_xy: np.ndarray,
    pos: np.ndarray,
    alive: np.ndarray,
    all_alive: bool,
    user_cols: np.ndarray | None = None,
) -> np.ndarray:
    """(r, U, n) float64 squared 3D distances (DEAD_D2 for dead UAVs), as one matrix product
    per run (module docstring), into a per-thread scratch array; `user_cols`, the users'
    columns (user_columns) when the caller keeps them."""
    r, n, _ = user_xy.shape
    rows, cols, d2, _ = _buffers(r, pos.shape[1], n)
    np.multiply(pos[..., :2], -2.0, out=rows[..., :2])
    c_einsum("ruk,ruk->ru", pos, pos, out=rows[..., 3])
    if not all_alive:  # a finite stand-in for inf: no inf * 0 inside the product
        np.copyto(rows[..., 3], DEAD_D2, where=~alive)
    if user_cols is None:
        user_cols = user_columns(user_xy, cols)
    return np.matmul(rows, user_cols, out=d2)


def _gains(
    d2: np.ndarray,
    alpha: float,
    alive: np.ndarray,
    all_alive: bool,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """float32 d^-alpha from float64 d^2 (into `out` or a per-thread scratch array);
    exactly 0 for dead UAVs."""
    if alpha == 2.0:
        if out is None:
            out = _buffers(*d2.shape)[3]
        g = np.reciprocal(d2, out=out, dtype=CHANNEL_DTYPE)
    else:
        g = np.power(d2, -alpha / 2.0).astype(CHANNEL_DTYPE)
    if not all_alive:
        g *= alive[:, :, None]
    return g


def compute_channel(
    user_xy: np.ndarray,
    pos: np.ndarray,
    alive: np.ndarray,
    k: ChannelConstants,
    all_alive: bool | None = None,
    user_cols: np.ndarray | None = None,
) -> ChannelResult:
    """The channel of every run; user_xy (R, N, 2), pos (R, U, 3), alive (R, U); `all_alive`,
    when the caller knows it, spares a pass over `alive`; `user_cols`, user_columns(user_xy)
    when the caller keeps them up to date, spares building them."""
    R, N, _ = user_xy.shape
    U = pos.shape[1]
    dt = CHANNEL_DTYPE
    user_xy = np.asarray(user_xy, dtype=np.float64)
    pos = np.ascontiguousarray(pos, dtype=np.float64)
    if all_alive is None:
        all_alive = bool(alive.all())
    per_run = U * N
    if FAST_PATH and k.model == "sinr" and per_run < TILE_ELEMENTS and R * per_run <= TILE_ELEMENTS:
        return _channel_one_tile(user_xy, pos, alive, k, all_alive, user_cols)
    disk = k.model == "disk"
    free_model = k.model == "interference-free"
    if disk:
        h2 = (pos[..., 2] * pos[..., 2])[:, :, None]
        rad2 = np.where(alive, pos[..., 2] * pos[..., 2] * k.disk_k2, -1.0)[:, :, None]
    itype = np.uint8 if U < 255 else np.uint16
    weight = (U - np.arange(U)).astype(itype)[None, :, None]  # lower id wins ties
    noise = dt(k.noise_over_signal)
    thr = dt(k.threshold)
    free_thr = dt(k.threshold * k.noise_over_signal)  # g / noise > thr

    serving = np.empty((R, N), np.int64)
    nearest = np.empty((R, N), np.int64)
    sinr_out = np.empty((R, N), dt)
    free_out = np.empty((R, N), bool)
    score = np.zeros((R, U), np.int64)
    score_free = np.zeros((R, U), np.int64)
    uav_rate = np.zeros((R, U))
    unserved = np.zeros(R, np.int64)

    lut = U - np.arange(U + 1, dtype=np.int64)  # weight w -> id U - w

    def first_max(g: np.ndarray, gm: np.ndarray) -> np.ndarray:
        # argmax over the UAV axis without np.argmax (slow on a middle axis): the largest
        # weight U - j among the maxima is the lowest id j.
        eq = np.equal(g, gm[:, None, :]).view(np.uint8)
        return lut.take(np.multiply(eq, weight, dtype=itype).max(axis=1))

    def tile(r0: int, r1: int, n0: int, n1: int) -> None:
        uc = None if user_cols is None else user_cols[r0:r1, :, n0:n1]
        d2 = squared_distances(user_xy[r0:r1, n0:n1], pos[r0:r1], alive[r0:r1], all_alive, uc)
        g = _gains(d2, k.alpha, alive[r0:r1], all_alive)
        gsum = g.sum(axis=1)
        gmax = g.max(axis=1)
        near = first_max(g, gmax)
        nearest[r0:r1, n0:n1] = near
        free = gmax > free_thr
        free_out[r0:r1, n0:n1] = free
        if disk:
            hd = np.subtract(d2, h2[r0:r1], out=d2)
            cov = np.less_equal(hd, rad2[r0:r1])
            cand = np.where(cov, g, dt(-1.0))
            gserv = cand.max(axis=1)
            conn = gserv > 0
            who = first_max(cand, gserv)
            sinr = gserv / (np.maximum(gsum - gserv, dt(0.0)) + noise)
            sinr *= conn
        else:
            who = near
            if free_model:
                sinr = gmax / noise
            else:
                # max(gsum - gmax, 0) is never below 0 (see _channel_one_tile): no clamp
                gsum -= gmax
                gsum += noise
                sinr = np.divide(gmax, gsum, out=gsum)
            conn = sinr > thr
        sinr_out[r0:r1, n0:n1] = sinr
        serving[r0:r1, n0:n1] = np.where(conn, who, -1)
        nr = r1 - r0
        base = (np.arange(nr) * (U + 1))[:, None]
        # bin U of each run collects the users nobody serves (index -1 -> U)
        idx = (np.where(conn, who, U) + base).ravel()
        fidx = (np.where(free, near, U) + base).ravel()
        m = nr * (U + 1)
        counts = np.bincount(idx, minlength=m).reshape(nr, U + 1)
        sc = counts[:, :U]
        lg = np.log2(sinr + dt(1.0)).ravel()  # unserved users' weights land in bin U
        ur = np.bincount(idx, weights=lg, minlength=m).reshape(nr, U + 1)[:, :U]
        sf = np.bincount(fidx, minlength=m).reshape(nr, U + 1)[:, :U]
        return r0, r1, sc, ur, sf, counts[:, U]

    if per_run >= TILE_ELEMENTS:
        nb = max(1, TILE_ELEMENTS // U)
        tiles = [(r, r + 1, n, min(n + nb, N)) for r in range(R) for n in range(0, N, nb)]
    else:
        rb = max(1, TILE_ELEMENTS // per_run)
        tiles = [(r, min(r + rb, R), 0, N) for r in range(0, R, rb)]
    if len(tiles) > 1 and THREADS > 1:
        parts = list(pool().map(lambda t: tile(*t), tiles))
    else:
        parts = [tile(*t) for t in tiles]
    # Per-UAV sums are added in tile order, whatever thread computed them: the user tiling
    # depends on U and N only, so a run's sums never depend on R.
    for r0, r1, sc, ur, sf, nobody in parts:
        score[r0:r1] += sc
        uav_rate[r0:r1] += ur
        score_free[r0:r1] += sf
        unserved[r0:r1] += nobody
    uav_rate *= k.bandwidth
    res = ChannelResult(serving, sinr_out, nearest, free_out, score, score_free, uav_rate)
    res.n_connected = N - unserved
    return res


def _channel_one_tile(
    user_xy: np.ndarray,
    pos: np.ndarray,
    alive: np.ndarray,
    k: ChannelConstants,
    all_alive: bool,
    user_cols: np.ndarray | None = None,
) -> ChannelResult:
    """compute_channel's "sinr" model when all runs and users fit in one tile (one run or a
    few small ones): the same operations on the same values, in fewer numpy calls (a single
    small run is dominated by per-call overhead).

    Equal bit for bit to the tiled path (tests/test_world_determinism.py): every array is
    the tile the general path would compute; max(gsum - gmax, 0) is dropped because a float
    sum of non-negative terms is never below any of its terms (monotone rounding), so the
    clamp never acts (NaN passes either way)."""
    R, N, _ = user_xy.shape
    U = pos.shape[1]
    d2 = squared_distances(user_xy, pos, alive, all_alive, user_cols)
    g = _gains(d2, k.alpha, alive, all_alive, _buffers(R, U, N)[3])
    gsum = np.add.reduce(g, 1)
    gmax = np.maximum.reduce(g, 1)
    # first maximum over UAVs (lowest id wins ties), as compute_channel's first_max; the
    # table gives id + 1 (0 for nobody is the bin of the unserved)
    itype, weight, lut1 = _first_max_tables(U)
    eq = np.equal(g, gmax[:, None, :]).view(np.uint8)
    near1 = lut1.take(np.maximum.reduce(np.multiply(eq, weight, dtype=itype), 1))
    # connected (row 0) and interference-free connected (row 1), stacked so that the
    # bins below and the metrics' per-user counts take both in one call
    flags = np.empty((2, R, N), dtype=bool)
    free = np.greater(gmax, k.free_threshold32, out=flags[1])
    gsum -= gmax
    gsum += k.noise32
    sinr = np.divide(gmax, gsum, out=gsum)
    conn = np.greater(sinr, k.threshold32, out=flags[0])
    # bins per run: 0 collects the users nobody serves, 1 + j those of UAV j
    both = np.multiply(near1, flags)
    idx, fidx = both[0], both[1]
    serving = idx - 1
    m = R * (U + 1)
    if R > 1:
        base = (np.arange(R) * (U + 1))[:, None]
        idx += base
        fidx += base
    idx = idx.ravel()
    counts = np.bincount(idx, minlength=m).reshape(R, U + 1)
    lg = np.log2(sinr + _ONE32).ravel()
    ur = np.bincount(idx, weights=lg, minlength=m).reshape(R, U + 1)[:, 1:]
    ur *= k.bandwidth
    fcounts = np.bincount(fidx.ravel(), minlength=m).reshape(R, U + 1)
    sf = fcounts[:, 1:]
    sc = counts[:, 1:]
    if R > 1:
        sc, ur, sf = sc.copy(), ur.copy(), sf.copy()
    return ChannelResult(
        serving,
        sinr,
        near1 - 1,
        free,
        sc,
        sf,
        ur,
        conn,
        N - counts[:, 0],
        flags,
        N - fcounts[:, 0],
    )


_TABLES: dict[int, tuple[type, np.ndarray, np.ndarray]] = {}


def _first_max_tables(U: int) -> tuple[type, np.ndarray, np.ndarray]:
    """(integer type, weights U - j, table weight w -> id + 1 = U - w + 1) for first_max."""
    t = _TABLES.get(U)
    if t is None:
        itype = np.uint8 if U < 255 else np.uint16
        weight = (U - np.arange(U)).astype(itype)[None, :, None]
        t = _TABLES[U] = (itype, weight, U + 1 - np.arange(U + 1, dtype=np.int64))
    return t


def per_uav_sums(serving: np.ndarray, U: int, weights: np.ndarray | None = None) -> np.ndarray:
    """(R, U) count (or weighted sum) of users per serving UAV; -1 entries ignored."""
    R = serving.shape[0]
    ok = serving >= 0
    idx = (serving + (np.arange(R) * U)[:, None])[ok]
    if weights is None:
        return np.bincount(idx, minlength=R * U).reshape(R, U)
    return np.bincount(idx, weights=weights[ok], minlength=R * U).reshape(R, U)


def gain_to_sinr_db(sinr: np.ndarray) -> np.ndarray:
    """SINR in dB for display; 0 linear maps to -inf."""
    with np.errstate(divide="ignore"):
        return 10.0 * np.log10(sinr)


__all__ = [
    "ChannelConstants",
    "ChannelResult",
    "compute_channel",
    "db_to_linear",
    "dbm_to_watt",
    "per_uav_sums",
    "set_user_columns",
    "user_columns",
    "gain_to_sinr_db",
]
