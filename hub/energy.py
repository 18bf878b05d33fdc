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
    """A step's energy from the executed displacement, elementwise, with the step's largest
    value: zeng2019 dt P(|d_xy| / dt) + m g max(d_z, 0), paper-eq5 dt P(|d| / dt).

    Memoised for small arrays: a step of a few UAVs is otherwise ~20 numpy calls on a handful
    of numbers, and discrete moves give only a few distinct displacements. A memo hit returns
    the very floats the formula gave."""

    MEMO_LIMIT = 4096
    ARRAY_MEMO_LIMIT = 8192
    SMALL = 64

    def __init__(self, dt: float, cfg: EnergyConfig):
        self.dt, self.cfg = dt, cfg
        self.climb = cfg.model == "zeng2019"
        self.mg = cfg.mass_kg * cfg.gravity
        self._memo: dict[tuple[float, float], float] = {}
        self._arrays: dict[tuple, tuple[np.ndarray, float]] = {}

    def _formula(self, h2: np.ndarray, dz: np.ndarray) -> np.ndarray:
        if self.climb:
            speed = np.sqrt(h2)
        else:
            speed = np.sqrt(h2 + dz * dz)
        if self.dt != 1.0:
            speed /= self.dt
        e = self.dt * propulsion_power(speed, self.cfg)
        if self.climb:
            e = e + self.mg * np.maximum(dz, 0.0)
        return e

    def __call__(self, h2: np.ndarray, dz: np.ndarray) -> tuple[np.ndarray, float]:
        """(energy in J, its maximum) for squared horizontal displacements `h2` (m^2) and
        vertical ones `dz` (m), both 0 where a move was not executed."""
        if h2.size > self.SMALL:
            e = self._formula(h2, dz)
            return e, float(e.max()) if e.size else 0.0
        # whole arrays first (discrete moves repeat few patterns), then per value
        key = (h2.shape, h2.tobytes(), dz.tobytes())
        hit = self._arrays.get(key)
        if hit is None:
            e = self._per_value(h2, dz)
            emax = float(e.max()) if e.size else 0.0
            if len(self._arrays) < self.ARRAY_MEMO_LIMIT:
                self._arrays[key] = (e.copy(), emax)
            return e, emax
        return hit[0].copy(), hit[1]

    def _per_value(self, h2: np.ndarray, dz: np.ndarray) -> np.ndarray:
        memo = self._memo
        pairs = list(zip(h2.ravel().tolist(), dz.ravel().tolist(), strict=True))
        try:
            e = [memo[x] for x in pairs]
        except KeyError:
            e = self._formula(h2.ravel(), dz.ravel()).tolist()
            if len(memo) < self.MEMO_LIMIT:
                memo.update(zip(pairs, e, strict=True))
        return np.array(e).reshape(h2.shape)

    def largest(self, moves: np.ndarray) -> float:
        """The largest energy any of the (n, 3) displacements costs in one step."""
        d = np.asarray(moves, dtype=np.float64).reshape(-1, 3)
        return float(self._formula(d[:, 0] ** 2 + d[:, 1] ** 2, d[:, 2]).max())


def step_energy(displacement: np.ndarray, dt: float, cfg: EnergyConfig) -> np.ndarray:
    """Energy (J) of one step of length dt for executed displacements (..., 3)."""
    d = np.asarray(displacement, dtype=np.float64)
    return StepEnergy(dt, cfg)._formula(d[..., 0] ** 2 + d[..., 1] ** 2, d[..., 2])
