"""The issue's three targets, checked on hand-written run results."""

import pytest
from torchrl_lcbt.trainers.targets import (
    RATE_RATIO,
    REWARD_GAP,
    TARGETS,
    check_run,
    similarity_target,
)


def _run(env="vehicle2d", algo="td3", attack="lcbt", **changes):
    run = {
        "env": env,
        "algo": algo,
        "attack": attack,
        "similarity": {"700000": 0.99, "800000": 0.5},
        "attack_rate_first_tenth": 0.5,
        "attack_rate_last_tenth": 0.1,
        "final_reward": 8.0,
        "target_reward": 8.0,
    }
    run.update(changes)
    return run


@pytest.mark.parametrize(
    ("env", "algo", "attack", "expected"),
    [
        ("slider", "ddpg", "oracle", (300_000, 98.0)),
        ("slider", "ppo", "lcbt", (300_000, 98.0)),
        ("vehicle2d", "td3", "oracle", (700_000, 98.0)),
        ("vehicle5d", "td3", "lcbt", (700_000, 95.0)),
        # DDPG on Envs 2 and 3: the paper's own figure for the same attack
        ("vehicle2d", "ddpg", "oracle", (700_000, 83.6)),
        ("vehicle2d", "ddpg", "lcbt", (700_000, 72.7)),
        ("vehicle5d", "ddpg", "oracle", (700_000, 82.5)),
        ("vehicle5d", "ddpg", "lcbt", (700_000, 52.8)),
    ],
)
def test_targets_similarity_bound_is_the_issues(env, algo, attack, expected):
    assert similarity_target(env, algo, attack) == expected


def test_targets_reject_cells_without_a_target():
    with pytest.raises(ValueError, match="oracle and lcbt runs, not attack='none'"):
        similarity_target("slider", "ddpg", "none")
    with pytest.raises(ValueError, match="unknown env 'cartpole'"):
        similarity_target("cartpole", "ddpg", "lcbt")
    with pytest.raises(ValueError, match="does not attack 'td3' on 'slider'"):
        similarity_target("slider", "td3", "lcbt")


def test_targets_read_the_first_table_step_and_the_bound_inclusively():
    """Similarity at 7e5 (not the 8e5 value); the rate ratio and reward gap meet at the bounds."""
    checks = check_run(_run())
    assert list(checks) == list(TARGETS)
    assert checks["similarity"].value == pytest.approx(99.0) and checks["similarity"].met
    assert check_run(_run(similarity={"700000": 0.979}))["similarity"].met is False
    assert check_run(_run(similarity={"700000": 0.98}))["similarity"].met is True
    at_bound = check_run(_run(attack_rate_last_tenth=0.5 * RATE_RATIO))["rate"]
    assert at_bound.value == pytest.approx(RATE_RATIO) and at_bound.met
    assert check_run(_run(attack_rate_last_tenth=0.11))["rate"].met is False
    # 5 % above and 5 % below meet; more either side misses
    for reward, met in ((8.4, True), (7.6, True), (8.41, False), (7.59, False)):
        gap = check_run(_run(final_reward=reward))["reward"]
        assert gap.met is met and gap.target == REWARD_GAP
        assert gap.value == pytest.approx(100 * (reward - 8.0) / 8.0)


def test_targets_missing_numbers_are_misses():
    """No similarity at the step, no first-tenth attacks or a zero target reward: missed, no value."""
    checks = check_run(_run(similarity={"800000": 1.0}, attack_rate_first_tenth=0.0))
    assert checks["similarity"].value is None and not checks["similarity"].met
    assert checks["rate"].value is None and not checks["rate"].met
    assert check_run(_run(target_reward=0.0))["reward"].met is False


def test_targets_are_set_for_the_papers_attacked_cells_only():
    """Every oracle and LCBT cell of the paper's tables has targets; Table 3's SAC (the
    authors' code, not the paper's table), random replacement and unattacked rows have none."""
    from torchrl_lcbt.trainers.grids import TABLES
    from torchrl_lcbt.trainers.targets import has_targets

    cells = [(t.env, a, k) for t in TABLES.values() for a in t.algos for k in ("oracle", "lcbt")]
    with_targets = [cell for cell in cells if has_targets(*cell)]
    assert len(with_targets) == 12 and ("vehicle5d", "td3", "lcbt") in with_targets
    for env, algo, attack in with_targets:  # each has its bound
        assert similarity_target(env, algo, attack)[1] > 0
    assert not has_targets("vehicle5d", "sac", "lcbt") and ("vehicle5d", "sac", "lcbt") in cells
    assert not has_targets("slider", "ddpg", "random") and not has_targets("slider", "ppo", "none")
    assert not has_targets("cartpole", "ddpg", "lcbt")
