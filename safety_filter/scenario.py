"""Sample counts and confidence statements of scenario optimisation for one decision variable.

Algorithm 1 of Lin & Bansal (ICRA 2023) estimates the level ``delta`` that separates learned values of
states that fail under the value-induced policy. Its last iteration is a scenario program with one
decision variable ``g`` (``min g  s.t.  g >= V(x, T)`` for every sampled failing ``x``), whose
samples are i.i.d. uniform on the level set that the iteration tested.

Statements implemented here (``eps`` = violation level, ``beta`` = confidence parameter):

* **Paper bound** (Theorem 1 of the paper, from Campi & Garatti's sufficient condition):
  ``N >= (2 / eps) * (ln(1 / beta) + 1)``; ``paper_sample_count(1e-3, 1e-16) == 75683``.
* **Exact binomial tail** (Campi & Garatti 2008, "The exact feasibility of randomized solutions of
  uncertain convex programs", Thm 1): for a convex scenario program with ``d`` decision variables,
  ``P^N{ violation probability > eps } <= sum_{i=0}^{d-1} C(N, i) eps^i (1 - eps)^(N - i)``.
  With ``d = 1`` this is ``(1 - eps)^N``; an iteration that sees **no** failure among ``N``
  i.i.d. samples of a level set whose failure fraction exceeds ``eps`` has probability at most
  ``(1 - eps)^N``.
* **k violations** (sampling-and-discarding, Campi & Garatti 2011, "A sampling-and-discarding
  approach to chance-constrained optimization: feasibility and optimality", Thm 2.1):
  removing ``k`` sampled constraints gives ``P^N{ V > eps } <= C(k + d - 1, k) *
  sum_{i=0}^{k+d-1} C(N, i) eps^i (1 - eps)^(N - i)``; for ``d = 1`` the prefactor is 1 and the
  bound is the binomial CDF ``P[Binomial(N, eps) <= k]``. For one variable this is also the
  elementary order-statistics fact: the probability that a set of failure fraction ``> eps``
  shows at most ``k`` failures in ``N`` i.i.d. draws is at most ``P[Bin(N, eps) <= k]``.

**Sequential use.** Algorithm 1 may stop at any of its ``M`` iterations, each with a level decided
by the earlier ones; the event "stopped at a level whose failure fraction exceeds eps" is a union of
``M`` events, each of probability at most the per-iteration tail (conditionally on the level). So
the run's confidence parameter is at most ``M * tail(N, eps, k)`` and the sample counts below
accept ``iterations = M`` to size ``N`` for that union bound. With the paper's ``N`` the tail is
``<= exp(-eps N) <= beta^2 e^-2`` and the factor ``M`` is immaterial; with the exact ``N`` it is
included explicitly.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "binomial_cdf",
    "clopper_pearson_upper",
    "exact_sample_count",
    "paper_sample_count",
    "run_confidence",
    "sample_count",
]


def _check_unit(name: str, value: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a real number, got {value!r}") from None
    if not (0.0 < v < 1.0) or math.isnan(v):
        raise ValueError(f"{name} must lie in the open interval (0, 1), got {value!r}")
    return v


def _check_k(k: int) -> int:
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 0:
        raise ValueError(f"robust k (failures allowed) must be an integer >= 0, got {k!r}")
    return int(k)


def paper_sample_count(epsilon: float, beta: float) -> int:
    """``ceil((2 / eps) (ln(1 / beta) + 1))``, the paper's Theorem 1 (75,683 for 1e-3, 1e-16)."""
    eps, b = _check_unit("epsilon", epsilon), _check_unit("beta", beta)
    return int(math.ceil((2.0 / eps) * (math.log(1.0 / b) + 1.0) - 1e-9))


def binomial_cdf(k: int, n: int, p: float) -> float:
    """``P[Binomial(n, p) <= k] = sum_{i=0}^{k} C(n, i) p^i (1 - p)^(n - i)`` (log-space sum)."""
    k, n = int(k), int(n)
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    if k < 0:
        return 0.0
    if k >= n:
        return 1.0
    if p <= 0.0:
        return 1.0
    if p >= 1.0:
        return 0.0
    i = np.arange(k + 1, dtype=np.float64)
    lg = np.array([math.lgamma(v) for v in range(1, k + 2)])  # lgamma(i + 1)
    lg_rest = np.array([math.lgamma(n - v + 1) for v in range(k + 1)])  # lgamma(n - i + 1)
    logs = (math.lgamma(n + 1) - lg - lg_rest + i * math.log(p) + (n - i) * math.log1p(-p))
    m = float(logs.max())
    return float(min(1.0, math.exp(m) * np.exp(logs - m).sum()))


def run_confidence(n: int, epsilon: float, k: int = 0, iterations: int = 1) -> float:
    """Upper bound on the probability that a run certifies a level whose failure fraction exceeds
    ``epsilon``: ``iterations * P[Bin(n, epsilon) <= k]`` (see the module docstring)."""
    return min(1.0, iterations * binomial_cdf(k, n, epsilon))


def exact_sample_count(epsilon: float, beta: float, k: int = 0, iterations: int = 1) -> int:
    """Smallest ``N`` with ``iterations * P[Bin(N, eps) <= k] <= beta``.

    For ``k = 0, iterations = 1`` this is ``ceil(ln(beta) / ln(1 - eps))`` (36,823 for 1e-3, 1e-16,
    about half of the paper's 75,683).
    """
    eps, b = _check_unit("epsilon", epsilon), _check_unit("beta", beta)
    k = _check_k(k)
    if int(iterations) < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    target = b / int(iterations)
    if k == 0:
        n = int(math.ceil(math.log(target) / math.log1p(-eps)))
        while n > 1 and (1 - eps) ** (n - 1) <= target:
            n -= 1
        while (1 - eps) ** n > target:
            n += 1
        return n
    # the CDF falls monotonically in N: bracket, then bisect
    lo, hi = k + 1, max(k + 2, int(math.ceil((2.0 / eps) * (math.log(1.0 / target) + k + 1))))
    while binomial_cdf(k, hi, eps) > target:
        hi *= 2
    while lo < hi:
        mid = (lo + hi) // 2
        if binomial_cdf(k, mid, eps) <= target:
            hi = mid
        else:
            lo = mid + 1
    return lo


def sample_count(epsilon: float, beta: float, method: str = "paper", k: int = 0,
                 iterations: int = 1) -> int:
    """``N`` for ``method`` ``"paper"`` (Theorem 1; needs ``k = 0``) or ``"exact"`` (binomial tail
    with ``k`` allowed failures and a union bound over ``iterations``).

    The paper's count is returned only if it also satisfies the exact statement for ``iterations``
    (it always does for any practical ``M``); otherwise a ``ValueError`` says so.
    """
    if method == "paper":
        if _check_k(k) != 0:
            raise ValueError("the paper's bound is for k = 0 failures; use method='exact' for k > 0")
        n = paper_sample_count(epsilon, beta)
        if run_confidence(n, epsilon, 0, iterations) > beta:
            raise ValueError(f"paper N={n} does not cover {iterations} iterations at beta={beta}")
        return n
    if method == "exact":
        return exact_sample_count(epsilon, beta, k, iterations)
    raise ValueError(f"unknown sample-count method {method!r}; use 'paper' or 'exact'")


def clopper_pearson_upper(failures: int, n: int, alpha: float) -> float:
    """One-sided Clopper-Pearson upper bound on a binomial rate at confidence ``1 - alpha``.

    The ``p`` with ``P[Bin(n, p) <= failures] = alpha`` (1 when ``failures == n``), i.e. the
    ``1 - alpha`` quantile of ``Beta(failures + 1, n - failures)``.
    """
    a = _check_unit("alpha", alpha)
    failures, n = int(failures), int(n)
    if n <= 0 or not (0 <= failures <= n):
        raise ValueError(f"need 0 <= failures <= n and n > 0, got failures={failures}, n={n}")
    if failures == n:
        return 1.0
    try:
        from scipy.stats import beta as beta_dist  # noqa: PLC0415

        return float(beta_dist.ppf(1.0 - a, failures + 1, n - failures))
    except ImportError:  # pragma: no cover - scipy present in dev
        lo, hi = 0.0, 1.0
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            if binomial_cdf(failures, n, mid) > a:
                lo = mid
            else:
                hi = mid
        return hi
