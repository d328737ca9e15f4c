r"""Statistics a sweep reduces online: binomial intervals, histogram quantiles, and the two
sensitivity measures (mutual information of binned parameters, logistic regression).

All of them are mergeable or computed from bounded state, so a sweep of any size keeps
O(1) memory in the number of samples.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import expit, ndtri

__all__ = ["wilson", "LogHistogram", "mutual_information_bits", "logistic_regression"]


def wilson(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    r"""Wilson score interval of a binomial proportion ``k / n`` (95 % by default),
    :math:`\frac{\hat p + z^2/2n \pm z\sqrt{\hat p(1-\hat p)/n + z^2/4n^2}}{1 + z^2/n}`, from
    ``scipy.stats.binomtest(k, n).proportion_ci(method="wilson")``; ``(0, 1)`` when ``n = 0``.
    SciPy's operations (``scipy.stats._binomtest._binom_wilson_conf_int``, Newcombe 1998)
    written out, so the same bits (a test compares), without importing ``scipy.stats``
    into every sweep (its import costs more than the sweep's summary).
    """
    if n <= 0:
        return (0.0, 1.0)
    k, n = int(k), int(n)
    if not 0 <= k <= n:
        raise ValueError(f"wilson: k must be in [0, n] = [0, {n}], got {k}")
    if not 0 < confidence < 1:
        raise ValueError(f"wilson: confidence must be in (0, 1), got {confidence}")
    p = k / n
    z = ndtri(0.5 + 0.5 * confidence)
    denom = 2 * (n + z**2)
    center = (2 * n * p + z**2) / denom
    delta = z / denom * np.sqrt(4 * n * p * (1 - p) + z**2)
    return (0.0 if k == 0 else float(center - delta), 1.0 if k == n else float(center + delta))


class LogHistogram:
    """Online histogram of non-negative values with log-spaced bins, for quantiles.

    Bins: ``[0]`` holds zeros (and values below ``lo``), then ``per_decade`` bins a decade
    from ``lo`` to ``hi``, then one bin for ``+inf`` (and values above ``hi``). A quantile
    is reported as the geometric centre of the bin that holds it, so its relative error is
    at most ``10**(1/(2 per_decade)) - 1`` (0.29 % at the default 400 per decade) for
    values in ``[lo, hi]``; exact zeros and infinities are reported exactly. NaNs (and
    negatives) are counted apart and left out.
    """

    def __init__(self, lo: float = 1e-9, hi: float = 1e9, per_decade: int = 400):
        self.lo, self.hi = lo, hi
        self.edges = np.logspace(math.log10(lo), math.log10(hi), int(round(math.log10(hi / lo) * per_decade)) + 1)
        self.counts = np.zeros(len(self.edges) + 1, np.int64)  # [zero/below, bins..., inf/above]
        self.n_nan = 0
        self.vmin, self.vmax = math.inf, -math.inf

    def add(self, v) -> None:
        v = np.asarray(v, np.float64).ravel()
        bad = ~(v >= 0)
        self.n_nan += int(bad.sum())
        v = v[~bad]
        if not v.size:
            return
        self.vmin, self.vmax = min(self.vmin, float(v.min())), max(self.vmax, float(v.max()))
        idx = np.searchsorted(self.edges, v, side="right")  # 0: below lo, len(edges): >= hi
        np.add.at(self.counts, idx, 1)

    @property
    def n(self) -> int:
        return int(self.counts.sum())

    def quantile(self, q: float) -> float:
        """The ``q`` quantile (inverted CDF), NaN when empty."""
        n = self.n
        if n == 0:
            return math.nan
        rank = max(1, math.ceil(q * n))  # the rank-th smallest value
        i = int(np.searchsorted(np.cumsum(self.counts), rank))
        if i == 0:
            return 0.0 if self.vmin <= 0.0 else self.vmin
        if i == len(self.counts) - 1:
            return self.vmax  # inf, or above hi
        val = math.sqrt(self.edges[i - 1] * self.edges[i])
        return min(max(val, self.vmin), self.vmax)


def mutual_information_bits(n_bin, k_bin) -> float:
    r"""Mutual information [bits] between success and a binned parameter:
    :math:`I = H(S) - \sum_b p_b H(S \mid b)`, from ``n_bin`` samples and ``k_bin``
    successes per bin (plug-in estimate; its upward bias is about
    ``(B - 1) / (2 N \ln 2)`` bits for B bins and N samples)."""
    n_bin = np.asarray(n_bin, np.float64)
    k_bin = np.asarray(k_bin, np.float64)
    n = n_bin.sum()
    if n == 0:
        return 0.0

    def h(p):
        p = np.clip(p, 0.0, 1.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -(p * np.log2(p) + (1 - p) * np.log2(1 - p))
        return np.nan_to_num(t)

    p_all = k_bin.sum() / n
    with np.errstate(divide="ignore", invalid="ignore"):
        p_b = np.where(n_bin > 0, k_bin / np.maximum(n_bin, 1), 0.0)
    return float(max(0.0, h(p_all) - np.sum(n_bin / n * h(p_b))))


def logistic_regression(x, y, *, l2: float = 1.0, iters: int = 100) -> tuple[np.ndarray, float] | None:
    r"""L2-penalized logistic regression ``P(y = 1) = sigmoid(b + x w)``: the zero of the
    gradient :math:`A^T(\sigma(A \beta) - y) + l_2 (0, w)` of the penalized negative
    log-likelihood, :math:`A = [1, x]`, :math:`\beta = (b, w)`, by ``scipy.optimize.root``
    (Levenberg-Marquardt with the exact Hessian as the Jacobian, at most ``iters`` steps).

    ``x``: (n, d) standardized features, ``y``: (n,) 0/1. The penalty ``l2 |w|^2 / 2``
    (not on ``b``) keeps the fit finite under separation. Returns ``(w, b)``, or None when
    ``y`` holds one class only.
    """
    # root, not minimize: a minimizer compares cost values of size n and stops a few digits
    # short of the optimum (measured: gradient 1e-8 with trust-exact vs 1e-13 here)
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    if y.size == 0 or y.min() == y.max():
        return None
    a = np.hstack([np.ones((len(x), 1)), x])
    pen = np.full(a.shape[1], l2)
    pen[0] = 0.0

    def hess(beta):
        p = expit(a @ beta)
        return (a * (p * (1 - p))[:, None]).T @ a + np.diag(pen + 1e-12)

    beta0 = np.zeros(a.shape[1])
    beta0[0] = math.log(y.mean() / (1 - y.mean()))
    from scipy.optimize import root  # here: the sweep's import stays light until a fit

    beta = root(lambda v: a.T @ (expit(a @ v) - y) + pen * v, beta0, jac=hess, method="lm",
                options={"xtol": 1e-14, "maxiter": iters}).x  # fmt: skip
    return beta[1:], float(beta[0])
