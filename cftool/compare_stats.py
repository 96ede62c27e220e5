"""The statistics of ``cftool compare`` over seeds and over shared filters (pure numpy/scipy).

Seeds are the unit of replication of a training configuration; the evaluation filters are shared by
every seed (the same evaluation seed draws the same filters, :func:`cftool.evaluation.evaluation_seeds`),
so successes summed over seeds are not independent trials and a Wilson interval of them is too narrow.

* :func:`seed_mean_interval`: the mean of the per-seed success rates with a 95 % interval that is
  the envelope of a percentile bootstrap over seeds (the spread between training seeds) and of the
  mean of the seeds' own Wilson intervals (the sampling of the filters, which a bootstrap over
  seeds cannot see: three seeds at 100 % of 1000 filters are not known to be 100 % exactly).
* :func:`ratio_interval`: the ratio of two groups' median steps to a target with a percentile
  bootstrap over the seeds of both (each resampled on its own); a seed that never reached the
  target stands in with its last evaluated step, so the ratio and its interval stay bounds.
* :func:`mcnemar_exact`: McNemar's exact test of two policies evaluated on the same filters.

Every bootstrap draws from ``np.random.default_rng(BOOTSTRAP_SEED)``: the same input gives the same
interval.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

#: Seed of the bootstrap resampling (so the intervals are reproducible).
BOOTSTRAP_SEED = 0
BOOTSTRAP_RESAMPLES = 9999
CONFIDENCE = 0.95


def _resampled(values: np.ndarray, statistic, resamples: int, rng: np.random.Generator) -> np.ndarray:
    """``statistic(axis=1)`` of ``resamples`` bootstrap resamples of ``values`` (each row a draw with
    replacement, sorted so that equal multisets give bit-equal statistics)."""
    index = np.sort(rng.integers(0, values.size, size=(resamples, values.size)), axis=1)
    return statistic(values[index], axis=1)


def _percentiles(samples: np.ndarray, confidence: float) -> tuple[float, float]:
    alpha = (1.0 - confidence) / 2
    low, high = np.quantile(samples, [alpha, 1.0 - alpha])
    return float(low), float(high)


def bootstrap_mean(
    values: Sequence[float], confidence: float = CONFIDENCE, resamples: int = BOOTSTRAP_RESAMPLES
) -> tuple[float, float, float]:
    """(mean, low, high): the mean of ``values`` (one per seed) and its percentile-bootstrap interval
    over them (fixed seed); one value, or values that all agree, give the mean itself. NaN for none."""
    x = np.asarray(values, dtype=float)
    if x.size == 0 or np.isnan(x).any():
        return float("nan"), float("nan"), float("nan")
    mean = float(x.mean())
    if np.all(x == x[0]):
        return mean, mean, mean
    samples = _resampled(x, np.mean, resamples, np.random.default_rng(BOOTSTRAP_SEED))
    low, high = _percentiles(samples, confidence)
    return mean, min(low, mean), max(high, mean)


def seed_mean_interval(
    successes: Sequence[int], n: Sequence[int], confidence: float = CONFIDENCE
) -> tuple[float, float, float]:
    """(mean rate, low, high) of seeds that tuned ``successes[i]`` of ``n[i]`` filters each.

    The mean is that of the per-seed rates (each seed weighs the same, whatever its filters). The
    interval is the envelope of :func:`bootstrap_mean` over the seeds and of the mean of the seeds'
    95 % Wilson intervals, so it is never narrower than either source of error: with one seed it is
    that seed's Wilson interval. NaN for no seeds."""
    from cftool.evaluation import wilson_interval

    k, m = np.asarray(successes, dtype=float), np.asarray(n, dtype=float)
    if k.size == 0 or (m <= 0).any():
        return float("nan"), float("nan"), float("nan")
    rates = k / m
    mean, low, high = bootstrap_mean(rates, confidence)
    bounds = np.array([wilson_interval(int(a), int(b), confidence) for a, b in zip(k, m)])
    return mean, min(low, float(bounds[:, 0].mean())), max(high, float(bounds[:, 1].mean()))


# --- ratios of steps to a target -----------------------------------------------------------------


@dataclass(frozen=True)
class RatioEstimate:
    """The reference's median steps to a target over a group's, with its bootstrap interval.

    ``kind``: ``exact`` (every seed of both reached it), ``lower`` (some reference seed did not: the
    ratio and the interval's lower end are lower bounds, the interval is open above, ``high`` = inf),
    ``upper`` (some seed of the group did not: upper bounds, ``low`` = 0), ``""`` (both, or a value
    missing: nothing is known, all NaN)."""

    ratio: float
    kind: str
    low: float
    high: float


def _censored(steps: Sequence[float], last_steps: Sequence[float]) -> tuple[np.ndarray, bool]:
    """Each seed's steps, its last evaluated step where it never reached the target (NaN steps), and
    whether every seed reached it."""
    s, last = np.asarray(steps, dtype=float), np.asarray(last_steps, dtype=float)
    reached = ~np.isnan(s)
    return np.where(reached, s, last), bool(reached.all())


def ratio_interval(
    reference_steps: Sequence[float],
    reference_last: Sequence[float],
    steps: Sequence[float],
    last: Sequence[float],
    confidence: float = CONFIDENCE,
    resamples: int = BOOTSTRAP_RESAMPLES,
) -> RatioEstimate:
    """The ratio of medians ``median(reference) / median(group)`` of per-seed steps to a target (NaN
    where a seed never reached it, then its last evaluated step ``*_last`` stands in) and a
    percentile-bootstrap interval over seeds, each group resampled on its own (fixed seed).

    A median never falls when a value rises, so a reference seed counted at its last step (it needs
    more) makes every resampled ratio a lower bound of the true one, and their quantiles lower bounds
    of the true quantiles: the interval is [low, ∞). Censored seeds of the group give upper bounds
    likewise, [0, high]; censored seeds on both sides leave the ratio unknown."""
    nan = float("nan")
    ref, ref_exact = _censored(reference_steps, reference_last)
    grp, exact = _censored(steps, last)
    if ref.size == 0 or grp.size == 0 or np.isnan(ref).any() or np.isnan(grp).any() or not (ref_exact or exact):
        return RatioEstimate(nan, "", nan, nan)
    top, bottom = float(np.median(ref)), float(np.median(grp))
    if top <= 0 or bottom <= 0:
        return RatioEstimate(nan, "", nan, nan)
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    numerator = _resampled(ref, np.median, resamples, rng)
    denominator = _resampled(grp, np.median, resamples, rng)
    with np.errstate(divide="ignore"):
        low, high = _percentiles(numerator / denominator, confidence)
    ratio = top / bottom
    low, high = min(low, ratio), max(high, ratio)
    if ref_exact and exact:
        return RatioEstimate(ratio, "exact", low, high)
    if exact:  # the reference only has bounds
        return RatioEstimate(ratio, "lower", low, math.inf)
    return RatioEstimate(ratio, "upper", 0.0, high)


def format_ratio_interval(estimate: RatioEstimate) -> str:
    """``5.00× [2.00, 6.00]``; a lower bound ``≥ 4.28× [3.33, ∞)`` and an upper bound ``≤ 2.34× [0, 2.67]``
    with bounds rounded away from overstating (down for lower ends, up for upper ends); ``–`` if none."""
    if not estimate.kind or math.isnan(estimate.ratio):
        return "–"

    def down(x: float) -> str:
        return f"{math.floor(x * 100 + 1e-9) / 100:.2f}"

    def up(x: float) -> str:
        return f"{math.ceil(x * 100 - 1e-9) / 100:.2f}"

    if estimate.kind == "lower":
        return f"≥ {down(estimate.ratio)}× [{down(estimate.low)}, ∞)"
    if estimate.kind == "upper":
        return f"≤ {up(estimate.ratio)}× [0, {up(estimate.high)}]"
    return f"{estimate.ratio:.2f}× [{estimate.low:.2f}, {estimate.high:.2f}]"


# --- paired comparisons on the same filters ------------------------------------------------------


@dataclass(frozen=True)
class McNemar:
    """Two policies on the same ``n`` filters: successes of each, the concordant and discordant
    counts, and the two-sided exact p-value of McNemar's test (the binomial test of ``only_a`` in
    ``only_a + only_b`` discordant filters at p = 1/2; 1 when there are none)."""

    n: int
    a_successes: int
    b_successes: int
    both: int
    only_a: int
    only_b: int
    neither: int
    p_value: float


def mcnemar_exact(a: Sequence[bool], b: Sequence[bool]) -> McNemar:
    """McNemar's exact test of per-filter successes ``a`` and ``b`` (bool, the same filters in the
    same order). Raises ValueError for vectors of different lengths."""
    from scipy.stats import binomtest

    x, y = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"paired outcomes need two vectors of one length, not {x.shape} and {y.shape}")
    only_a, only_b = int((x & ~y).sum()), int((~x & y).sum())
    discordant = only_a + only_b
    p = float(binomtest(only_a, discordant, 0.5).pvalue) if discordant else 1.0
    return McNemar(
        n=int(x.size),
        a_successes=int(x.sum()),
        b_successes=int(y.sum()),
        both=int((x & y).sum()),
        only_a=only_a,
        only_b=only_b,
        neither=int((~x & ~y).sum()),
        p_value=min(1.0, p),
    )
