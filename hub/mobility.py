"""Ground-user mobility (docs/MODEL.md, Ground users): static, random walk, random waypoint,
Gauss-Markov.

Each model keeps its own state for one user group (a contiguous slice of the world's user
axis) and moves the group's positions in place. Angles are radians throughout; speeds are
m/s, displacements speed * dt.

- RW: each step a fresh speed U[0, speed_max] and heading U[0, 2 pi); borders reflect (the
  position is folded back into the area, so it can never leave it).
- RWP: destination U(area), speed U[v_min, speed_max]; on arrival (when the remaining distance
  is within this step's travel) the user stops on its destination and pauses U[0, pause_max]
  seconds, counted down in whole steps, then leaves for a fresh destination at a fresh speed.
  v_min > 0 keeps the long-run mean speed from decaying to zero (Yoon et al. 2003).
- GMM (Camp et al. 2002): x_n = x_{n-1} + s_{n-1} cos d_{n-1} dt (y with sin), then
  s_n = a s_{n-1} + (1-a) s_mean + sqrt(1-a^2) sigma_s z and likewise d_n. Since angles are
  circular, d_mean enters as its representative nearest to d_{n-1} (otherwise a heading of
  6.2 rad pulled towards 0 would swing the long way round). d_mean starts as the user's
  initial heading; within edge_fraction of a side Camp's edge rule replaces it (pointing into
  the area: 0, pi/2, pi, 3pi/2, diagonals in corners), and the replacement persists after the
  user leaves the band (model version 2: falling back to the initial heading walked every user
  back to the border, where all of them oscillated by step 1500). The speed is clipped to
  [0, speed_max]; a user that still reaches a border is reflected like RW (heading mirrored).

Randomness: counter-based (hub/rng.py), keyed by (episode, stream of the group, step, user).
"""

from __future__ import annotations

import math

import numpy as np

from skycell.hub.config import AreaConfig, MobilityConfig
from skycell.hub.kinematics import c_einsum
from skycell.hub.rng import RunRNG, to_uniform_pair

TWO_PI = 2.0 * math.pi
_F32 = np.float32


def cos_sin(angle: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """cos and sin in float32 (numpy vectorises those, float64 trig far less: docs/BENCHMARKS.md,
    "Channel choices"), returned as float64. A heading good to 1e-7 is ample for a pedestrian."""
    a = np.ascontiguousarray(angle, dtype=_F32)
    return np.cos(a).astype(np.float64), np.sin(a).astype(np.float64)


def wrap_2pi(a: np.ndarray) -> np.ndarray:
    """Into [0, 2 pi) (np.mod is slow on float64)."""
    return a - TWO_PI * np.floor(a * (1.0 / TWO_PI))


def reflect_into(v: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray | None]:
    """Fold coordinates into [0, size] (mirror at the borders); also says who was mirrored an
    odd number of times (None when nobody left), so a heading can be mirrored too."""
    outside = (v < 0.0) | (v > size)
    if not outside.any():
        return v, None
    m = np.mod(v, 2.0 * size)
    folded = np.where(m > size, 2.0 * size - m, m)
    # mirrored an odd number of times <=> floor(v / size) is odd
    odd = outside & (np.floor(v / size).astype(np.int64) % 2 != 0)
    return np.where(outside, folded, v), odd


class Mobility:
    """One group's mobility model; it owns the group's positions as one planar (R, 2, n)
    array `p` (x = p[:, 0], y = p[:, 1], contiguous: numpy's inner loops then run over the
    users, not over a length-2 axis); `xy` is the (R, n, 2) view the world copies out."""

    def __init__(self, area: AreaConfig, cfg: MobilityConfig, dt: float, stream: int):
        self.area, self.cfg, self.dt, self.stream = area, cfg, dt, stream
        self.moves = True

    @property
    def x(self) -> np.ndarray:
        return self.p[:, 0]

    @property
    def y(self) -> np.ndarray:
        return self.p[:, 1]

    @property
    def xy(self) -> np.ndarray:
        return self.p.transpose(0, 2, 1)

    def set_xy(self, xy: np.ndarray) -> None:
        """Put the group at (R, n, 2) positions (copied); model state is kept."""
        self.p = np.array(np.asarray(xy, dtype=np.float64).transpose(0, 2, 1), order="C")

    def reset(self, x: np.ndarray, y: np.ndarray, rng: RunRNG, episode: int) -> None:
        self.p = np.stack((x, y), axis=1).astype(np.float64, copy=False)

    def step(self, rng: RunRNG, episode: int, step: int) -> None:
        pass


class Static(Mobility):
    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        self.moves = False


class RandomWalk(Mobility):
    def step(self, rng, episode, step):
        n = self.p.shape[2]
        u1, u2 = rng.uniform_pair(episode, self.stream, step, n)
        dist = (self.cfg.speed_max * self.dt) * u1
        c, s = cos_sin(TWO_PI * u2)
        x = reflect_into(self.x + dist * c, self.area.width)[0]
        y = reflect_into(self.y + dist * s, self.area.height)[0]
        self.p = np.stack((x, y), axis=1)


class RandomWaypoint(Mobility):
    def reset(self, x, y, rng, episode):
        super().reset(x, y, rng, episode)
        n = self.p.shape[2]
        u1, u2 = rng.uniform_pair(episode, self.stream, 0, 2 * n)
        self.dest_x = u1[:, :n] * self.area.width
        self.dest_y = u2[:, :n] * self.area.height
        self.speed = self._speed(u1[:, n:])
        self.pause = np.zeros_like(self.speed)

    def _speed(self, u: np.ndarray) -> np.ndarray:
        lo = self.cfg.rwp_speed_min
        return lo + (self.cfg.speed_max - lo) * u

    def step(self, rng, episode, step):
        x, y = self.x, self.y
        moving = self.pause <= 0.0
        self.pause = np.where(moving, 0.0, self.pause - self.dt)
        ex = self.dest_x - x
        ey = self.dest_y - y
        dist = np.hypot(ex, ey)
        travel = self.speed * self.dt
        arrive = moving & (dist <= travel)
        go = moving & ~arrive
        frac = np.where(go, travel / np.where(dist > 0, dist, 1.0), 0.0)
        self.p = np.stack(
            (
                np.where(arrive, self.dest_x, x + frac * ex),
                np.where(arrive, self.dest_y, y + frac * ey),
            ),
            axis=1,
        )
        runs, items = np.nonzero(arrive)
        if runs.size:
            b0 = rng.bits_at(episode, self.stream, step, runs, 2 * items)
            b1 = rng.bits_at(episode, self.stream, step, runs, 2 * items + 1)
            ua, ub = to_uniform_pair(b0)
            uc, ud = to_uniform_pair(b1)
            self.dest_x[runs, items] = ua * self.area.width
            self.dest_y[runs, items] = ub * self.area.height
            self.speed[runs, items] = self._speed(uc)
            self.pause[runs, items] = ud * self.cfg.rwp_pause_max


# Camp's edge rule: mean heading by (left/right, bottom/top) zone code; NaN = not near an edge.
_EDGE_TABLE = np.full(9, np.nan)
for _vx in (-1, 0, 1):
    for _vy in (-1, 0, 1):
        if _vx or _vy:
            _EDGE_TABLE[(_vx + 1) * 3 + _vy + 1] = math.atan2(_vy, _vx) % TWO_PI


class GaussMarkov(Mobility):
    """Speed and heading in float32, kept together as one planar (2, R, n) array `sd`:
    row 0 the speed (m/s), row 1 the heading in *turns* (radians / 2 pi, in [0, 1)), so the
    AR(1) update of both is one numpy call per operation and wrapping an angle is a floor
    or a rint. The heading's (cos, sin) is one planar (R, 2, n) float32 array `cs`, so x and
    y move in one numpy call. `dir` gives the heading in radians."""

    def _constants(self) -> None:
        """Per-model constants from the configuration, read at every reset (so an edit of
        the configuration takes effect at the next episode)."""
        a, c = self.area, self.cfg
        f = c.gmm_edge_fraction
        self._size = np.array([a.width, a.height])[:, None]
        self._edge_lo = np.array([f * a.width, f * a.height])[:, None]
        self._edge_hi = np.array([(1.0 - f) * a.width, (1.0 - f) * a.height])[:, None]
        lo, hi = self._edge_lo[:, 0], self._edge_hi[:, 0]
        self._square = a.width == a.height
        self._bins = None
        if self._square and lo[0] == lo[1] and hi[0] == hi[1] and lo[0] <= hi[0]:
            # the count of [0, lo, next float above hi, next float above the side] that are
            # <= x: 0 below the area, 1 low edge, 2 middle, 3 high edge, 4 beyond the side
            up = np.nextafter(np.array([hi[0], a.width]), np.inf)
            self._bins = np.array([0.0, lo[0], up[0], up[1]])
        alpha = c.gmm_alpha
        self._q = math.sqrt(max(0.0, 1.0 - alpha * alpha))
        # float32 scales of the (speed, heading in turns) noise rows, and the constant
        # (1 - a) s_mean that the speed row adds every step (folded into the noise)
        self._noise_scale = np.array(
            [self._q * c.gmm_sigma_speed, self._q * c.gmm_sigma_dir / TWO_PI], dtype=_F32
        )[:, None, None]
        self._noise_shift = np.array([(1.0 - alpha) * c.gmm_speed_mean, 0.0], dtype=_F32)[
            :, None, None
        ]
        self._alpha, self._one_minus_alpha = _F32(alpha), _F32(1.0 - alpha)
        self._speed_max = _F32(c.speed_max)

    # Normals for up to NOISE_STEPS steps are drawn at once while R x steps x n stays within
    # NOISE_ELEMENTS: counter-based draws make a block the same numbers as step-by-step ones.
    NOISE_STEPS = 64
    NOISE_ELEMENTS = 1 << 15
    HEAD_TABLE_USERS = 1 << 12

    def _noise(self, rng: RunRNG, episode: int, step: int) -> np.ndarray:
        """(2, R, n) float32 of `step`: q sigma-scaled normals (heading row in turns), the
        speed row plus (1 - a) s_mean."""
        s0 = self._block_step
        if (
            s0 <= step < self._block_end
            and episode == self._block_episode
            and rng is self._block_rng
        ):
            return self._block[step - s0]
        R, _, n = self.p.shape
        steps = max(1, min(self.NOISE_STEPS, self.NOISE_ELEMENTS // max(1, R * n)))
        z = _normals2(rng.bits_steps(episode, self.stream, step, steps, n))  # (2, R, S, n)
        z *= self._noise_scale[..., None]
        z[0] += self._noise_shift[0, 0, 0]
        # (S, 2, R, n): each step's normals one contiguous block
        self._block = np.ascontiguousarray(z.transpose(2, 0, 1, 3))
        self._block_step, self._block_end = step, step + steps
        self._block_episode, self._block_rng = episode, rng
        return self._block[0]

    def _forget_noise(self) -> None:
        self._block = None
        self._block_step = self._block_end = 0
        self._block_episode = self._block_rng = None

    def reset(self, x, y, rng, episode):
        super().reset(x, y, rng, episode)
        self._forget_noise()
        self._constants()
        n = self.p.shape[2]
        u1, u2 = rng.uniform_pair(episode, self.stream, 0, n)
        R = u1.shape[0]
        # speed and heading state in float32: half the memory traffic, ample precision
        sd = np.empty((2, R, n), dtype=_F32)
        sd[0] = u1 * self.cfg.speed_max
        sd[1] = u2  # heading U[0, 2 pi) in turns
        self.sd = sd
        self.turn_mean = sd[1].copy()
        # per user: the 9 mean headings (turns) by zone code, the user's own in the middle
        # (code 4), for few users (a gather from a table this size stays in cache)
        self._heads = None
        if R * n <= self.HEAD_TABLE_USERS:
            heads = np.empty((R, n, 9), dtype=_F32)
            heads[:] = _EDGE_TURN
            heads[:, :, 4] = self.turn_mean
            if self._bins is not None:
                # 5 x 5 zones (outside, low edge, middle, high edge, outside) per axis; the
                # outside ones hold _OUTSIDE, so the gather also tells whether anyone left
                h25 = np.full((R, n, 5, 5), _OUTSIDE, dtype=_F32)
                h25[:, :, 1:4, 1:4] = heads.reshape(R, n, 3, 3)
                heads = h25
            width = heads[0, 0].size
            self._heads = heads.reshape(-1)
            self._head_base = (width * np.arange(R * n, dtype=np.int64)).reshape(R, n)
            # where each user's own mean sits in its row (the middle zone)
            self._own_mean = self._head_base + (12 if width == 25 else 4)
        # scratch the step refreshes in place (the model owns it; nobody else holds it)
        self.cs = np.empty((R, 2, n), dtype=_F32)
        self._move = np.empty((R, 2, n), dtype=_F32)
        self._angle = np.empty((R, n), dtype=_F32)
        self._rep = np.empty((R, n), dtype=_F32)
        self._t = np.empty((R, n), dtype=_F32)
        self._set_cos_sin()

    def _set_cos_sin(self) -> None:
        angle = np.multiply(self.sd[1], _TWO_PI32, out=self._angle)
        cs = self.cs
        np.cos(angle, out=cs[:, 0])
        np.sin(angle, out=cs[:, 1])

    @property
    def speed(self) -> np.ndarray:
        return self.sd[0]

    @property
    def dir(self) -> np.ndarray:
        """Heading in radians, [0, 2 pi)."""
        return np.minimum(self.sd[1] * _TWO_PI32, _BELOW_2PI)

    @property
    def cos(self) -> np.ndarray:
        return self.cs[:, 0]

    @property
    def sin(self) -> np.ndarray:
        return self.cs[:, 1]

    def _mean_turn(self, p: np.ndarray, out: np.ndarray) -> np.ndarray:
        """d_mean (turns) of every user into `out`: its own, or Camp's edge heading near a
        side (docs/MODEL.md, Ground users)."""
        # zone per axis: 0 low edge, 1 middle, 2 high edge (x >= lo, plus x > hi); the
        # heading is entry 3 zone_x + zone_y of the user's row of _heads (middle: own mean)
        if self._heads is None:  # many users: int8 comparisons and a 9-entry table
            zone = (p >= self._edge_lo).view(np.int8) + (p > self._edge_hi).view(np.int8)
            code = zone[:, 0] * np.int8(3)
            code += zone[:, 1]
            return np.where(_EDGE_NEAR.take(code), _EDGE_TURN.take(code), self.turn_mean)
        if self._bins is not None:  # a square: one searchsorted, 5 zones per axis
            zone = self._bins.searchsorted(p, "right")
            code = c_einsum("rkn,k->rn", zone, _ZONE_WEIGHTS5)
        else:
            zone = (p >= self._edge_lo).view(np.int8) + (p > self._edge_hi).view(np.int8)
            code = c_einsum("rkn,k->rn", zone, _ZONE_WEIGHTS[zone.dtype.char])
        code += self._head_base
        return self._heads.take(code, out=out)

    def _remember(self, mean: np.ndarray) -> None:
        """Make `mean` (turns, every user inside the area) each user's own d_mean from now
        on: unchanged in the middle, Camp's inward heading where the user is in the band."""
        if self._heads is None:
            np.copyto(self.turn_mean, mean)
        else:
            self._heads.put(self._own_mean, mean)

    def step(self, rng, episode, step):
        sd = self.sd  # updated in place (the model owns it; nobody else holds it)
        d = sd[0] if self.dt == 1.0 else sd[0] * _F32(self.dt)
        move = np.multiply(self.cs, d[:, None, :], out=self._move)
        p = self.p  # in place too: the world copies the positions out every step
        p += move  # float32 step added to float64 positions
        rep = None
        if self._heads is not None and self._bins is not None:
            # the mean headings, and whether anyone left the area, in one gather
            rep = self._mean_turn(p, self._rep)
            outside = np.maximum.reduce(rep, None) > 1.0
        elif self._square:
            outside = p.min() < 0.0 or p.max() > self.area.width
        else:
            outside = ((p < 0.0) | (p > self._size)).any()
        if outside:
            rep = None
            nx, fx = reflect_into(p[:, 0], self.area.width)
            ny, fy = reflect_into(p[:, 1], self.area.height)
            self.p = p = np.stack((nx, ny), axis=1)
            if fx is not None:  # pi - heading
                sd[1] = np.where(fx, _F32(0.5) - sd[1], sd[1])
            if fy is not None:  # - heading
                sd[1] = np.where(fy, -sd[1], sd[1])
        turn = sd[1]
        # the mean's representative nearest to the heading: mean - rint(mean - heading)
        if rep is None:
            rep = self._mean_turn(p, self._rep)
        # the edge rule's heading persists once the user leaves the band (model version 2)
        if self.cfg.gmm_edge_persist:
            self._remember(rep)
        t = np.subtract(rep, turn, out=self._t)
        np.rint(t, out=t)
        rep -= t
        rep *= self._one_minus_alpha
        # [s, d] <- a [s, d] + [(1 - a) s_mean, (1 - a) rep] + q sigma z
        sd *= self._alpha
        sd += self._noise(rng, episode, step) if self._q > 0.0 else self._noise_shift
        turn += rep
        s = sd[0]
        _clip(s, _F32(0.0), self._speed_max, out=s)
        np.floor(turn, out=t)
        turn -= t
        # a float32 rounding can land exactly on 1 turn: keep it below
        np.minimum(turn, _BELOW_ONE, out=turn)
        self._set_cos_sin()


def _edge_heading() -> np.ndarray:
    """Camp's inward heading (float32) by zone code 3 zone_x + zone_y (middle, 4: unused)."""
    heading = np.zeros(9, dtype=_F32)
    for code in range(9):
        mean = _EDGE_TABLE[8 - code]
        if not math.isnan(mean):
            heading[code] = mean
    return heading


def _normals(bits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two float32 standard normals per 64-bit hash (Box-Muller); the radius's uniform keeps
    24 bits, so |z| <= 5.8: tails beyond that matter nothing to a walking speed."""
    hi = (bits >> np.uint64(40)).astype(_F32)
    u = (hi + _F32(0.5)) * _F32(1.0 / 16777216.0)
    lo = (bits & np.uint64(0xFFFFFF)).astype(_F32)
    ang = (lo + _F32(0.5)) * _F32(TWO_PI / 16777216.0)
    r = np.sqrt(_F32(-2.0) * np.log(u))
    c, s = np.cos(ang), np.sin(ang)
    return r * c, r * s


def _normals2(bits: np.ndarray) -> np.ndarray:
    """_normals as one (2, *bits.shape) array [z0, z1]: the same float32 operations in fewer
    calls."""
    buf = np.empty((2,) + bits.shape, dtype=_F32)
    buf[0] = bits >> _SHIFT40
    buf[1] = bits & _MASK24
    buf += _F32(0.5)
    buf *= _UNIFORM_SCALE.reshape((2,) + (1,) * bits.ndim)
    r = np.log(buf[0])
    r *= _F32(-2.0)
    np.sqrt(r, out=r)
    ang = buf[1]
    z = np.empty_like(buf)
    np.cos(ang, out=z[0])
    np.sin(ang, out=z[1])
    z *= r
    return z


_SHIFT40 = np.uint64(40)
_MASK24 = np.uint64(0xFFFFFF)
_UNIFORM_SCALE = np.array([1.0 / 16777216.0, TWO_PI / 16777216.0], dtype=_F32)
_EDGE_HEADING = _edge_heading()
_EDGE_TURN = (_EDGE_HEADING.astype(np.float64) / TWO_PI).astype(_F32)
_EDGE_NEAR = np.arange(9) != 4
_ZONE_WEIGHTS5 = np.array([5, 1], dtype=np.intp)
_OUTSIDE = _F32(2.0)  # a "mean heading" of 2 turns: the user is outside the area
_ZONE_WEIGHTS = {np.dtype(t).char: np.array([3, 1], dtype=t) for t in (np.int8, np.int64, np.intp)}
_BELOW_ONE = np.nextafter(_F32(1.0), _F32(0.0))
_BELOW_2PI = np.nextafter(_F32(TWO_PI), _F32(0.0))
_TWO_PI32 = _F32(TWO_PI)
_clip = np._core.umath.clip  # the ufunc behind np.clip, without its Python wrapper


MODELS: dict[str, type[Mobility]] = {
    "static": Static,
    "rw": RandomWalk,
    "rwp": RandomWaypoint,
    "gmm": GaussMarkov,
}
