"""Per-run evaluation figures (SPEC 1.2, 1.3, 5), accumulated step by step.

Only steps taken by World.step count (the reset observation is a snapshot, not a step), so an
episode of T steps has t = T in every average. Jain's index of an all-zero vector is 0 (the
formula is 0/0 there, and "nobody served" should not read as perfectly fair).
"""

from __future__ import annotations

import numpy as np

from skycell.hub.kinematics import c_einsum


def jain(x: np.ndarray, mask: np.ndarray | None = None, axis: int = -1) -> np.ndarray:
    """Jain's index (sum x)^2 / (n sum x^2) along `axis`, over the entries where `mask`."""
    x = np.asarray(x, dtype=np.float64)
    if mask is None:
        n = np.float64(x.shape[axis])
        s, s2 = x.sum(axis=axis), (x * x).sum(axis=axis)
    else:
        xm = np.where(mask, x, 0.0)
        n = mask.sum(axis=axis).astype(np.float64)
        s, s2 = xm.sum(axis=axis), (xm * xm).sum(axis=axis)
    denom = n * s2
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(denom > 0, s * s / np.where(denom > 0, denom, 1.0), 0.0)


def jain_counts(c: np.ndarray) -> np.ndarray:
    """Jain's index along the last axis of a count array (cheaper than jain on floats; the
    same result, since sums of integer-valued floats below 2^53 are exact in any order)."""
    if c.ndim == 2 and c.shape[0] == 1 and c.shape[1] <= 64:
        # a few numbers: exact Python integers; s^2 / (n s2) with both exact below 2^53 is
        # the same correctly rounded quotient as in float64
        v = c[0].tolist()
        s, s2 = sum(v), sum(x * x for x in v)
        denom = len(v) * s2
        return np.array([s * s / denom if denom > 0 else 0.0])
    if c.ndim == 2 and c.shape[0] == 1:
        # one run: a few numpy calls and Python floats (the same IEEE operations)
        f = c[0].astype(np.float64)
        s, s2 = float(f.sum()), float(f @ f)
        denom = c.shape[-1] * s2
        return np.array([s * s / denom if denom > 0 else 0.0])
    f = c.astype(np.float64)
    s = f.sum(axis=-1)
    s2 = np.einsum("...i,...i->...", f, f)
    denom = c.shape[-1] * s2
    return np.where(denom > 0, s * s / np.where(denom > 0, denom, 1.0), 0.0)


def jain_of_total(c: np.ndarray, total: np.ndarray) -> np.ndarray:
    """jain_counts(c) for an (R, n) integer array whose row sums `total` are known."""
    s2 = c_einsum("ri,ri->r", c, c)
    if c.shape[0] == 1:
        q = int(s2[0]) * c.shape[1]
        return np.array([int(total[0]) ** 2 / q if q > 0 else 0.0])
    s = total.astype(np.float64)
    denom = c.shape[1] * s2.astype(np.float64)
    return np.where(denom > 0, s * s / np.where(denom > 0, denom, 1.0), 0.0)


class EpisodeMetrics:
    """Running sums for R runs; `summary()` gives the per-run episode figures."""

    def __init__(self, R: int, U: int, N: int):
        self.R, self.U, self.N = R, U, N
        self.reset()

    def reset(self) -> None:
        R, U, N = self.R, self.U, self.N
        self.steps = 0
        # per-UAV sums over steps (summed over UAVs in summary()) and the count of connected
        # user-steps: fewer reductions per step than per-step totals
        self.rate_sum = np.zeros((R, U))
        self.energy_sum = np.zeros((R, U))
        self.connected_sum = np.zeros(R, dtype=np.int64)
        self.fairness_load_sum = np.zeros(R)
        self.deaths = np.zeros(R, dtype=np.int64)
        self.connected_steps = np.zeros((R, N), dtype=np.int32)

    @property
    def total_bits(self) -> np.ndarray:
        return self.rate_sum.sum(axis=1)

    @property
    def total_energy(self) -> np.ndarray:
        return self.energy_sum.sum(axis=1)

    @property
    def coverage_sum(self) -> np.ndarray:
        return self.connected_sum / self.N

    def update(
        self,
        rate: np.ndarray,
        energy: np.ndarray,
        connected: np.ndarray,
        score: np.ndarray,
        alive: np.ndarray,
        died: np.ndarray,
        dt: float,
        all_alive: bool | None = None,
        any_died: bool | None = None,
        n_connected: np.ndarray | None = None,
    ) -> np.ndarray:
        """Add one step; returns its coverage fraction (R,). `all_alive`, `any_died` and
        `n_connected` (connected.sum(axis=1), the sum of the scores), when the caller knows
        them, spare passes."""
        self.steps += 1
        self.rate_sum += rate if dt == 1.0 else rate * dt
        self.energy_sum += energy
        # = connected.mean(axis=1): a float64 sum of 0/1 values is their exact count
        given = n_connected is not None
        if not given:
            n_connected = connected.sum(axis=1)
        self.connected_sum += n_connected
        cov = n_connected / connected.shape[1]
        if all_alive is None:
            all_alive = bool(alive.all())
        if all_alive:
            # the world's scores count its connected users: their sum is n_connected
            total = n_connected if given else score.sum(axis=1)
            self.fairness_load_sum += jain_of_total(score, total)
        else:
            self.fairness_load_sum += jain(score, alive)
        if any_died is None or any_died:
            self.deaths += died.sum(axis=1)
        self.connected_steps += connected
        return cov

    def fairness_users(self) -> np.ndarray:
        if self.steps == 0:
            return np.zeros(self.R)
        return jain_counts(self.connected_steps)  # Jain is scale-free: / t changes nothing

    def summary(self) -> dict[str, np.ndarray]:
        t = max(self.steps, 1)
        with np.errstate(divide="ignore", invalid="ignore"):
            ee = np.where(
                self.total_energy > 0,
                self.total_bits / np.where(self.total_energy > 0, self.total_energy, 1.0),
                0.0,
            )
        return {
            "energy_efficiency_bits_per_joule": ee,
            "coverage_pct": 100.0 * self.coverage_sum / t,
            "total_energy_j": self.total_energy.copy(),
            "total_bits": self.total_bits.copy(),
            "fairness_users": self.fairness_users(),
            "fairness_load": self.fairness_load_sum / t,
            "deaths": self.deaths.copy(),
            "steps": np.full(self.R, self.steps, dtype=np.int64),
        }
