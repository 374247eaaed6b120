"""The test-phase similarity: states from the target policy, share of actions within r_a."""

import torch
from drift_env import DriftEnv

from torchrl_lcbt import TargetActionSet, similarity_and_reward


def test_metrics_similarity_counts_states_within_radius():
    """A policy that matches the target on half of the state space scores about one half."""
    target = TargetActionSet(lambda obs: torch.full((*obs.shape[:-1], 1), 0.5), radius=0.1)
    env = DriftEnv([5, 5])
    half = lambda obs: torch.where(obs < 0.5, 0.5, -1.0)  # noqa: E731
    sim, reward = similarity_and_reward(half, target, env, 400)
    # States start U(0, 1) and drift up by 0.05 a step: some below 0.5, some above.
    assert 0.0 < sim < 1.0
    assert reward == 5.0  # every step of the target policy earns 1
    assert (
        similarity_and_reward(lambda obs: torch.full((*obs.shape[:-1], 1), 0.45), target, env, 50)[
            0
        ]
        == 1.0
    )
