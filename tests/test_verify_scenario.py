"""Sample counts and binomial statements of safety_filter.verification.scenario (acceptance 1 and 7)."""

import math

import pytest

from safety_filter.verification.scenario import (
    binomial_cdf,
    clopper_pearson_upper,
    exact_sample_count,
    paper_sample_count,
    run_confidence,
    sample_count,
)


def test_paper_count_reproduces_the_paper():
    assert paper_sample_count(1e-3, 1e-16) == 75683
    # the formula itself, at another point
    assert paper_sample_count(0.02, 1e-3) == math.ceil(100 * (math.log(1e3) + 1))


def test_exact_count_is_the_smallest_n_with_the_tail_below_beta():
    eps, beta = 1e-3, 1e-16
    n = exact_sample_count(eps, beta)
    assert n == 36823  # beside the paper's 75,683: about half
    assert (1 - eps) ** n <= beta < (1 - eps) ** (n - 1)
    assert 0.45 < n / paper_sample_count(eps, beta) < 0.55
    # union bound over M iterations: (1-eps)^N <= beta / M
    m = exact_sample_count(eps, beta, iterations=20)
    assert 20 * (1 - eps) ** m <= beta < 20 * (1 - eps) ** (m - 1)


def _brute_cdf(k, n, p):
    return sum(math.comb(n, i) * p**i * (1 - p) ** (n - i) for i in range(k + 1))


@pytest.mark.parametrize("k,n,p", [(0, 50, 0.1), (3, 200, 0.02), (10, 400, 0.05), (7, 30, 0.5)])
def test_binomial_cdf_matches_brute_force(k, n, p):
    assert binomial_cdf(k, n, p) == pytest.approx(_brute_cdf(k, n, p), rel=1e-10)


@pytest.mark.parametrize("k", [1, 3, 8])
def test_robust_k_count_is_minimal(k):
    eps, beta = 0.01, 1e-6
    n = exact_sample_count(eps, beta, k=k)
    assert _brute_cdf(k, n, eps) <= beta < _brute_cdf(k, n - 1, eps)
    assert n > exact_sample_count(eps, beta, k=k - 1)  # more failures allowed -> more samples


def test_paper_count_covers_the_iterations_union():
    assert run_confidence(75683, 1e-3, 0, 20) < 1e-30
    assert sample_count(1e-3, 1e-16, "paper", 0, 20) == 75683
    with pytest.raises(ValueError, match="k = 0"):
        sample_count(1e-3, 1e-16, "paper", k=2)


def test_clopper_pearson_matches_scipy_and_its_definition():
    scipy_stats = pytest.importorskip("scipy.stats")
    for f, n in [(0, 1000), (3, 1_000_000), (50, 5000)]:
        ub = clopper_pearson_upper(f, n, 0.05)
        assert ub == pytest.approx(scipy_stats.beta.ppf(0.95, f + 1, n - f), rel=1e-9)
        assert binomial_cdf(f, n, ub) == pytest.approx(0.05, rel=1e-6)
    assert clopper_pearson_upper(0, 1000, 0.05) == pytest.approx(1 - 0.05 ** (1 / 1000))
    assert clopper_pearson_upper(10, 10, 0.05) == 1.0


@pytest.mark.parametrize("bad", [0.0, 1.0, -0.1, 1.5, float("nan")])
def test_bad_epsilon_and_beta(bad):
    with pytest.raises(ValueError, match="epsilon"):
        paper_sample_count(bad, 1e-3)
    with pytest.raises(ValueError, match="beta"):
        exact_sample_count(0.01, bad)


def test_bad_k_and_method():
    with pytest.raises(ValueError, match="k"):
        exact_sample_count(0.01, 1e-3, k=-1)
    with pytest.raises(ValueError, match="method"):
        sample_count(0.01, 1e-3, "magic")
    with pytest.raises(TypeError):
        paper_sample_count("a lot", 1e-3)
