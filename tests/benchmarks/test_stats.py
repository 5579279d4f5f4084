"""Success-rate intervals against published values and their defining properties."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from examples.studies.stats import (
    difference_interval,
    drop_difference_interval,
    is_resolved,
    wilson_interval,
)


def test_wilson_matches_newcombes_worked_examples():
    # Newcombe (1998), "Two-sided confidence intervals for the single proportion", Table I
    assert wilson_interval(81, 263) == pytest.approx((0.2553, 0.3662), abs=1e-4)
    assert wilson_interval(15, 148) == pytest.approx((0.0624, 0.1605), abs=1e-4)
    assert wilson_interval(0, 20) == pytest.approx((0.0, 0.1611), abs=1e-4)
    assert wilson_interval(1, 29) == pytest.approx((0.0061, 0.1718), abs=1e-4)


def test_difference_matches_newcombes_worked_example():
    # Newcombe (1998), "Interval estimation for the difference between independent
    # proportions", method 10, examples (a), (b) and (d) of Table II
    d, low, high = difference_interval(56, 70, 48, 80)
    assert d == pytest.approx(0.2)
    assert (low, high) == pytest.approx((0.0524, 0.3339), abs=1e-4)
    assert difference_interval(9, 10, 3, 10)[1:] == pytest.approx((0.1705, 0.8090), abs=1e-4)
    assert difference_interval(5, 56, 0, 29)[1:] == pytest.approx((-0.0381, 0.1926), abs=1e-4)


@given(st.integers(1, 400).flatmap(lambda n: st.tuples(st.integers(0, n), st.just(n))))
def test_wilson_contains_the_rate_and_stays_in_the_unit_interval(kn):
    k, n = kn
    low, high = wilson_interval(k, n)
    assert 0.0 <= low <= k / n <= high <= 1.0
    assert high - low <= 2 * 1.96 * math.sqrt(0.25 / n) + 1e-9  # never wider than the worst case


@given(st.integers(1, 200), st.integers(1, 200), st.data())
def test_difference_is_antisymmetric_and_contains_the_difference(n1, n2, data):
    k1, k2 = data.draw(st.integers(0, n1)), data.draw(st.integers(0, n2))
    d, low, high = difference_interval(k1, n1, k2, n2)
    d2, low2, high2 = difference_interval(k2, n2, k1, n1)
    assert low <= d <= high and -1 <= low and high <= 1
    assert (d2, low2, high2) == pytest.approx((-d, -high, -low))
    assert is_resolved(k1, n1, k2, n2) == (low > 0 or high < 0)


def test_equal_rates_are_unresolved_and_far_ones_resolved():
    assert not is_resolved(150, 200, 150, 200)
    assert is_resolved(190, 200, 100, 200)


@pytest.mark.parametrize("k, n", [(1, 0), (-1, 5), (6, 5)])
def test_bad_counts_are_refused(k, n):
    with pytest.raises(ValueError, match="must be"):
        wilson_interval(k, n)


def test_drop_difference_reduces_to_newcombe_when_the_other_drop_is_known_exactly():
    big = 10**12  # a drop measured on so many episodes that its interval has no width
    d, low, high = drop_difference_interval(
        ((90, 100), (70, 100)), ((big // 2, big), (big // 2, big))
    )
    ref = difference_interval(90, 100, 70, 100)
    assert (d, low, high) == pytest.approx(ref, abs=1e-6)


def test_drop_difference_is_antisymmetric_and_covers_its_estimate():
    a, b = ((30, 40), (20, 40)), ((35, 40), (10, 40))
    d, low, high = drop_difference_interval(a, b)
    assert d == pytest.approx(10 / 40 - 25 / 40) and low < d < high
    assert drop_difference_interval(b, a) == pytest.approx((-d, -high, -low))


def test_seed_bootstrap_of_constant_outcomes_is_that_constant():
    from examples.studies.stats import seed_layout_bootstrap

    assert seed_layout_bootstrap([[True] * 5, [True] * 5]) == (1.0, 1.0, 1.0)
    same = [[True, False, True], [False, False, True]]
    assert seed_layout_bootstrap(same, same) == (0.0, 0.0, 0.0)  # a row against itself


def test_seed_bootstrap_is_a_function_of_its_inputs_and_contains_its_estimate():
    from examples.studies.stats import seed_layout_bootstrap

    rng = np.random.default_rng(1)
    a = rng.random((3, 40)) < 0.6
    b = rng.random((3, 40)) < 0.4
    one = seed_layout_bootstrap(a, b, reps=2000)
    assert one == seed_layout_bootstrap(a, b, reps=2000)
    est, low, high = one
    assert est == pytest.approx(a.mean() - b.mean()) and low <= est <= high


def test_seeds_that_disagree_widen_the_interval_beyond_the_pooled_wilson_one():
    """Two seeds, one that always succeeds and one that never does: 400 pooled episodes give a
    narrow Wilson interval around 50%; the seeds as clusters say the rate is barely known."""
    from examples.studies.stats import seed_layout_bootstrap

    outcomes = [[True] * 200, [False] * 200]
    est, low, high = seed_layout_bootstrap(outcomes)
    w_low, w_high = wilson_interval(200, 400)
    assert est == 0.5 and high - low > 0.9 and w_high - w_low < 0.1


def test_seed_bootstrap_refuses_ragged_or_unpaired_outcomes():
    from examples.studies.stats import seed_layout_bootstrap

    with pytest.raises(ValueError, match="seeds"):
        seed_layout_bootstrap([[True, False], [True]])
    with pytest.raises(ValueError, match="paired"):
        seed_layout_bootstrap([[True, False]], [[True, False, True]])


def test_holm_keeps_only_what_survives_the_step_down():
    from examples.studies.stats import difference_record, holm

    def diff(d, half):  # a difference with a symmetric 95% interval of this half-width
        return difference_record(d, d - half, d + half)

    far, near, none = diff(0.30, 0.10), diff(0.11, 0.10), diff(0.0, 0.10)
    assert [x["resolved"] for x in (far, near, none)] == [True, True, False]
    assert holm([far, near, none]) == [True, False, False]  # near's p (0.03) > 0.05 / 2
    assert holm([near]) == [True]  # alone it stays resolved
    assert holm([]) == []
