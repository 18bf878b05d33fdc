"""The statistics of `skycell experiment`: intervals over training seeds, paired comparisons,
ratio intervals on the log scale, and the rule that turns an interval into a verdict.

Library. scipy.stats: `bootstrap` for every interval, `trim_mean` for the interquartile mean
(IQM, Agarwal et al. 2021, "Deep RL at the edge of the statistical precipice"). rliable, the
library of that paper, was tried (`pip install --dry-run rliable`): it pulls arch, statsmodels,
pandas, seaborn, patsy, formulaic, absl-py and four more for what here is one call each to
scipy (with one task per comparison its stratified bootstrap is a plain bootstrap), and it has
no paired ratio interval; so scipy alone.

Intervals (95 %, BCa bootstrap, 10,000 resamples; percentile where BCa is degenerate; none
where a sample is constant: the value itself, `exact`):
- a learner at a point: per training seed, the mean over the point's evaluation runs (the cell's
  value in cells.csv); the interval is a bootstrap over those seeds. Fewer than MIN_SAMPLES
  (5) finished seeds: no interval, and the tables say so. A bootstrap resamples only the
  values it has, so over 2 seeds its 95 % interval is about their range and over 3 or 4 it
  still covers the truth far less often than it claims (Efron and Tibshirani 1993, ch. 14;
  Agarwal et al. 2021 show the same for few runs); at 5 to 9 seeds it is still somewhat
  narrow, which the report says beside its verdicts.
- a reference policy (random, hover, spread: one untrained cell per point): a bootstrap over
  its evaluation runs (eval.json's `per_run`).
- A vs B at one point, as the ratio of their means, bootstrapped on the log scale (the
  statistic is log(mean A / mean B); its bounds are exponentiated), so a gain is never below
  -100 %. Paired: every cell of a point runs on the same seeded evaluation runs, so each side's
  per-seed mean is over the very same runs; two learners are paired by training seed (seed k
  trains both in the same world, the seeds finished by both are used), a learner against a
  reference is a bootstrap over the learner's seeds on the reference's runs, two references a
  bootstrap over their (paired) runs.
- Every resample stream is seeded by the fixed BOOT_SEED and the comparison's own name, so a
  report rebuilt from the same cells is the same to the digit, whatever else it computes.
A positive metric's interval lies within the range of its bootstrap means, so never below 0.

Verdicts (`verdict`, `level_verdict`), the rule the report prints (RULE):
- "consistent with the paper": the interval is settled in the paper's direction (for a gain,
  wholly above no difference; for a level, wholly inside the paper's range); whether the
  paper's magnitude lies in the interval is said beside it.
- "contradicts it": settled in the opposite direction (a gain's interval wholly below no
  difference; a level's wholly outside the paper's range).
- "not settled": the interval includes no difference (a level's overlaps the range's edge),
  or there is no interval (fewer than MIN_SAMPLES seeds), which is then said.
"""

from __future__ import annotations

import math
import warnings
import zlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats

BOOT_SEED = 19  # issue 19: the report's bootstrap streams
RESAMPLES = 10_000
LEVEL = 0.95
IQM_CUT = 0.25  # trimmed from each end: the interquartile mean
MIN_SAMPLES = 5  # the fewest training seeds (or runs) a bootstrap interval is drawn from
CONSISTENT, CONTRADICTS, NOT_SETTLED = "consistent with the paper", "contradicts it", "not settled"
RULE = (
    'Verdicts: "consistent with the paper" when the 95 % interval is settled in the paper\'s '
    "direction (a gain's interval wholly above no difference, a level's wholly inside the "
    "paper's range), with whether the paper's magnitude lies in the interval said beside it; "
    '"contradicts it" when it is settled in the opposite direction (wholly below no '
    'difference; wholly outside the range); "not settled" when the interval includes no '
    "difference (a level's overlaps the range's edge) or there is none (fewer than "
    f"{MIN_SAMPLES} training seeds: a bootstrap over fewer is about their range)."
)
METHOD_TEXT = (
    f"95 % BCa bootstrap ({RESAMPLES:,} resamples, seeded), percentile where BCa is degenerate"
)


@dataclass(frozen=True)
class Interval:
    """A point estimate and its 95 % interval; `lo`/`hi` are NaN when there is none (`why`)."""

    value: float
    lo: float = math.nan
    hi: float = math.nan
    over: str = ""  # "training seeds", "evaluation runs", ...
    method: str = "none"  # "BCa", "percentile", "exact", "none"
    n: int = 0
    why: str = ""

    @property
    def has(self) -> bool:
        return math.isfinite(self.lo) and math.isfinite(self.hi)

    def side(self, null: float) -> int:
        """+1 when the interval lies wholly above `null`, -1 wholly below, 0 otherwise."""
        if not self.has:
            return 0
        return 1 if self.lo > null else (-1 if self.hi < null else 0)


def rng(*key: object) -> np.random.Generator:
    """The bootstrap stream of one named quantity: BOOT_SEED and a CRC of its name."""
    name = "|".join(str(k) for k in key).encode()
    return np.random.default_rng([BOOT_SEED, zlib.crc32(name)])


def bootstrap(samples: Sequence[np.ndarray], statistic, key: tuple, paired: bool = False):
    """(lo, hi, method) of `statistic` (vectorised, `axis` keyword) over resamples of
    `samples`: BCa, or the percentile interval where BCa cannot be computed."""
    for method in ("BCa", "percentile"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = stats.bootstrap(
                tuple(samples),
                statistic,
                paired=paired,
                vectorized=True,
                n_resamples=RESAMPLES,
                confidence_level=LEVEL,
                method=method,
                rng=rng(*key),
            )
        lo, hi = (float(v) for v in res.confidence_interval)
        if math.isfinite(lo) and math.isfinite(hi):
            return lo, hi, method
    return math.nan, math.nan, "none"


def _mean(x, axis=-1):
    return np.mean(x, axis=axis)


def _too_few(n: int, unit: str) -> str:
    return f"{n} {unit}{'' if n == 1 else 's'}: no interval (needs {MIN_SAMPLES})"


def mean_interval(values: Sequence[float], over: str, key: tuple, unit: str = "seed") -> Interval:
    """The mean of `values` (one per training seed, or per evaluation run) and its interval."""
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        return Interval(math.nan, why="no finished cell")
    m = float(x.mean())
    if x.size < MIN_SAMPLES:
        return Interval(m, over=over, n=x.size, why=_too_few(x.size, unit))
    if np.all(x == x[0]):
        return Interval(m, m, m, over, "exact", x.size)
    lo, hi, method = bootstrap((x,), _mean, key)
    return Interval(m, lo, hi, over, method, x.size)


def iqm(values: Sequence[float]) -> float:
    """Interquartile mean: the mean of the middle half (scipy.stats.trim_mean, 25 % cut)."""
    x = np.asarray(values, dtype=np.float64)
    return float(stats.trim_mean(x, IQM_CUT)) if x.size else math.nan


def _log_ratio(a, b, axis=-1):
    return np.log(np.mean(a, axis=axis) / np.mean(b, axis=axis))


def ratio_interval(
    a: Sequence[float], b: Sequence[float], over: str, key: tuple, unit: str = "seed"
) -> Interval:
    """mean(a) / mean(b) over paired samples (a[i] beside b[i]: the same training seed or the
    same evaluation run) and its interval, bootstrapped on the log scale so it stays > 0."""
    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if x.size == 0 or x.size != y.size:
        return Interval(math.nan, why="nothing paired")
    if np.any(x <= 0) or np.any(y <= 0):
        r = float(x.mean() / y.mean()) if y.mean() > 0 else math.nan
        return Interval(r, over=over, n=x.size, why="a value <= 0: no ratio interval")
    r = float(x.mean() / y.mean())
    if x.size < MIN_SAMPLES:
        return Interval(r, over=over, n=x.size, why=_too_few(x.size, f"paired {unit}"))
    if np.all(x / y == x[0] / y[0]):  # mean(c y*) / mean(y*) = c on every resample
        return Interval(r, r, r, over, "exact", x.size)
    lo, hi, method = bootstrap((x, y), _log_ratio, key, paired=True)
    return Interval(r, math.exp(lo), math.exp(hi), over, method, x.size)


@dataclass
class Group:
    """One method at one point: its cells' values (cells.csv) by training seed, and for a
    reference policy its one cell's values run by run (eval.json `per_run`)."""

    point: str
    method: str
    learner: bool
    seeds: dict[int, dict[str, float]]
    runs: dict[str, list[float]]

    def values(self, key: str) -> list[float]:
        return [float(v[key]) for _, v in sorted(self.seeds.items())]

    def interval(self, key: str) -> Interval:
        """The method's mean of `key` at its point and its interval (module docstring)."""
        name = (self.point, self.method, key)
        if self.learner:
            return mean_interval(self.values(key), "training seeds", name, "training seed")
        if key in self.runs:
            return mean_interval(self.runs[key], "evaluation runs", name, "evaluation run")
        x = self.values(key)  # no per-run values (the overhead): exact when it never varied
        if x and all(float(v.get(f"{key}_ci95", 1.0)) == 0.0 for v in self.seeds.values()):
            return Interval(x[0], x[0], x[0], "evaluation runs", "exact", 1)
        return Interval(x[0] if x else math.nan, why="no per-run values: no interval")


def compare(a: Group, b: Group, key: str) -> Interval:
    """mean a / mean b of `key` at one point, paired (module docstring)."""
    name = ("ratio", a.point, a.method, b.point, b.method, key)
    if a.learner or b.learner:
        if a.learner and b.learner:
            common = sorted(set(a.seeds) & set(b.seeds))
            x = [float(a.seeds[s][key]) for s in common]
            y = [float(b.seeds[s][key]) for s in common]
            over = "training seeds, paired"
        else:
            learner, ref = (a, b) if a.learner else (b, a)
            x = learner.values(key)
            y = [ref.values(key)[0]] * len(x) if ref.seeds else []
            if not a.learner:
                x, y = y, x
            over = f"{LABELS.get(learner.method, learner.method)}'s training seeds, same runs"
        return ratio_interval(x, y, over, name, "training seed")
    if key in a.runs and key in b.runs:
        return ratio_interval(a.runs[key], b.runs[key], "evaluation runs, paired", name, "run")
    x, y = a.values(key), b.values(key)
    return Interval(x[0] / y[0] if x and y and y[0] else math.nan, why="no per-run values")


LABELS = {"cmad": "CMAD-DDQN", "mad": "MAD-DDQN", "maddpg": "MADDPG", "random": "Random",
          "hover": "Hover", "spread": "Spread"}  # fmt: skip


def band(stack: np.ndarray, key: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean over axis 0 (training seeds) and its percentile-bootstrap band, column by column
    (the learning curves); with fewer than MIN_SAMPLES rows the band is the mean itself."""
    stack = np.asarray(stack, dtype=np.float64)
    m = stack.mean(axis=0)
    if stack.shape[0] < MIN_SAMPLES:
        return m, m.copy(), m.copy()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = stats.bootstrap(
            (stack,),
            _mean,
            axis=0,
            vectorized=True,
            n_resamples=2_000,
            confidence_level=LEVEL,
            method="percentile",
            rng=rng(*key),
        )
    lo, hi = (np.asarray(v, dtype=np.float64) for v in res.confidence_interval)
    return m, np.where(np.isfinite(lo), lo, m), np.where(np.isfinite(hi), hi, m)


def pct(r: float) -> str:
    return f"{100 * (r - 1):+.1f} %"


def gain_text(iv: Interval) -> str:
    """'+12.3 % (+5.0 to +20.1)' for a ratio interval; '(no interval)' when it has none (the
    verdict beside it says why)."""
    if not math.isfinite(iv.value):
        return "n/a"
    if not iv.has:
        return f"{pct(iv.value)} (no interval)"
    return f"{pct(iv.value)} ({100 * (iv.lo - 1):+.1f} to {100 * (iv.hi - 1):+.1f})"


def verdict(iv: Interval, paper_ratio: float | None = None) -> str:
    """The verdict on a claim 'A / B = paper_ratio (> 1)', or with no ratio 'A above B', from
    the interval of A / B (module docstring, RULE)."""
    side = iv.side(1.0)
    if not iv.has:
        return f"{NOT_SETTLED} ({iv.why})"
    if side == 0:
        return f"{NOT_SETTLED}: the interval includes no difference"
    if side < 0:
        return f"{CONTRADICTS}: the interval lies wholly on the other side of no difference"
    if paper_ratio is None:
        return CONSISTENT
    where = (
        "inside the interval"
        if iv.lo <= paper_ratio <= iv.hi
        else ("above the interval" if paper_ratio > iv.hi else "below the interval")
    )
    return f"{CONSISTENT}; the paper's {pct(paper_ratio)} is {where}"


def level_verdict(iv: Interval, low: float, high: float) -> str:
    """The verdict on a claim 'the level lies in [low, high]' from the level's interval."""
    if not iv.has:
        return f"{NOT_SETTLED} ({iv.why})"
    if iv.lo >= low and iv.hi <= high:
        return f"{CONSISTENT}; the interval lies inside the paper's range"
    if iv.hi < low or iv.lo > high:
        side = "below" if iv.hi < low else "above"
        return f"{CONTRADICTS}: the interval lies {side} the paper's range"
    return f"{NOT_SETTLED}: the interval overlaps the edge of the paper's range"
