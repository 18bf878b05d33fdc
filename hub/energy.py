"""Rotary-wing propulsion power (SPEC 1.3): Zeng, Xu, Zhang 2019, and the paper's printed Eq. 5.

The two differ only in the sign inside the induced-power root: Zeng's model has a minus
(induced power falls with forward speed); the paper prints a plus. Both are kept so results can
be compared with the paper's as printed.
"""

from __future__ import annotations

import numpy as np

from skycell.hub.config import EnergyConfig


def propulsion_power(speed: np.ndarray | float, cfg: EnergyConfig) -> np.ndarray:
    """P(V) in watts for horizontal-equivalent speed V (m/s), elementwise."""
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
    """A step's energy dt * P(V) from the squared executed displacements |d|^2 (V = |d| / dt),
    elementwise, with the step's largest value; memoised for small arrays: a step of a few
    UAVs is otherwise ~20 numpy calls on a handful of numbers, and discrete moves give only a
    few distinct displacements. A memo hit returns the very floats the formula gave."""

    MEMO_LIMIT = 4096
    ARRAY_MEMO_LIMIT = 8192
    SMALL = 64

    def __init__(self, dt: float, cfg: EnergyConfig):
        self.dt, self.cfg = dt, cfg
        self._memo: dict[float, float] = {}
        self._arrays: dict[tuple, tuple[np.ndarray, float]] = {}

    def speed(self, d2: np.ndarray) -> np.ndarray:
        speed = np.sqrt(d2)
        if self.dt != 1.0:
            speed /= self.dt
        return speed

    def __call__(self, d2: np.ndarray) -> tuple[np.ndarray, float]:
        """(energy in J, its maximum) for squared displacements `d2` (m^2)."""
        if d2.size > self.SMALL:
            e = self.dt * propulsion_power(self.speed(d2), self.cfg)
            return e, float(e.max()) if e.size else 0.0
        # whole arrays first (discrete moves repeat few patterns), then per value
        key = (d2.shape, d2.tobytes())
        hit = self._arrays.get(key)
        if hit is None:
            e = self._per_value(self.speed(d2))
            emax = float(e.max()) if e.size else 0.0
            if len(self._arrays) < self.ARRAY_MEMO_LIMIT:
                self._arrays[key] = (e.copy(), emax)
            return e, emax
        return hit[0].copy(), hit[1]

    def _per_value(self, speed: np.ndarray) -> np.ndarray:
        memo = self._memo
        v = speed.ravel().tolist()
        try:
            e = [memo[x] for x in v]
        except KeyError:
            e = (self.dt * propulsion_power(speed.ravel(), self.cfg)).tolist()
            if len(memo) < self.MEMO_LIMIT:
                memo.update(zip(v, e, strict=True))
        return np.array(e).reshape(speed.shape)


def step_energy(displacement: np.ndarray, dt: float, cfg: EnergyConfig) -> np.ndarray:
    """Energy (J) of one step of length dt for executed displacements (..., 3)."""
    d = np.asarray(displacement, dtype=np.float64)
    speed = np.sqrt(np.einsum("...k,...k->...", d, d)) / dt
    return dt * propulsion_power(speed, cfg)
