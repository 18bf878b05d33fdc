"""Rotary-wing propulsion energy: Zeng, Xu, Zhang 2019, and the paper's Eq. 5 (docs/MODEL.md,
Energy).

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

    Memoised per UAV for small fleets: a step of a few UAVs is otherwise ~25 numpy calls on a
    handful of numbers, while discrete moves give only 7 distinct displacements (and a
    rejected move is a hover). A dict keyed by the displacement costs a Python loop over the
    UAVs, whatever the policy's mix of moves; a memo hit returns the very float the formula
    gave (its operations are correctly rounded, so elementwise they give the same value in an
    array of any size)."""

    MEMO_LIMIT = 4096
    SMALL = 64

    def __init__(self, dt: float, cfg: EnergyConfig):
        self.dt, self.cfg = dt, cfg
        self.climb = cfg.model == "zeng2019"
        self.mg = cfg.mass_kg * cfg.gravity
        self._memo: dict[bytes, float] = {}
        self._hover = float(self.of(np.zeros(3))[()])
        self._actions: tuple[np.ndarray, np.ndarray] | None = None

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

    def of(self, d: np.ndarray) -> np.ndarray:
        """The energy of each executed displacement d (..., 3), m."""
        d = np.asarray(d, dtype=np.float64)
        return self._formula(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1], d[..., 2])

    def __call__(self, moves: np.ndarray, executed: np.ndarray) -> tuple[np.ndarray, float]:
        """(energy in J, its maximum) for (R, U, 3) float64 moves of which `executed`
        (R, U) were carried out (the others are hovers: a rejected NaN move too)."""
        if executed.size > self.SMALL:
            mx, my, mz = moves[..., 0], moves[..., 1], moves[..., 2]
            e = self._formula(
                np.where(executed, mx * mx + my * my, 0.0), np.where(executed, mz, 0.0)
            )
            return e, float(e.max()) if e.size else 0.0
        # one dict lookup a UAV, keyed by the 24 bytes of its float64 displacement
        raw = moves.tobytes()
        get, hover = self._memo.get, self._hover
        out = [
            get(raw[24 * i : 24 * i + 24]) if ok else hover
            for i, ok in enumerate(executed.ravel().tolist())
        ]
        if None in out:
            for i, e in enumerate(out):
                if e is None:
                    out[i] = self._one(raw[24 * i : 24 * i + 24])
        arr = np.array(out)
        arr.shape = executed.shape
        return arr, max(out) if out else 0.0

    def discrete(
        self, index: np.ndarray, executed: np.ndarray, table: np.ndarray
    ) -> tuple[np.ndarray, float]:
        """__call__ for moves that are rows `index` of the (7, 3) action table: the energy
        of each action is computed once, so a step is a gather (the same floats as
        __call__: the formula's operations are correctly rounded, elementwise)."""
        per = self._actions
        if per is None or per[0] is not table:
            per = self._actions = (table, self.of(table))
        e = np.where(executed, per[1].take(index), self._hover)
        return e, float(np.maximum.reduce(e, None)) if e.size else 0.0

    def _one(self, key: bytes) -> float:
        e = float(self.of(np.frombuffer(key, dtype=np.float64))[()])
        if len(self._memo) < self.MEMO_LIMIT:
            self._memo[key] = e
        return e

    def largest(self, moves: np.ndarray) -> float:
        """The largest energy any of the (n, 3) displacements costs in one step."""
        return float(self.of(np.reshape(moves, (-1, 3))).max())


def step_energy(displacement: np.ndarray, dt: float, cfg: EnergyConfig) -> np.ndarray:
    """Energy (J) of one step of length dt for executed displacements (..., 3)."""
    return StepEnergy(dt, cfg).of(displacement)
