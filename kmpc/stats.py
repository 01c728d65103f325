"""The statistics of the study, written once: the estimators, the intervals, the resampling and the verdict rules.

* *Estimators.* A reduction: how far the median (:func:`median_reduction_pct`) or the min-max band
  (:func:`band_reduction_pct`) of a scheme's per-run values lies below a baseline's ("Equal's median MSE 18 % below
  the single models'"). Over seeds, a number is summarised by a statistic of :data:`STATISTICS` (the median, the
  mean, or the interquartile mean, :func:`iqm`).
* *Intervals.* A share of runs ("Different beats Equal in 60 % of the runs") is a binomial count: ours gets a Wilson
  interval (:func:`wilson_interval`), the paper's a two-sided binomial test against a coin flip
  (:func:`binomial_two_sided_p`). Any other number gets the 95 % percentile interval of its resamples
  (:func:`percentile_interval`); the paper gives no per-run values, so its own noise cannot be computed.
* *Resampling.* One seed's runs drawn with replacement (:func:`bootstrap_reduction`; :func:`resampled_reduction` and
  :func:`resampled_share` compute a reduction or a share for every row of drawn runs at once, bit for bit numpy's),
  and seeds drawn with replacement, each with its runs resampled too (:func:`stratified`, a stratified bootstrap as
  rliable's).
* *Verdict rules.* A number's interval against the paper's value and no effect (:func:`interval_verdict`), a yes/no
  claim by the share of seeds where it holds (:func:`yes_no_verdict`); :func:`share_deciding` and
  :func:`wilson_deciding` say how often a study of a given size would tell two values apart.

:mod:`kmpc.study.verdicts` applies them to the paper's claims, over the seeds' results.
"""
from __future__ import annotations

from math import comb, exp, lgamma, log

import numpy as np

# ---------------- estimators ----------------


def median_reduction_pct(values, baseline):
    """How far the median of ``values`` lies below the median of ``baseline`` (every value of it pooled), in % of the
    latter (positive: lower; 0: the same; negative: higher)."""
    return float(100 * (1 - np.median(values) / np.median(baseline)))


def reduction_pct(singles, ensemble):
    """:func:`median_reduction_pct` of ``ensemble (n,)`` below ``singles (L, n)`` pooled (:func:`bootstrap_reduction`'s
    arguments)."""
    return median_reduction_pct(ensemble, singles)


def band(values):
    """The min-max band of per-run values ``(n,)``: ``max - min`` (F3's spread)."""
    v = np.asarray(values, float)
    return float(v.max() - v.min())


def band_reduction_pct(values, baseline):
    """How much narrower the min-max band (:func:`band`) of ``values`` is than that of ``baseline``, in % of the
    latter (positive: narrower; 0: the same; negative: wider)."""
    return float(100 * (1 - band(values) / band(baseline)))


def iqm(x, axis=-1):
    """The interquartile mean along ``axis`` (rliable's IQM, ``scipy.stats.trim_mean(x, 0.25)``): the mean of the
    values left when the ``int(n / 4)`` lowest and as many highest of the ``n`` are cut."""
    x = np.moveaxis(np.asarray(x, float), axis, -1)
    n = x.shape[-1]
    k = int(0.25 * n)
    return np.mean(np.partition(x, (k, n - k - 1), axis=-1)[..., k:n - k], axis=-1)


STATISTICS = {"median": np.median, "mean": np.mean, "IQM": iqm}  # each f(x, axis): a number over seeds

# ---------------- intervals ----------------


def binomial_two_sided_p(k, n, p0=0.5):
    """Exact two-sided binomial test of ``k`` successes in ``n`` trials against ``p0``."""
    pk = [comb(n, i) * p0 ** i * (1 - p0) ** (n - i) for i in range(n + 1)]
    return float(min(1.0, sum(q for q in pk if q <= pk[k] * (1 + 1e-12))))


def wilson_interval(k, n, z=1.96):
    """The 95 % Wilson score interval of the share ``k / n``, in %."""
    if n == 0:
        return float("nan"), float("nan")
    ph = k / n
    centre = (ph + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(ph * (1 - ph) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    # within [0, 100] in exact arithmetic; clipped against rounding (0/n gave -1e-15)
    return max(0.0, 100 * (centre - half)), min(100.0, 100 * (centre + half))


def percentile_interval(resamples):
    """The 95 % percentile interval ``(lo, hi)`` of a number's resamples ``(B,)``."""
    lo, hi = (float(q) for q in np.percentile(resamples, [2.5, 97.5]))
    return lo, hi

# ---------------- resampling ----------------


def pooled_median(x, J):
    """``np.median(x[:, j])`` (the values of runs ``j`` of every row of ``x (L, n)`` pooled) for every row ``j`` of
    ``J (B, n)``, bit for bit, without forming them: the median of ``x``'s values sorted once, each counted as often
    as its run is drawn."""
    L, n = x.shape
    flat = x.T.ravel()                                   # run i, row l at i L + l
    order = np.argsort(flat, kind="stable")
    drawn = np.bincount((J + n * np.arange(len(J))[:, None]).ravel(), minlength=J.size).reshape(J.shape)
    below = np.cumsum(drawn[:, order // L], axis=1)      # how many drawn values up to each sorted one
    middle = [(L * n - 1) // 2, L * n // 2]              # the middle ranks (one, for an odd count)
    lo, hi = ((below <= k).sum(axis=1) for k in middle)
    return (flat[order][lo] + flat[order][hi]) / 2


def pooled_band(x, J):
    """The min-max band of ``x[:, j]`` pooled for every row ``j`` of ``J (B, n)``."""
    return x.max(axis=0)[J].max(axis=1) - x.min(axis=0)[J].min(axis=1)


MEASURES = {"median": pooled_median, "band": pooled_band}  # what a reduction compares


def resampled_reduction(values, baseline, J, measure="median"):
    """``(B,)``: the reduction of ``values (n,)`` below ``baseline (L, n)`` pooled (:func:`median_reduction_pct`, or
    with ``measure='band'`` :func:`band_reduction_pct`), on the runs of every row of ``J (B, n)``."""
    m = MEASURES[measure]
    return 100 * (1 - m(values[None], J) / m(baseline, J))


def resampled_share(values, other, J):
    """``(B,)``: the share of runs, in %, where ``values (n,)`` lies below ``other (n,)``, on the runs of every row of
    ``J (B, n)``."""
    return 100 * np.mean(values[J] < other[J], axis=1)


def bootstrap_reduction(singles, ensemble, n_boot=2000, seed=0):
    """95 % bootstrap interval of :func:`reduction_pct`, resampling test runs (columns) with replacement."""
    singles, ensemble = np.asarray(singles, float), np.asarray(ensemble, float)
    n = ensemble.size
    idx = np.random.default_rng(seed).integers(0, n, (n_boot, n))
    return percentile_interval(resampled_reduction(ensemble, singles, idx))


def stratified(r, values, draws, shape):
    """``shape`` seeds drawn with replacement (by the generator ``r``) from the seeds' numbers ``values (S,)``: each
    drawn seed's number or, given ``draws (S, B)`` (each seed's number on its runs resampled ``B`` times), one of its
    resampled numbers drawn independently for every draw (a stratified bootstrap)."""
    pick = r.integers(0, len(values), shape)
    return values[pick] if draws is None else draws[pick, r.integers(0, draws.shape[1], shape)]

# ---------------- verdict rules ----------------


NO_EFFECT = {"reduction": 0.0, "share": 50.0, "lower": 0.0}  # Z: the value of no effect of each kind of number


def interval_verdict(kind, paper, lo, hi):
    """The verdict of a number of ``kind`` whose 95 % interval ``I`` is ``[lo, hi]``, with ``Z`` the value of no
    effect (:data:`NO_EFFECT`) and ``P`` the paper's value ``paper``:

    * *agrees*: ``P`` in ``I``, ``Z`` not;
    * *agrees in direction*: neither in ``I``, and ``I`` on ``P``'s side of ``Z`` (the paper's size excluded);
    * *inconclusive*: both ``P`` and ``Z`` in ``I``;
    * *disagrees*: ``Z`` in ``I`` and ``P`` not (no effect found, the paper's size excluded), or ``I`` on the
      other side of ``Z`` (the opposite effect).

    A number the paper gives without a size (kind ``'lower'``, ``P`` "above 0"): it agrees when ``I`` lies above 0,
    disagrees (the opposite effect) when below, and is inconclusive when it holds 0."""
    zero = NO_EFFECT[kind]
    if kind == "lower":
        return "agrees" if lo > zero else "disagrees (the opposite effect)" if hi < zero else "inconclusive"
    has_p, has_z = lo <= paper <= hi, lo <= zero <= hi
    if has_p:
        return "inconclusive" if has_z else "agrees"
    if has_z:
        return "disagrees (no effect found)"
    return "agrees in direction" if (lo > zero) == (paper > zero) else "disagrees (the opposite effect)"


def yes_no_verdict(held, n):
    """``(verdict, (lo, hi))`` of a yes/no claim that holds in ``held`` of ``n`` seeds: the Wilson interval of that
    share; it agrees when the interval lies above 50 %, disagrees when below, and is inconclusive otherwise."""
    lo, hi = wilson_interval(held, n)
    return ("agrees" if lo > 50 else "disagrees" if hi < 50 else "inconclusive"), (lo, hi)


def share_deciding(estimates, wrong, above):
    """The share of simulated studies (their estimates ``(S,)``) whose 95 % interval leaves out ``wrong`` on the side
    ``above`` (the interval above ``wrong``) or below it. A study's interval is its estimate plus the 2.5 and 97.5 %
    quantiles of all the studies' estimates about their median (the spread of a study of that size)."""
    estimates = np.asarray(estimates, float)
    lo, hi = np.percentile(estimates, [2.5, 97.5]) - np.median(estimates)
    return float(np.mean(estimates + lo > wrong) if above else np.mean(estimates + hi < wrong))


def wilson_deciding(p, n):
    """The chance that ``n`` trials, each a success with chance ``p``, give a Wilson interval (:func:`wilson_interval`)
    that leaves out 50 % on ``p``'s side (0 where ``p`` is 50 %)."""
    if p == 0.5:
        return 0.0
    total = 0.0
    for k in range(n + 1):
        lo, hi = wilson_interval(k, n)
        if (lo > 50) if p > 0.5 else (hi < 50):
            total += _binomial_pmf(k, n, p)
    return min(1.0, total)


def _binomial_pmf(k, n, p):
    if p in (0.0, 1.0):
        return float(k == n * p)
    return exp(lgamma(n + 1) - lgamma(k + 1) - lgamma(n - k + 1) + k * log(p) + (n - k) * log(1 - p))
