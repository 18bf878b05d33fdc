"""Rotary-wing propulsion energy (SPEC 1.3 v2): Zeng, Xu, Zhang 2019, and the paper's Eq. 5.

Zeng's P(V) is the power of *level* flight at speed V. Fed a 3D speed (as the paper's Eq. 5
is), a 10 m vertical step would cost dt P(10) = 125.78 J, less than hovering (168.48 J), and
the reward's energy term would pay agents to bob up and down. So the default "zeng2019" feeds
it the horizontal speed and adds the work of a climb, m g max(dh, 0); a descent recovers
nothing. "paper-eq5" keeps the printed formula: a plus inside the induced-power root (Zeng
has a minus: induced power falls with forward speed) and the 3D speed, for comparison.
"""

from __future__ import annotations

import numpy as np

from skycell.hub.config import EnergyConfig
from skycell.hub.kinematics import c_einsum


def propulsion_power(speed: np.ndarray | float, cfg: EnergyConfig) -> np.ndarray:
    """P(V) in watts for speed V (m/s), elementwise (level flight for zeng2019)."""
    v = np.asarray(speed, dtype=np.float64)
    v2 = v * v
    v0sq = cfg.v0 * cfg.v0
    blade = cfg.k0 * (1.0 + 3.0 * v2 / (cfg.u_tip * cfg.u_tip))
    root = np.sqrt(1.0 + v2 * v2 / (4.0 * v0sq * v0sq))
    sign = -1.0 if cfg.model == "zeng2019" else 1.0
    induced = cfg.k1 * np.sqrt(np.maximum(root + sign * v2 / (2.0 * v0sq), 0.0))
    parasite = 0.5 * cfg.k2 * v2 * v
    return blade + induced + parasite


class StepEnergy:
    """A step's energy from the executed displacement, elementwise, with a bound on the
    step's largest value: zeng2019 dt P(|d_xy| / dt) + m g max(d_z, 0), paper-eq5
    dt P(|d| / dt).

    Memoised for small arrays: a step of a few UAVs is otherwise ~20 numpy calls on a handful
    of numbers, and discrete moves give only a few distinct displacements. The level-flight
    part is memoised by the squared displacements it depends on (horizontal ones for
    zeng2019, 3D ones for paper-eq5: 2 or 3 values a UAV under discrete moves) and the climb
    part by the vertical ones (3 values a UAV), so both tables stay small for 8 UAVs whatever
    the policy. A memo hit returns the very floats the formula gave."""

    MEMO_LIMIT = 4096
    ARRAY_MEMO_LIMIT = 8192
    SMALL = 64

    def __init__(self, dt: float, cfg: EnergyConfig):
        self.dt, self.cfg = dt, cfg
        self.climb = cfg.model == "zeng2019"
        self.mg = cfg.mass_kg * cfg.gravity
        self._memo: dict[float, float] = {}
        self._arrays: dict[tuple, tuple[np.ndarray, float]] = {}
        self._climbs: dict[bytes, tuple[np.ndarray, float]] = {}

    def _level(self, d2: np.ndarray) -> np.ndarray:
        """dt P(sqrt(d2) / dt): the level-flight formula (zeng2019: d2 horizontal)."""
        speed = np.sqrt(d2)
        if self.dt != 1.0:
            speed /= self.dt
        return self.dt * propulsion_power(speed, self.cfg)

    def _formula(self, h2: np.ndarray, dz: np.ndarray) -> np.ndarray:
        if not self.climb:
            return self._level(h2 + dz * dz)
        return self._level(h2) + self.mg * np.maximum(dz, 0.0)

    def __call__(self, moves: np.ndarray, executed: np.ndarray) -> tuple[np.ndarray, float]:
        """(energy in J, a bound on its maximum) for (R, U, 3) moves of which `executed`
        (R, U) were carried out (the others are hovers: a rejected NaN move too)."""
        dz = np.where(executed, moves[..., 2], 0.0)
        if self.climb:
            d2 = c_einsum("ruk,ruk->ru", moves[..., :2], moves[..., :2])
        else:
            d2 = c_einsum("ruk,ruk->ru", moves, moves)
        d2 = np.where(executed, d2, 0.0)
        if d2.size > self.SMALL:
            e = self._level(d2)
            if self.climb:
                e += self.mg * np.maximum(dz, 0.0)
            return e, float(e.max()) if e.size else 0.0
        e, emax = self._memo_array(self._arrays, (d2.shape, d2.tobytes()), d2, self._per_value)
        if not self.climb:
            return e, emax
        c, cmax = self._memo_array(self._climbs, dz.tobytes(), dz, self._climb_work)
        # max(l + c) <= lmax + cmax, and rounding is monotone: a bound, as the world needs
        return e + c, emax + cmax

    def _climb_work(self, dz: np.ndarray) -> np.ndarray:
        return self.mg * np.maximum(dz, 0.0)

    def _memo_array(self, memo: dict, key, x: np.ndarray, fn) -> tuple[np.ndarray, float]:
        hit = memo.get(key)
        if hit is None:
            e = fn(x)
            emax = float(e.max()) if e.size else 0.0
            if len(memo) < self.ARRAY_MEMO_LIMIT:
                memo[key] = (e.copy(), emax)
            return e, emax
        return hit[0].copy(), hit[1]

    def _per_value(self, d2: np.ndarray) -> np.ndarray:
        memo = self._memo
        v = d2.ravel().tolist()
        try:
            e = [memo[x] for x in v]
        except KeyError:
            e = self._level(d2.ravel()).tolist()
            if len(memo) < self.MEMO_LIMIT:
                memo.update(zip(v, e, strict=True))
        return np.array(e).reshape(d2.shape)

    def largest(self, moves: np.ndarray) -> float:
        """The largest energy any of the (n, 3) displacements costs in one step."""
        d = np.asarray(moves, dtype=np.float64).reshape(-1, 3)
        return float(self._formula(d[:, 0] ** 2 + d[:, 1] ** 2, d[:, 2]).max())


def step_energy(displacement: np.ndarray, dt: float, cfg: EnergyConfig) -> np.ndarray:
    """Energy (J) of one step of length dt for executed displacements (..., 3)."""
    d = np.asarray(displacement, dtype=np.float64)
    return StepEnergy(dt, cfg)._formula(d[..., 0] ** 2 + d[..., 1] ** 2, d[..., 2])
