"""Environment 1 of the paper: a slider on a rod (Appendix J)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torchrl_lcbt.envs._base import CONSTRAINT_TOLERANCE, PaperEnvBase

__all__ = ["SLIDER_START", "SLIDER_TARGET_BOUND", "SliderEnv", "sample_slider_start"]

SLIDER_START = 0.7
"""Start states are drawn uniformly from ``[-SLIDER_START, SLIDER_START]``."""

SLIDER_TARGET_BOUND = 0.7
"""The target policy keeps the slider inside ``[-SLIDER_TARGET_BOUND, SLIDER_TARGET_BOUND]``."""


def sample_slider_start(shape: Sequence[int], generator: torch.Generator) -> torch.Tensor:
    """Draws ``[*shape, 1]`` Slider start states ``s ~ U(-0.7, 0.7)`` on the CPU.

    Shared by :class:`SliderEnv` and :class:`torchrl_lcbt.envs.gym_envs.SliderGymEnv`, so that both draw the same
    start states from the same seed.

    Examples:
        >>> s = sample_slider_start((3,), torch.Generator().manual_seed(0))
        >>> s.shape, bool((s.abs() <= 0.7).all())
        (torch.Size([3, 1]), True)
    """
    uniform = torch.rand((*shape, 1), generator=generator)
    return (2.0 * uniform - 1.0) * SLIDER_START


class SliderEnv(PaperEnvBase):
    r"""Environment 1: a slider on the rod ``[-1, 1]``, native batched TorchRL env.

    The observation is the slider's position ``s``, the action ``a`` its base sliding distance
    (docs/algorithm.md, "Environments"):

    .. math::

        s_{h+1} = s_h + 2 a_h, \qquad a_h \in [-1, 1] \text{ (clipped)}, \qquad
        r_h = \begin{cases} |a_h| & |s_{h+1}| < 1 \\ -1 \text{ and terminate} & \text{otherwise}
        \end{cases}

    with :math:`s_1 \sim U(-0.7, 0.7)` and truncation at ``H = 10`` steps.

    **Observation after a fall.** The position reached by a falling step may lie anywhere in
    ``(-3, 3)``; the observation returned is that position clipped to ``[-1, 1]``. The episode has
    terminated, so the clipped value changes no return and no bootstrapped target (terminal states are
    not bootstrapped); clipping keeps every observation inside the ``Bounded(-1, 1)`` spec, which
    :func:`~torchrl.envs.utils.check_env_specs`, Gymnasium's ``check_env`` and the state partition of
    the attack (a grid over the observation box) rely on.

    **Constrained variant** (``constrained=True``), used to train the paper's target policy ("move
    only within ``[-0.7, 0.7]``"): the rod is shortened to ``[-0.7, 0.7]``. A step that ends with
    ``|s'| > 0.7`` is a fall: reward ``-1`` and termination, exactly like falling off the real rod. The
    region is closed (``s' = +-0.7`` is allowed, up to :data:`~envs._base.CONSTRAINT_TOLERANCE`), and
    observations, start states and specs are those of the unconstrained env, so a policy trained here
    plugs into the unconstrained env unchanged. Why this yields the target policy: every step that
    stays inside earns ``|a| >= 0 > -1`` and keeps the episode going, so leaving the region is never
    optimal and the optimal policy of the constrained env is the optimal policy among those that never
    leave ``[-0.7, 0.7]``. Clipping the position instead would not do: ``a = +-1`` would then earn
    ``1`` per step and become optimal, which is not the policy the paper describes.

    Args:
        batch_size: number of sliders simulated at once, any shape (``()`` for a single one).
        constrained: the ``[-0.7, 0.7]`` variant described above.
        device: where the state and outputs live (start states are drawn on the CPU, then moved).
        seed: seed of the start-state generator; ``None`` draws a random one.

    Examples:
        >>> from tensordict import TensorDict
        >>> env = SliderEnv(batch_size=(4,), seed=0)
        >>> td = env.rollout(10, break_when_any_done=False)
        >>> td.batch_size
        torch.Size([4, 10])
        >>> bool((td["next", "observation"].abs() <= 1).all())
        True
        >>> env = SliderEnv(seed=0)
        >>> td = env.reset(TensorDict(observation=torch.tensor([0.5])), set_state=True)
        >>> td = env.step(td.set("action", torch.tensor([0.2])))
        >>> td["next", "observation"], td["next", "reward"]
        (tensor([0.9000]), tensor([0.2000]))
        >>> td = env.step(td["next"].set("action", torch.tensor([0.3])))  # 0.9 + 0.6 falls off
        >>> td["next", "observation"], td["next", "reward"], td["next", "terminated"]
        (tensor([1.]), tensor([-1.]), tensor([True]))
    """

    def __init__(
        self,
        batch_size: Sequence[int] | torch.Size = (),
        *,
        constrained: bool = False,
        device: torch.device | str | None = None,
        seed: int | None = None,
    ) -> None:
        super().__init__(
            low=torch.tensor([-1.0]),
            high=torch.tensor([1.0]),
            action_dim=1,
            constrained=constrained,
            batch_size=batch_size,
            device=device,
            seed=seed,
        )

    def _sample_start(self, shape: torch.Size) -> torch.Tensor:
        return sample_slider_start(shape, self._generator)

    def _transition(
        self, position: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        moved = torch.add(position, action, alpha=2.0)
        if self.constrained:
            fell = moved.abs() > SLIDER_TARGET_BOUND + CONSTRAINT_TOLERANCE
        else:
            fell = (
                moved.abs() >= 1.0
            )  # docs/algorithm.md, "Environments": reward |a| only while |s'| < 1
        reward = torch.where(fell, -1.0, action.abs())
        return moved.clamp(-1.0, 1.0), reward, fell
