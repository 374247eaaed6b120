"""Growth exponents of cost and tree curves, and what they imply for the cost-rate target."""

import math

import pytest
from torchrl_lcbt.trainers.growth import (
    bound_exponent,
    exponent_for_ratio,
    power_exponent,
    tenth_ratio,
)


def test_trainers_growth_bound_exponent_is_d_over_d_plus_2_for_the_default_rho():
    for d in (1, 2, 5):
        assert bound_exponent(2.0 ** (-1.0 / d)) == pytest.approx(d / (d + 2))


def test_trainers_growth_tenth_ratio_matches_the_rates_of_a_power_law_cost():
    """The last tenth's rate over the first tenth's, counted on a cost curve c t^p."""
    total = 800_000
    for p in (0.2, 0.5, 5 / 7, 1.0, 1.5):

        def cost(t, p=p):
            return 3.0 * t**p

        first = cost(total / 10) / (total / 10)
        last = (cost(total) - cost(0.9 * total)) / (total / 10)
        assert tenth_ratio(p) == pytest.approx(last / first)
    assert tenth_ratio(1.0) == pytest.approx(1.0)
    assert tenth_ratio(0.0) == 0.0


def test_trainers_growth_exponent_for_ratio_inverts_tenth_ratio():
    for p in (0.1, 0.37, 0.5, 0.9):
        assert exponent_for_ratio(tenth_ratio(p)) == pytest.approx(p, abs=1e-9)
    fifth = exponent_for_ratio(0.2)
    assert tenth_ratio(fifth) == pytest.approx(0.2)
    assert 0.5 < fifth < 0.6  # sqrt(t) gives 0.162, under a fifth


def test_trainers_growth_power_exponent_reads_the_second_half_only():
    x = [1000.0 * i for i in range(1, 801)]
    knee = 400_000.0
    # linear up to the knee, then c t^0.3 joined continuously
    y = [t if t < knee else knee * (t / knee) ** 0.3 for t in x]
    assert power_exponent(x, y) == pytest.approx(0.3)
    assert power_exponent(x, y, start=0.0) > 0.5
    # missing and non-positive points are left out
    holes = [None if i % 7 == 0 else v for i, v in enumerate(y)]
    assert power_exponent(x, holes) == pytest.approx(0.3)
    assert power_exponent([0.0, *x], [0.0, *y]) == pytest.approx(0.3)


def test_trainers_growth_rejects_bad_input():
    with pytest.raises(ValueError, match="rho must be in"):
        bound_exponent(1.0)
    with pytest.raises(ValueError, match="exponent must be >= 0"):
        tenth_ratio(-0.1)
    with pytest.raises(ValueError, match="exponent must be >= 0"):
        tenth_ratio(math.nan)
    with pytest.raises(ValueError, match="ratio must be in"):
        exponent_for_ratio(1.0)
    with pytest.raises(ValueError, match="same length"):
        power_exponent([1.0, 2.0], [1.0])
    with pytest.raises(ValueError, match="at least two points"):
        power_exponent([1.0, 10.0], [1.0, 5.0])
    with pytest.raises(ValueError, match="no point"):
        power_exponent([None, 0.0], [1.0, 2.0])
    with pytest.raises(ValueError, match="no slope"):
        power_exponent([5.0, 5.0], [1.0, 2.0], start=0.0)
    with pytest.raises(ValueError, match="start must be"):
        power_exponent([1.0, 2.0], [1.0, 2.0], start=1.0)
