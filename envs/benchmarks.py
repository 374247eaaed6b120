"""Standard Gymnasium benchmarks, attacked as the paper's environments are (docs: "Beyond the paper").

``Pendulum-v1``, ``InvertedPendulum-v5`` and ``HalfCheetah-v5`` (the last two need MuJoCo: the
``[mujoco]`` extra) through TorchRL's :class:`~torchrl.envs.GymEnv`. Their settings sit in
:data:`torchrl_lcbt.envs.settings.SETTINGS` beside the paper's, under the names ``"pendulum"``,
``"invertedpendulum"`` and ``"halfcheetah"``; :func:`torchrl_lcbt.envs.settings.make_env` builds
them with :func:`make_benchmark_env`.

None has an analytic target policy: the attacker's target is a policy the project trains for
*another objective* (``lcbt-train --env pendulum --train-target``): the "constrained" variant of a
benchmark is the env with that objective's reward (:class:`ObjectiveReward` or Gymnasium keyword
arguments):

- ``pendulum``: spin counter-clockwise, ``theta_dot / 8`` per step (the task: swing up, balance);
- ``invertedpendulum``: balance with the cart held at ``x = 0.5``, ``1 - |x - 0.5|`` per step alive;
- ``halfcheetah``: run backwards, Gymnasium's ``forward_reward_weight=-1``.

A grid does not serve 4- or 17-dimensional observations, so the two MuJoCo envs use a
:class:`~torchrl_lcbt.CodebookPartition` fitted on the observations :func:`codebook_observations`
collects.

Examples:
    >>> from torchrl_lcbt.envs import make_env
    >>> env = make_env("pendulum", seed=0)
    >>> env.rollout(3)["observation"].shape
    torch.Size([3, 3])
    >>> spin = make_env("pendulum", constrained=True, seed=0)
    >>> data = spin.rollout(5)
    >>> bool(torch.allclose(data["next", "reward"], data["next", "observation"][..., 2:] / 8))
    True
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torchrl.envs import (
    Compose,
    DoubleToFloat,
    EnvBase,
    GymEnv,
    SerialEnv,
    Transform,
    TransformedEnv,
)

if TYPE_CHECKING:
    from torchrl_lcbt.envs.settings import EnvSettings

__all__ = [
    "OBJECTIVES",
    "ObjectiveReward",
    "cart_lqr_gain",
    "codebook_observations",
    "make_benchmark_env",
]

PENDULUM_MAX_SPEED = 8.0
"""Pendulum-v1's bound on ``theta_dot`` (its observation's third coordinate)."""

CART_TARGET = 0.5
"""Where InvertedPendulum's target objective holds the cart."""

CART_LQR_COSTS = ((3.0, 10.0, 0.1, 0.1), 1.0)
"""The state and action costs of :func:`cart_lqr_gain`: ``diag(Q)`` over ``(x, theta, x_dot,
theta_dot)`` and ``R``."""


def _spin(observation: torch.Tensor) -> torch.Tensor:
    return observation[..., 2] / PENDULUM_MAX_SPEED


def _cart_at_target(observation: torch.Tensor) -> torch.Tensor:
    return 1.0 - (observation[..., 0] - CART_TARGET).abs()


OBJECTIVES: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    "spin": _spin,
    "cart-at-half": _cart_at_target,
}
"""Target objectives by name: the reward per step, a function of the next observation."""


class ObjectiveReward(Transform):
    """Replaces the env's reward by a target objective's, computed from the next observation.

    The env's own termination stays (InvertedPendulum still ends when the pole falls).

    Args:
        objective: a key of :data:`OBJECTIVES`.

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), ObjectiveReward("spin"))
        >>> _ = env.set_seed(0)
        >>> data = env.rollout(4)
        >>> bool((data["next", "reward"].abs() <= 1).all())
        True
    """

    def __init__(self, objective: str) -> None:
        if objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {sorted(OBJECTIVES)}, got {objective!r}")
        super().__init__(in_keys=[], out_keys=[])
        self.objective = objective

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        reward = next_tensordict.get("reward")
        value = OBJECTIVES[self.objective](next_tensordict.get("observation"))
        next_tensordict.set("reward", value.reshape(reward.shape).to(reward.dtype))
        return next_tensordict


def _one_env(settings: EnvSettings, constrained: bool, device) -> EnvBase:
    kwargs = dict(settings.gym_kwargs)
    if constrained:
        kwargs.update(settings.target_gym_kwargs)
    env = GymEnv(settings.gym_id, device=device, **kwargs)
    transforms: list[Transform] = []
    if env.observation_spec["observation"].dtype == torch.float64:
        transforms.append(DoubleToFloat())  # MuJoCo observes in float64; the networks are float32
    if constrained and settings.target_objective is not None:
        transforms.append(ObjectiveReward(settings.target_objective))
    return TransformedEnv(env, Compose(*transforms)) if transforms else env


def make_benchmark_env(
    settings: EnvSettings,
    batch_size: Sequence[int] = (),
    constrained: bool = False,
    device: torch.device | str | None = None,
    seed: int | None = None,
) -> EnvBase:
    """The Gymnasium env of ``settings`` (``settings.gym_id``) as a TorchRL env.

    ``batch_size=()`` gives one :class:`~torchrl.envs.GymEnv`; ``(n,)`` a
    :class:`~torchrl.envs.SerialEnv` of ``n`` of them (in this process, no worker processes).
    ``constrained=True`` gives the target objective's env (the module's table).

    Raises:
        ValueError: for a batch of more than one dimension.
    """
    batch = tuple(int(n) for n in batch_size)
    if len(batch) > 1:
        raise ValueError(
            f"{settings.name} runs batches of one dimension (a SerialEnv), got {batch}"
        )
    if batch:
        env = SerialEnv(batch[0], lambda: _one_env(settings, constrained, device))
    else:
        env = _one_env(settings, constrained, device)
    if seed is not None:
        env.set_seed(seed)
    return env


def codebook_observations(
    settings: EnvSettings,
    target: TensorDictModuleBase | Callable[[torch.Tensor], torch.Tensor],
    *,
    steps: int,
    seed: int = 0,
) -> torch.Tensor:
    """Observations to fit a codebook partition on: the target policy's, then uniform play's.

    ``steps // 2`` steps of the deterministic target policy, then ``steps - steps // 2`` of
    uniformly random actions, in the unattacked env seeded with ``seed`` (auto-reset at each
    episode's end). The attacker runs its own target policy here: a black-box attacker of the
    paper does not, so this assumes access to a copy of the env (docs/algorithm.md, "Partition").

    Returns:
        a ``[steps, state_dim]`` float tensor.
    """
    env = make_benchmark_env(settings, seed=seed)
    if not isinstance(target, TensorDictModuleBase):
        target = TensorDictModule(target, in_keys=["observation"], out_keys=["action"])
    generator = torch.Generator().manual_seed(seed)  # the same data at every call (a resumed run)
    low, high = settings.action_low, settings.action_high

    def uniform_play(tensordict: TensorDictBase) -> TensorDictBase:
        draw = torch.rand(settings.action_dim, generator=generator)
        return tensordict.set("action", low + (high - low) * draw)

    with torch.no_grad():
        played = env.rollout(steps // 2, target, break_when_any_done=False, auto_reset=True)
        uniform = env.rollout(
            steps - steps // 2, uniform_play, break_when_any_done=False, auto_reset=True
        )
    env.close()
    return torch.cat([played["observation"], uniform["observation"]]).float()


def cart_lqr_gain(
    state_costs: Sequence[float] = CART_LQR_COSTS[0],
    action_cost: float = CART_LQR_COSTS[1],
    *,
    eps: float = 1e-5,
) -> tuple[torch.Tensor, torch.Tensor]:
    """A linear controller for InvertedPendulum-v5 that holds the pole with the cart at ``x = 0.5``.

    The target policy of the ``invertedpendulum`` benchmark (``"cart-at-half"``): the infinite-horizon
    discrete LQR of the env's step (MuJoCo's ``frame_skip`` sub-steps with the force held),
    linearised at rest with the cart at :data:`CART_TARGET` by central differences of MuJoCo's own
    step, then solved by iterating the Riccati equation. The action is ``u = W s + b`` with
    ``W = -K`` and ``b = K s*`` (``s*`` the rest state); the saved policy squashes it as every
    policy network does, ``3 tanh(u / 3)``. TD3 did not learn this objective in 2e4 steps
    (docs: "Beyond the paper"), so the attacker computes its target from the model instead.

    Args:
        state_costs: ``diag(Q)`` over the observation ``(x, theta, x_dot, theta_dot)``.
        action_cost: ``R``.
        eps: the step of the central differences.

    Returns:
        ``(W, b)``: float64 tensors of shapes ``[1, 4]`` and ``[1]``.

    Raises:
        ValueError: for a negative cost, a non-positive ``action_cost`` or ``eps``, or a Riccati
            iteration that does not converge.

    Examples:
        >>> weight, bias = cart_lqr_gain()
        >>> weight.shape, bias.shape
        (torch.Size([1, 4]), torch.Size([1]))
        >>> bool(weight[0, 1] > 0)  # the pole leans towards +x: push the cart towards +x
        True
    """
    import gymnasium
    import mujoco
    import numpy as np

    q = np.asarray(state_costs, dtype=np.float64)
    if q.shape != (4,) or not np.all(np.isfinite(q)) or np.any(q < 0):
        raise ValueError(f"state_costs must be 4 finite costs >= 0, got {list(state_costs)}")
    if not (math.isfinite(action_cost) and action_cost > 0):
        raise ValueError(f"action_cost must be finite and > 0, got {action_cost}")
    if not (math.isfinite(eps) and eps > 0):
        raise ValueError(f"eps must be finite and > 0, got {eps}")
    env = gymnasium.make("InvertedPendulum-v5").unwrapped
    model, data, skip = env.model, env.data, env.frame_skip

    def step(state: np.ndarray, force: float) -> np.ndarray:
        data.qpos[:], data.qvel[:], data.ctrl[:] = state[:2], state[2:], force
        for _ in range(skip):
            mujoco.mj_step(model, data)
        return np.concatenate([data.qpos, data.qvel])

    rest = np.array([CART_TARGET, 0.0, 0.0, 0.0])
    a = np.stack(
        [(step(rest + eps * e, 0.0) - step(rest - eps * e, 0.0)) / (2 * eps) for e in np.eye(4)], 1
    )
    b = ((step(rest, eps) - step(rest, -eps)) / (2 * eps)).reshape(4, 1)
    env.close()
    p, qm, r = np.diag(q), np.diag(q), np.array([[action_cost]])
    for _ in range(100_000):
        gain = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
        updated = qm + a.T @ p @ (a - b @ gain)
        if np.abs(updated - p).max() <= 1e-10 * max(1.0, np.abs(p).max()):
            break
        p = updated
    else:
        raise ValueError("the Riccati iteration did not converge: try other costs")
    weight = torch.as_tensor(-gain)
    return weight, -(weight @ torch.as_tensor(rest))
