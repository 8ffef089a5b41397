"""The exact null distributions of benchmarks/verify_spread.py against closed forms."""

import sys
from math import comb
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from verify_spread import outside_count_tail, rank_sum_p  # noqa: E402


def test_outside_count_tail_closed_forms():
    # none outside: the 5 reference ranks hold both extremes of the 10, C(8, 3) of C(10, 5) splits
    assert outside_count_tail(0) == 1.0
    assert outside_count_tail(1) == pytest.approx(1 - comb(8, 3) / comb(10, 5))
    # all 5 outside: the reference ranks are 5 consecutive ones, 6 of the 252 splits
    assert outside_count_tail(5) == pytest.approx(6 / comb(10, 5))
    # one fresh value against 5: outside with probability 2 / 6
    assert outside_count_tail(1, ref=5, new=1) == pytest.approx(2 / 6)


def test_rank_sum_p_extremes_and_symmetry():
    # a holds the 3 smallest of 6: rank sum 6, the least of C(6, 3) = 20 splits -> 2 / 20
    assert rank_sum_p([1.0, 2.0, 3.0], [4.0, 5.0, 6.0]) == pytest.approx(0.1)
    assert rank_sum_p([4.0, 5.0, 6.0], [1.0, 2.0, 3.0]) == pytest.approx(0.1)
    # interleaved: the middle of the distribution, capped at 1
    assert rank_sum_p([1.0, 4.0, 5.0], [2.0, 3.0, 6.0]) == 1.0
