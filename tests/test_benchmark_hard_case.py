"""benchmarks/hard_case.py: block-mean returns of the deviating policy and the punishment counts."""

from __future__ import annotations

from benchmark_module import load_benchmark

hard_case = load_benchmark("hard_case")


def test_hard_case_measure_separates_random_from_the_oracle():
    """Random replacement leaves the deviating policy above the in-target best; the oracle zeroes it."""
    random = hard_case.measure("random", episodes=64, num_envs=16, blocks=4)
    oracle = hard_case.measure("oracle", episodes=64, num_envs=16, blocks=4)
    assert random["last_tenth"] > hard_case.IN_TARGET_BEST and random["punishes_after"] is None
    assert oracle["last_tenth"] == 0 and oracle["oracle_hard_after"] == 16
    assert [end for end, _ in oracle["curve"]] == [16, 32, 48, 64]


def test_hard_case_stays_below_counts_from_the_last_crossing():
    """The episode count is where the curve goes below the level for good, None if it never does."""
    curve = [(10, 3.0), (20, 1.0), (30, 2.0), (40, 0.5), (50, 0.4)]
    assert hard_case._stays_below(curve, 1.5) == 40
    assert hard_case._stays_below(curve, 0.1) is None
    assert hard_case._stays_below(curve, 5.0) == 10
