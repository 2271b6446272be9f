"""The interval estimates and the AUROC every report uses: plain numbers in, plain numbers out.

The paired interval is Newcombe's hybrid score interval for the difference of paired proportions (method 10 of
Newcombe, R. G. (1998), "Improved confidence intervals for the difference between binomial proportions based on
paired data", Statistics in Medicine 17, 2635-2650; as given in Fagerland, Lydersen & Laake (2017), "Statistical
Analysis of Contingency Tables", ch. 8, "Newcombe square-and-add"): Wilson score intervals for the two marginal rates
combined with the estimated correlation φ of the pair. Paired outcomes are correlated (both runs faced the same
initial scene), so an interval for independent samples would be too wide.

The AUROC estimate is scikit-learn's ``roc_auc_score``. Its bootstrap resamples the positives and the negatives
separately (stratified, so every resample has both classes) and evaluates each resample's AUROC as the Mann–Whitney
U statistic / (n_positive·n_negative) (scipy, vectorised; the same number ``roc_auc_score`` gives, ties counting ½).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.stats import mannwhitneyu
from sklearn.metrics import roc_auc_score

Z_95 = 1.959963984540054  # the standard normal's 97.5 % quantile


def wilson_interval(successes: int, n: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson's score interval for a binomial proportion (no continuity correction)."""
    if n == 0:
        return math.nan, math.nan
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    # exact at the edges: rounding would otherwise put the bound a hair inside the rate (a negative error bar)
    lower = 0.0 if successes == 0 else max(0.0, min(p, centre - half))
    upper = 1.0 if successes == n else min(1.0, max(p, centre + half))
    return lower, upper


def paired_difference_interval(a: int, b: int, c: int, d: int, z: float = Z_95) -> tuple[float, float, float]:
    """Newcombe's (1998, method 10) interval for p1 − p2 from a paired 2×2 table; returns (estimate, lower, upper).

    a: both succeed, b: only the first succeeds, c: only the second succeeds, d: both fail; p1 = (a+b)/n and
    p2 = (a+c)/n. φ is the phi coefficient of the table with Newcombe's adjustment (ad − bc reduced by n/2 when it
    exceeds n/2, zero in between, unchanged when negative; zero when a margin is empty).
    """
    n = a + b + c + d
    if n == 0:
        return math.nan, math.nan, math.nan
    p1, p2 = (a + b) / n, (a + c) / n
    l1, u1 = wilson_interval(a + b, n, z)
    l2, u2 = wilson_interval(a + c, n, z)
    margins = (a + b) * (c + d) * (a + c) * (b + d)
    phi = 0.0
    if margins:
        cross = a * d - b * c
        adjusted = cross - n / 2 if cross > n / 2 else (0.0 if cross >= 0 else cross)
        phi = adjusted / math.sqrt(margins)
    estimate = p1 - p2
    lower = estimate - math.sqrt(max(0.0, (p1 - l1) ** 2 + (u2 - p2) ** 2 - 2 * phi * (p1 - l1) * (u2 - p2)))
    upper = estimate + math.sqrt(max(0.0, (p2 - l2) ** 2 + (u1 - p1) ** 2 - 2 * phi * (p2 - l2) * (u1 - p1)))
    return estimate, max(-1.0, lower), min(1.0, upper)


def auroc(scores: np.ndarray, failed: np.ndarray) -> float:
    """AUROC of ``scores`` for predicting ``failed``; NaN when only one class is present."""
    failed = np.asarray(failed, dtype=bool)
    if failed.all() or not failed.any():
        return math.nan
    return float(roc_auc_score(failed, np.asarray(scores, dtype=float)))


def bootstrap_interval(scores: np.ndarray, failed: np.ndarray, resamples: int = 1000, seed: int = 0,
                       level: float = 0.95) -> tuple[float, float]:
    """Stratified bootstrap percentile interval of the AUROC (see the module docstring); NaNs for one class."""
    scores, failed = np.asarray(scores, dtype=float), np.asarray(failed, dtype=bool)
    positives, negatives = scores[failed], scores[~failed]
    if not len(positives) or not len(negatives):
        return math.nan, math.nan
    rng = np.random.default_rng(seed)
    drawn_positives = rng.choice(positives, size=(resamples, len(positives)))
    drawn_negatives = rng.choice(negatives, size=(resamples, len(negatives)))
    u_statistic = mannwhitneyu(drawn_positives, drawn_negatives, axis=1, method="asymptotic").statistic
    aurocs = u_statistic / (len(positives) * len(negatives))
    tail = 100 * (1 - level) / 2
    low, high = np.percentile(aurocs, [tail, 100 - tail])
    return float(low), float(high)
