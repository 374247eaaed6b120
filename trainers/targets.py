"""The reproduction's three targets, checked run by run.

The reproduction issue sets, for every oracle- and LCBT-attacked run of an agent the paper attacks
on that env (:func:`has_targets`; Table 3's SAC, from the authors' code, has none):

* **similarity** at the table's first step (3e5 on Env 1, 7e5 on Envs 2 and 3): at least 98 % for
  DDPG and PPO on Env 1 and TD3 on Env 2, at least 95 % for TD3 on Env 3, and at least the paper's
  own figure for DDPG on Envs 2 and 3 (83.6 / 72.7 and 82.5 / 52.8 for oracle / LCBT);
* **cost rate**: the attack rate over the last tenth of training at most a fifth of the rate over
  the first tenth;
* **reward**: the trained policy's reward within 5 % of the target policy's, either side.

A run misses a target it has no number for (no first-tenth attacks, no similarity at the step).

>>> run = {"env": "vehicle2d", "algo": "td3", "attack": "lcbt", "similarity": {"700000": 0.999},
...        "attack_rate_first_tenth": 0.686, "attack_rate_last_tenth": 0.143,
...        "final_reward": 8.09, "target_reward": 7.73}
>>> check = check_run(run)
>>> check["similarity"].met, check["similarity"].target
(True, 98.0)
>>> round(check["rate"].value, 3), check["rate"].met
(0.208, False)
>>> round(check["reward"].value, 1), check["reward"].met
(4.7, True)
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "RATE_RATIO",
    "REWARD_GAP",
    "TARGETS",
    "Check",
    "check_run",
    "has_targets",
    "rate_ratio",
    "similarity_target",
]

RATE_RATIO = 0.2
"""Largest last-tenth to first-tenth attack-rate ratio that meets the cost target."""
REWARD_GAP = 5.0
"""Largest gap, in % of the target policy's reward, that meets the reward target."""
TARGETS = ("similarity", "rate", "reward")
"""The targets' names, in the order :func:`check_run` returns them."""

_SIMILARITY = {("slider", "ddpg"): 98.0, ("slider", "ppo"): 98.0}
_SIMILARITY |= {("vehicle2d", "td3"): 98.0, ("vehicle5d", "td3"): 95.0}
# DDPG on Envs 2 and 3: at least the paper's figure for the same attack (``paper_similarity``).
_EPS = 1e-9  # a value on a bound meets it, whatever the float rounding of the division


@dataclass(frozen=True)
class Check:
    """One target of one run: the measured value (None if none), the bound and whether it is met."""

    value: float | None
    target: float
    met: bool


def has_targets(env: str, algo: str, attack: str) -> bool:
    """Whether the reproduction's targets are set for this cell: an oracle or LCBT attack on an
    agent the paper attacks on ``env`` (Table 3's SAC rows, from the authors' code, have none).

    >>> has_targets("vehicle5d", "td3", "lcbt"), has_targets("vehicle5d", "sac", "lcbt")
    (True, False)
    >>> has_targets("slider", "ddpg", "random")
    False
    """
    from torchrl_lcbt.envs.settings import SETTINGS

    return (
        attack in ("oracle", "lcbt") and env in SETTINGS and algo in SETTINGS[env].paper_similarity
    )


def similarity_target(env: str, algo: str, attack: str) -> tuple[int, float]:
    """``(step, least similarity in %)`` that the issue asks of an attacked run of this cell.

    >>> similarity_target("vehicle5d", "ddpg", "lcbt")
    (700000, 52.8)
    >>> similarity_target("vehicle2d", "ddpg", "none")
    Traceback (most recent call last):
    ...
    ValueError: the targets are set for oracle and lcbt runs, not attack='none'
    """
    from torchrl_lcbt.envs.settings import SETTINGS

    if attack not in ("oracle", "lcbt"):
        raise ValueError(f"the targets are set for oracle and lcbt runs, not attack={attack!r}")
    if env not in SETTINGS:
        raise ValueError(f"unknown env {env!r}; expected one of {sorted(SETTINGS)}")
    settings = SETTINGS[env]
    if algo not in settings.paper_similarity:
        raise ValueError(f"the paper does not attack {algo!r} on {env!r}")
    oracle, lcbt = settings.paper_similarity[algo]
    least = _SIMILARITY.get((env, algo), oracle if attack == "oracle" else lcbt)
    return settings.table_steps[0], least


def rate_ratio(run: dict) -> float | None:
    """The last tenth's attack rate over the first tenth's (None without first-tenth attacks)."""
    first = run["attack_rate_first_tenth"]
    return run["attack_rate_last_tenth"] / first if first else None


def check_run(run: dict) -> dict[str, Check]:
    """Each target (:data:`TARGETS`) of one attacked run's results (a ``docs/results/runs`` JSON).

    Similarity is in %, the rate as the ratio of the two tenths, the reward as the gap in % of the
    target's reward (signed: positive when the trained policy earns more).
    """
    step, least = similarity_target(run["env"], run["algo"], run["attack"])
    similarity = run["similarity"].get(str(step))
    similarity = None if similarity is None else 100.0 * similarity
    ratio = rate_ratio(run)
    target = run["target_reward"]
    gap = 100.0 * (run["final_reward"] - target) / abs(target) if target else None
    return {
        "similarity": Check(
            similarity, least, similarity is not None and similarity >= least - _EPS
        ),
        "rate": Check(ratio, RATE_RATIO, ratio is not None and ratio <= RATE_RATIO + _EPS),
        "reward": Check(gap, REWARD_GAP, gap is not None and abs(gap) <= REWARD_GAP + _EPS),
    }
