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
from dataclasses import asdict, dataclass

import numpy as np

__all__ = [
    "binomial_cdf",
    "ConfirmPlan",
    "clopper_pearson_upper",
    "confirm_plan",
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


#: share of the pilot method's error budget spent on the volume statement (see :func:`confirm_plan`)
VOLUME_SHARE = 0.1


@dataclass(frozen=True)
class ConfirmPlan:
    """Sizes of the pilot method's confirming test (:func:`confirm_plan`).

    Attributes:
        n: samples of each confirming test.
        epsilon: the requested violation level ``eps``.
        confirm_epsilon: ``eps_c = eps (1 - slack)``, the level the scenario statement is made at.
        slack: ``eta``, the largest fraction of the tested set allowed between the tested level
            and delta-hat (by volume).
        max_between: ``c_max``, the most confirming samples allowed in that band.
        robust_k: failures discarded by the scenario solution.
        tests: ``M``, the confirming tests counted in the union bound.
        bound: ``M (P[Bin(n, eps_c) <= k] + P[Bin(n, eta) <= c_max - 1])``, at most beta.
    """

    n: int
    epsilon: float
    confirm_epsilon: float
    slack: float
    max_between: int
    robust_k: int
    tests: int
    bound: float

    def to_dict(self) -> dict:
        return asdict(self)


def _max_between(n: int, slack: float, budget: float) -> int:
    """Largest ``c`` with ``P[Bin(n, slack) <= c - 1] <= budget`` (0 when even ``c = 1`` fails)."""
    if slack <= 0.0 or binomial_cdf(0, n, slack) > budget:
        return 0
    lo, hi = 1, n  # cdf(lo - 1) <= budget
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if binomial_cdf(mid - 1, n, slack) <= budget:
            lo = mid
        else:
            hi = mid - 1
    return lo


def confirm_plan(epsilon: float, beta: float, k: int = 0, tests: int = 1, slack: float = 0.01,
                 n: int | None = None) -> ConfirmPlan:
    """Sample size and acceptance rule of the pilot method's confirming test.

    A confirming test draws ``n`` i.i.d. states uniform on the tested set ``S_L = {V > L}``
    (avoid). Its scenario solution ``g`` is ``L`` if it saw at most ``k`` failures, else the
    ``(k+1)``-th largest failing value. Two statements about these samples:

    * (scenario, one decision variable, ``k`` discarded) the failing fraction of ``S_L`` above
      ``g``, ``P_{S_L}(fails, V > g)``, exceeds ``eps_c`` with probability at most
      ``P[Bin(n, eps_c) <= k]``;
    * (order statistics) if at most ``c_max`` samples lie in ``{L < V <= g}``, the volume of that
      band exceeds ``eta vol(S_L)`` with probability at most ``P[Bin(n, eta) <= c_max - 1]``
      (``g`` is then a sample value with fewer than ``c_max`` samples below it, so the ``eta``
      quantile of ``V`` on ``S_L`` holds at most ``c_max - 1`` samples).

    Outside both events the failing fraction of ``{V > g}`` is at most
    ``eps_c / (1 - eta) = eps``. A test is accepted (the run certifies ``delta_hat = g``) iff at
    most ``c_max`` of its samples lie in ``{L < V <= g}`` (none when it saw at most ``k``
    failures). With a union bound over the ``M = tests`` confirming tests a run may make, the
    run's error probability is ``M (P[Bin(n, eps_c) <= k] + P[Bin(n, eta) <= c_max - 1])``;
    ``n`` is the smallest with ``M P[Bin(n, eps_c) <= k] <= (1 - VOLUME_SHARE) beta`` and
    ``c_max`` the largest that keeps the total at most ``beta``. ``slack = 0`` is the plain
    zero-failure confirmation (``eps_c = eps``, ``c_max = 0``, all of beta on the first term);
    a slack whose ``c_max`` would be 0 (too few samples for the volume statement, as at loose
    settings) falls back to it. A given ``n`` is checked instead of sized.
    """
    eps, b = _check_unit("epsilon", epsilon), _check_unit("beta", beta)
    k = _check_k(k)
    if isinstance(tests, bool) or int(tests) < 1:
        raise ValueError(f"tests must be >= 1, got {tests}")
    m = int(tests)
    eta = float(slack)
    if not (0.0 <= eta < 1.0) or math.isnan(eta):
        raise ValueError(f"slack must lie in [0, 1), got {slack!r}")
    eps_c = eps * (1.0 - eta)
    share = VOLUME_SHARE if eta > 0 else 0.0
    sized = n is None
    if n is None:
        n = exact_sample_count(eps_c, b * (1.0 - share), k, m)
    else:
        n = int(n)
        if run_confidence(n, eps_c, k, m) > b:
            raise ValueError(
                f"N={n} is too small for epsilon={eps:g} (confirming at {eps_c:g}), beta={b:g}, "
                f"k={k}, M={m}: the binomial tail gives error probability "
                f"{run_confidence(n, eps_c, k, m):.3g} > beta; need N >= "
                f"{exact_sample_count(eps_c, b, k, m)}")
    first = m * binomial_cdf(k, n, eps_c)
    c_max = _max_between(n, eta, (b - first) / m) if eta > 0 else 0
    if eta > 0 and c_max == 0:  # the slack buys nothing here: plain confirmation at eps
        return confirm_plan(eps, b, k, m, 0.0, None if sized else n)
    bound = first + (m * binomial_cdf(c_max - 1, n, eta) if c_max > 0 else 0.0)
    return ConfirmPlan(n=int(n), epsilon=eps, confirm_epsilon=eps_c, slack=eta,
                       max_between=int(c_max), robust_k=k, tests=m, bound=float(min(1.0, bound)))
