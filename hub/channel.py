"""Path loss, SINR and association (docs/MODEL.md, Channel), vectorised over runs, UAVs and users.

Models: "a2g" (Al-Hourani et al. 2014, the default), "los" (the paper's Eq. 1 as printed),
"disk" (the authors' coverage disk), each with or without interference.

Why it is shaped this way: a user is served by the UAV of the strongest received power, so a
user needs only two reductions over UAVs, the sum and the maximum of the link gains g_ij; then
SINR = g_max / (sum g - g_max + N0 / (beta P K)) and only the serving link needs a log2. The
common factor beta P K is divided out once: beta = (c / 4 pi f)^2 the free-space gain at 1 m,
K = 1 for los and disk, K = 10^(-eta_NLoS / 10) for a2g. So the gains are

- los, disk: g = d^-alpha;
- a2g: g = d^-2 exp(D p_los(theta)), D = (eta_NLoS - eta_LoS) ln(10) / 10, i.e. the mean
  excess loss eta_NLoS + p_los (eta_LoS - eta_NLoS) in dB with eta_NLoS folded into K;
  p_los = 1 / (1 + a exp(-b (theta - a))) with the elevation angle theta in *degrees*
  (Al-Hourani's fit is in degrees), computed as 90 - acos(2 h^2 / d^2 - 1) / 2. With
  sample_los a link is LoS when the world's counter-based uniform for (run, step, UAV,
  user) is below p_los: g = d^-2 exp(D) if LoS, d^-2 if not.

Under los the strongest UAV is the nearest (3D) one; under a2g it need not be (a higher
elevation can beat a shorter distance), so `nearest` below means "strongest link".

Squared distances come from one matrix product per run, in float64:
d_ij^2 = |p_j|^2 - 2 p_j.u_i + |u_i|^2 with p_j = (x, y, h) and u_i = (x, y, 0), i.e. rows
(-2x_j, -2y_j, 1, |p_j|^2) times columns (x_i, y_i, |u_i|^2, 1). The cancellation costs
about 1e-12 relative (d^2 >= h_min^2); the gains are then float32 (numpy's float32 acos and
exp are vectorised: docs/BENCHMARKS.md, "Channel choices", times them against float64). The heavy
(runs x UAVs x users) part is computed in tiles of a few runs by a block of users, on two
threads (TILE_ELEMENTS says why tiles are as large as they are). Every per-user number depends
only on that run's UAVs and that user (one matrix product of the same shape per run, reductions over
UAVs in a fixed order, elementwise float32 functions), so tiling and threading never change a
result: a batch equals its single runs bit for bit.

Dead UAVs get |p|^2 = DEAD_D2 (finite, so no inf * 0 inside the product) and their gains are
then set to exactly 0 (no service, no interference).

Per-UAV rates are B * sum of log2(1 + SINR) over the users each UAV serves (float64 sums of
float32 logs); the per-user rate is not kept.

Coverage-disk model: a user is covered by an alive UAV whose horizontal distance is at most
h * sqrt(disk_factor^2 - 1); among covering UAVs the strongest (nearest) serves it, with rate
B log2(1 + SINR) of that link, interference included; its interference-free connectivity is
the coverage itself. For the other models the interference-free figures use the strongest
UAV and SINR = g_max / noise (MADDPG's blind spot is interference, not path loss).

With a free range (channel.free_range_m > 0) a user is interference-free connected only if,
besides the above, that UAV (the strongest; under disk the serving one) is within the range
(3D, d^2 <= range^2 on the float64 d^2 of the product): under a2g the first condition alone
holds everywhere in the paper's area. Only then is d^2 read again, one gather per user, so a
run without a range does exactly the work it did before.
"""

from __future__ import annotations

import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from skycell.hub.config import ChannelConfig
from skycell.hub.kinematics import c_einsum

CHANNEL_DTYPE = np.float32
# runs x UAVs x users per tile, 1 MB per float32 temporary: on two threads a tile must be
# large, or the numpy calls' Python overhead (taken under the GIL) serialises them
# (docs/BENCHMARKS.md, "Channel choices", times 2^16, 2^18 and 2^20 on one and two threads)
TILE_ELEMENTS = 1 << 18
FAST_ELEMENTS = 1 << 16  # up to this many links in all, the one-tile shortcut
THREADS = max(1, min(2, os.cpu_count() or 1))
FAST_PATH = True  # one-tile shortcut for a2g and los with interference (tests compare it)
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

    noise_over_signal: float  # N0 / (beta P K), in units of the link gain g
    threshold: float  # linear SINR threshold
    alpha: float
    bandwidth: float
    model: str
    disk_k2: float  # (disk_factor^2 - 1)
    interference: bool = True
    sample_los: bool = False
    a2g_a: float = 0.0
    a2g_b: float = 0.0
    a2g_d: float = 0.0  # D = (eta_NLoS - eta_LoS) ln(10) / 10
    free_range2: float = 0.0  # free_range_m^2 (m^2); 0: no range

    def __post_init__(self) -> None:
        # the float32 forms the channel compares in (built once, not per step)
        f = CHANNEL_DTYPE
        object.__setattr__(self, "noise32", f(self.noise_over_signal))
        object.__setattr__(self, "threshold32", f(self.threshold))
        object.__setattr__(self, "free_threshold32", f(self.threshold * self.noise_over_signal))
        # a2g in float32 (see _a2g_excess): with 1 / p_los = 1 + 2^(m 2theta' + c) (m, c
        # carrying log2(e) so that both exponentials are exp2), 2^-c and log2(e) D 2^-c
        ln_a = math.log(self.a2g_a) if self.a2g_a > 0 else 0.0
        l2e = 1.0 / math.log(2.0)
        object.__setattr__(self, "a2g_m32", f(l2e * self.a2g_b * 90.0 / math.pi))
        c = l2e * (self.a2g_b * (self.a2g_a - 90.0) + ln_a)
        object.__setattr__(self, "a2g_inv2c32", f(2.0**-c))
        object.__setattr__(self, "a2g_d32", f(l2e * self.a2g_d * 2.0**-c))
        object.__setattr__(self, "a2g_los32", f(math.exp(self.a2g_d)))

    @property
    def a2g(self) -> bool:
        return self.model == "a2g"

    @staticmethod
    def from_config(cfg: ChannelConfig) -> ChannelConstants:
        p = dbm_to_watt(cfg.tx_power_dbm)
        n0 = dbm_to_watt(cfg.noise_dbm)
        a = b = d = 0.0
        k = 1.0
        if cfg.model == "a2g":
            a, b, eta_los, eta_nlos = cfg.a2g
            k = db_to_linear(-eta_nlos)
            d = (eta_nlos - eta_los) * math.log(10.0) / 10.0
        return ChannelConstants(
            noise_over_signal=n0 / (cfg.beta * p * k),
            threshold=db_to_linear(cfg.sinr_threshold_db),
            alpha=cfg.path_loss_exponent,
            bandwidth=cfg.bandwidth_hz,
            model=cfg.model,
            disk_k2=cfg.disk_factor * cfg.disk_factor - 1.0,
            interference=cfg.interference,
            sample_los=cfg.sample_los,
            a2g_a=a,
            a2g_b=b,
            a2g_d=d,
            free_range2=cfg.free_range_m * cfg.free_range_m,
        )


def p_los(theta_deg: np.ndarray | float, a: float, b: float) -> np.ndarray:
    """Al-Hourani's LoS probability at elevation theta (degrees), in float64 (reference)."""
    t = np.asarray(theta_deg, dtype=np.float64)
    return 1.0 / (1.0 + a * np.exp(-b * (t - a)))


@dataclass(slots=True)
class ChannelResult:
    """Per user (R, N): who serves it (-1: nobody), that link's SINR (float32), the UAV of
    the strongest link (`nearest`: the nearest one under los) and its interference-free
    connectivity. Per UAV (R, U): the connectivity score, the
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
_MINUS_ONE32 = CHANNEL_DTYPE(-1.0)
_TWO32 = CHANNEL_DTYPE(2.0)
_clip = np._core.umath.clip  # the ufunc behind np.clip, without its Python wrapper (and
# about twice as fast as np.minimum on float32 here)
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
    k: ChannelConstants,
    pos: np.ndarray,
    alive: np.ndarray,
    all_alive: bool,
    los_u: np.ndarray | None = None,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """float32 link gains g (module docstring) from float64 d^2 (into `out` or a per-thread
    scratch array); exactly 0 for dead UAVs. `pos` (r, U, 3) gives the altitudes a2g needs,
    `los_u` (r, U, n) the uniforms of sample_los."""
    if k.alpha == 2.0:
        if out is None:
            out = _buffers(*d2.shape)[3]
        g = np.reciprocal(d2, out=out, dtype=CHANNEL_DTYPE)
    else:
        g = np.power(d2, -k.alpha / 2.0).astype(CHANNEL_DTYPE)
    if k.a2g:
        _a2g_excess(g, pos, k, los_u)
    if not all_alive:
        g *= alive[:, :, None]
    return g


def _a2g_excess(g: np.ndarray, pos: np.ndarray, k: ChannelConstants, los_u) -> None:
    """Multiply the free-space gains g = d^-2 (float32, in place) by exp(D p_los(theta)), or
    by exp(D) / 1 for a drawn LoS / NLoS link.

    Nine float32 calls, no square root: with theta' = 90 degrees - theta (radians),
    cos(2 theta') = 2 sin^2(theta) - 1 = 2 h^2 g - 1, so theta' = acos(2 h^2 g - 1) / 2; and
    -b (theta - a) + ln a = m theta' + c (m = b 180 / pi, c = b (a - 90) + ln a), both
    exponentials as exp2 (about twice as fast as exp here) with log2(e) folded into the
    constants. Next to the vertical acos is ill-conditioned, so within a metre of a UAV's
    foot the angle is good to about 0.02 degrees (a gain error below 0.1 %, 0.005 dB, for
    highrise-urban, the steepest S-curve there; far less for the others), and to float32
    precision beyond."""
    h = pos[..., 2:3]
    v = np.multiply(g, np.multiply(h, h, dtype=CHANNEL_DTYPE) * _TWO32)  # 2 sin^2(theta)
    v -= _ONE32
    _clip(v, _MINUS_ONE32, _ONE32, out=v)  # h^2 / d^2 can round a hair above 1 under a UAV
    t = np.arccos(v, out=v)  # 2 theta'
    # 1 / p_los = 1 + 2^(m t + c) = 2^c (2^-c + 2^(m t)): the 2^c goes into D's numerator
    t *= k.a2g_m32
    np.exp2(t, out=t)
    t += k.a2g_inv2c32  # 2^-c / p_los
    if los_u is None:
        np.divide(k.a2g_d32, t, out=t)  # D p_los log2(e)
        np.exp2(t, out=t)
    else:  # LoS when u < p_los, i.e. u 2^-c / p_los < 2^-c
        t *= los_u
        t = np.where(t < k.a2g_inv2c32, k.a2g_los32, _ONE32)
    g *= t


def path_loss_db(
    h: np.ndarray | float,
    r: np.ndarray | float,
    cfg: ChannelConfig,
    los_u: np.ndarray | None = None,
) -> np.ndarray:
    """Path loss in dB of links at altitude h and horizontal distance r (metres, broadcast
    together), through the very gain code the channel uses (float32): for a2g the mean
    FSPL(d) + p_los eta_LoS + (1 - p_los) eta_NLoS, for los and disk FSPL with exponent
    alpha. For tests, pictures and docs; the world never needs dB."""
    k = ChannelConstants.from_config(cfg)
    h, r = np.broadcast_arrays(np.asarray(h, np.float64), np.asarray(r, np.float64))
    shape, n = h.shape, h.size
    # one "UAV" per link, one user each: the a2g term reads each link's altitude from pos
    pos = np.zeros((1, n, 3))
    pos[0, :, 2] = h.reshape(-1)
    d2 = (h * h + r * r).reshape(1, n, 1)
    lu = None if los_u is None else np.asarray(los_u, CHANNEL_DTYPE).reshape(1, n, 1)
    g = _gains(d2, k, pos, np.ones((1, n), bool), True, lu)
    scale = cfg.beta * (1.0 if not k.a2g else db_to_linear(-cfg.a2g[3]))
    with np.errstate(divide="ignore"):
        return (-10.0 * np.log10(g.astype(np.float64) * scale)).reshape(shape)


def compute_channel(
    user_xy: np.ndarray,
    pos: np.ndarray,
    alive: np.ndarray,
    k: ChannelConstants,
    all_alive: bool | None = None,
    user_cols: np.ndarray | None = None,
    los_u: np.ndarray | None = None,
) -> ChannelResult:
    """The channel of every run; user_xy (R, N, 2), pos (R, U, 3), alive (R, U); `all_alive`,
    when the caller knows it, spares a pass over `alive`; `user_cols`, user_columns(user_xy)
    when the caller keeps them up to date, spares building them; `los_u` (R, U, N) float32
    uniforms in (0, 1), one per link, which sample_los needs (the world draws them from its
    runs' counter-based RNG, so a batch still equals its single runs)."""
    R, N, _ = user_xy.shape
    U = pos.shape[1]
    dt = CHANNEL_DTYPE
    if k.sample_los:
        if los_u is None:
            raise ValueError(
                "channel.sample_los = true draws LoS per link from a run's seeded RNG: "
                "compute the channel through a World, or set channel.sample_los = false "
                "(the mean path loss)"
            )
        if los_u.shape != (R, U, N):
            raise ValueError(f"los_u must have shape {(R, U, N)}, got {los_u.shape}")
    else:
        los_u = None
    user_xy = np.asarray(user_xy, dtype=np.float64)
    pos = np.ascontiguousarray(pos, dtype=np.float64)
    if all_alive is None:
        all_alive = bool(alive.all())
    per_run = U * N
    if (
        FAST_PATH
        and k.model != "disk"
        and k.interference
        and per_run < FAST_ELEMENTS
        and R * per_run <= FAST_ELEMENTS
    ):
        return _channel_one_tile(user_xy, pos, alive, k, all_alive, user_cols, los_u)
    disk = k.model == "disk"
    free_model = not k.interference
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

    r2 = k.free_range2

    def tile(r0: int, r1: int, n0: int, n1: int) -> None:
        uc = None if user_cols is None else user_cols[r0:r1, :, n0:n1]
        d2 = squared_distances(user_xy[r0:r1, n0:n1], pos[r0:r1], alive[r0:r1], all_alive, uc)
        lu = None if los_u is None else los_u[r0:r1, :, n0:n1]
        g = _gains(d2, k, pos[r0:r1], alive[r0:r1], all_alive, lu)
        gsum = g.sum(axis=1)
        gmax = g.max(axis=1)
        near = first_max(g, gmax)
        nearest[r0:r1, n0:n1] = near
        if disk:
            # d2 becomes the horizontal distance below: the range reads the 3D one first
            in_range = np.less_equal(d2, r2) if r2 > 0 else None
            hd = np.subtract(d2, h2[r0:r1], out=d2)
            cov = np.less_equal(hd, rad2[r0:r1])
            cand = np.where(cov, g, dt(-1.0))
            gserv = cand.max(axis=1)
            conn = gserv > 0
            who = first_max(cand, gserv)
            if free_model:
                sinr = gserv / noise
            else:
                sinr = gserv / (np.maximum(gsum - gserv, dt(0.0)) + noise)
            sinr *= conn
            # the disk ignores interference: its interference-free coverage is itself
            free, free_who = conn, who
            if in_range is not None:
                free = conn & _of_uav(in_range, who)
        else:
            free, free_who = gmax > free_thr, near
            if r2 > 0:
                free &= _of_uav(d2, near) <= r2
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
        free_out[r0:r1, n0:n1] = free
        fidx = (np.where(free, free_who, U) + base).ravel()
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
    los_u: np.ndarray | None = None,
) -> ChannelResult:
    """compute_channel's a2g and los models with interference when all runs and users fit in
    one tile (one run or a few small ones): the same operations on the same values, in fewer
    numpy calls (a single small run is dominated by per-call overhead).

    Equal bit for bit to the tiled path (tests/test_world_determinism.py): every array is
    the tile the general path would compute; max(gsum - gmax, 0) is dropped because a float
    sum of non-negative terms is never below any of its terms (monotone rounding), so the
    clamp never acts (NaN passes either way)."""
    R, N, _ = user_xy.shape
    U = pos.shape[1]
    d2 = squared_distances(user_xy, pos, alive, all_alive, user_cols)
    g = _gains(d2, k, pos, alive, all_alive, los_u, _buffers(R, U, N)[3])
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
    if k.free_range2 > 0:  # in place: flags[1] is what the bins and metrics read
        free &= _of_uav(d2, near1 - 1) <= k.free_range2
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


def _of_uav(a: np.ndarray, who: np.ndarray) -> np.ndarray:
    """(r, n): a[r, who[r, n], n] of a C-contiguous (r, U, n) array, as one flat take (a
    third faster here than take_along_axis, which builds an index per axis)."""
    r, U, n = a.shape
    flat = who + (np.arange(r) * U)[:, None]
    flat *= n
    flat += np.arange(n)
    return a.reshape(-1).take(flat)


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
