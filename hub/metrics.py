"""Per-run evaluation figures (docs/MODEL.md: Connectivity and fairness, Energy, Evaluation),
accumulated step by step.

Only steps taken by World.step count (the reset observation is a snapshot, not a step), so an
episode of T steps has t = T in every average. Jain's index of an all-zero vector is 0 (the
formula is 0/0 there, and "nobody served" should not read as perfectly fair).
"""

from __future__ import annotations

from operator import mul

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
    """Running sums for R runs; `summary()` gives the per-run episode figures.

    One run keeps its per-run totals (connected user-steps, the load-fairness sum, the
    interference-free connected user-steps) as Python numbers: the same IEEE operations in
    the same order as a batch's (R,) arrays, without a numpy call per figure and step."""

    def __init__(self, R: int, U: int, N: int):
        self.R, self.U, self.N = R, U, N
        self._scalar = R == 1
        self.reset()

    def reset(self) -> None:
        R, U, N = self.R, self.U, self.N
        self.steps = 0
        # per-UAV sums over steps (summed over UAVs in summary()) and the count of connected
        # user-steps: fewer reductions per step than per-step totals
        self.rate_sum = np.zeros((R, U))
        self.energy_sum = np.zeros((R, U))
        self.deaths = np.zeros(R, dtype=np.int64)
        # per user, steps connected (row 0) and interference-free connected (row 1); float64
        # counts are exact, and one add takes both rows when the channel gives them together
        self.user_steps = np.zeros((2, R, N))
        if self._scalar:
            self._connected, self._load, self._free = 0, 0.0, 0
        else:
            self._connected = np.zeros(R, dtype=np.int64)
            self._load = np.zeros(R)
            self._free = None

    @property
    def connected_steps(self) -> np.ndarray:
        return self.user_steps[0]

    @property
    def free_steps(self) -> np.ndarray:
        return self.user_steps[1]

    @property
    def connected_sum(self) -> np.ndarray:
        return np.array(self._connected, dtype=np.int64).reshape(self.R)

    @property
    def fairness_load_sum(self) -> np.ndarray:
        return np.array(self._load, dtype=np.float64).reshape(self.R)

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
        free: np.ndarray | None = None,
        flags: np.ndarray | None = None,
        n_free: np.ndarray | None = None,
    ) -> np.ndarray:
        """Add one step; returns its coverage fraction (R,). `free`: the (R, N) users
        connected without interference (for fairness_free); `flags`: connected and free
        stacked (2, R, N), when the caller has them so. `all_alive`, `any_died`,
        `n_connected` (connected.sum(axis=1), the sum of the scores) and `n_free`
        (free.sum(axis=1)), when the caller knows them, spare passes."""
        self.steps += 1
        self.rate_sum += rate if dt == 1.0 else rate * dt
        self.energy_sum += energy
        us = self.user_steps
        if flags is not None:
            np.add(us, flags, out=us)
        else:
            us[0] += connected
            if free is not None:
                us[1] += free
        given = n_connected is not None
        if not given:
            n_connected = connected.sum(axis=1)
        if all_alive is None:
            all_alive = bool(alive.all())
        if self._scalar:
            nc = int(n_connected[0])
            self._connected += nc
            if n_free is not None:
                self._free += int(n_free[0])
            elif free is not None or flags is not None:
                self._free += int((flags[1, 0] if flags is not None else free[0]).sum())
            if all_alive:
                # the world's scores count its connected users: their sum is n_connected
                v = score[0].tolist()
                total = nc if given else sum(v)
                q = sum(map(mul, v, v)) * len(v)
                self._load += total * total / q if q > 0 else 0.0
            else:
                self._load += float(jain(score, alive)[0])
            # = connected.mean(axis=1): a float64 mean of 0/1 values is their exact count / N
            cov = np.array([nc / connected.shape[1]])
        else:
            self._connected += n_connected
            if all_alive:
                total = n_connected if given else score.sum(axis=1)
                self._load += jain_of_total(score, total)
            else:
                self._load += jain(score, alive)
            cov = n_connected / connected.shape[1]
        if any_died is None or any_died:
            self.deaths += died.sum(axis=1)
        return cov

    def fairness_free(self) -> np.ndarray:
        """(R,) Jain's index over users of their interference-free connected steps so far
        (scale-free: / t changes nothing)."""
        fs = self.user_steps[1]
        if self._scalar:  # float64 counts: exact sums
            s, s2 = float(self._free), float(fs[0] @ fs[0])
            denom = self.N * s2
            return np.array([s * s / denom if denom > 0 else 0.0])
        return jain(fs)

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
