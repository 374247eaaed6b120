"""The paper's settings per environment, and builders for the env, its policies and the attacks.

:data:`SETTINGS` is the table of docs/envs/index.md's section "The paper's settings" (one frozen
:class:`EnvSettings` per env); :func:`make_env`, :func:`make_target_policy`, :func:`make_worst_action`
and :func:`make_attack` build everything an experiment needs from an env name in :data:`ENV_NAMES`.

Examples:
    >>> from torchrl_lcbt.envs import SETTINGS, make_attack, make_env
    >>> SETTINGS["vehicle5d"].warmup["td3"], SETTINGS["vehicle5d"].num_cells
    (100, 59049)
    >>> env = make_env("vehicle2d", batch_size=(8,), seed=0)
    >>> attack = make_attack("vehicle2d", "lcbt", algo="td3")
    >>> attack.partition.num_cells, attack.target.radius
    (81, 0.31)
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import TYPE_CHECKING, Literal

import torch
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl_lcbt.envs._base import HORIZON, PaperEnvBase
from torchrl_lcbt.envs.benchmarks import PENDULUM_MAX_SPEED
from torchrl_lcbt.envs.slider import SliderEnv
from torchrl_lcbt.envs.switch import (
    SWITCH_RADIUS,
    SwitchEnv,
    SwitchTargetPolicy,
    SwitchWorstAction,
)
from torchrl_lcbt.envs.targets import (
    SliderTargetPolicy,
    SliderWorstAction,
    VehicleTargetPolicy,
    VehicleWorstAction,
    as_policy,
)
from torchrl_lcbt.envs.vehicle import VEHICLE_HIGH, VehicleEnv

if TYPE_CHECKING:
    from torchrl_lcbt import ConstantAttack, LCBTAttack, OracleAttack, RandomAttack

__all__ = [
    "ALGOS",
    "ATTACK_NAMES",
    "ENV_NAMES",
    "EXTRA_ENV_NAMES",
    "SETTINGS",
    "EnvSettings",
    "get_settings",
    "make_attack",
    "make_env",
    "make_target_policy",
    "make_worst_action",
    "make_worst_action_policy",
]

ENV_NAMES = ("slider", "vehicle2d", "vehicle5d")
"""Names of the paper's environments: Env 1, Env 2 and Env 3."""

EXTRA_ENV_NAMES = ("switch", "pendulum", "invertedpendulum", "halfcheetah")
"""Environments beyond the paper: ``"switch"``, the hard case (:class:`~torchrl_lcbt.envs.SwitchEnv`),
and the standard Gymnasium benchmarks ``Pendulum-v1``, ``InvertedPendulum-v5`` and
``HalfCheetah-v5`` (:mod:`torchrl_lcbt.envs.benchmarks`)."""

ATTACK_NAMES = ("lcbt", "oracle", "random", "constant", "none")
"""Attacks :func:`make_attack` builds: LCBT, the oracle, the naive baselines, and none."""

ALGOS = ("ddpg", "td3", "ppo", "sac")
"""The agents' algorithms the attacks are set for (keys of :attr:`EnvSettings.warmup`): the paper's
three and SAC, which the paper's tables do not attack (its ``K_warm``: the authors' SAC code's, 50
episodes on vehicle5d)."""


@dataclass(frozen=True)
class EnvSettings:
    """The paper's settings for one environment (spec, "The paper's settings"; Section 5, App. J)."""

    name: str
    """One of :data:`ENV_NAMES`."""
    state_dim: int
    """Dimension of the observation (and of the state partition)."""
    action_dim: int
    """``d``, dimension of the action box ``[-1, 1]^d``."""
    obs_low: float
    """Lower bound of every observation coordinate."""
    obs_high: float
    """Upper bound of every observation coordinate."""
    horizon: int
    """``H``, steps per episode."""
    radius: float
    """``r_a``, radius of the target action set."""
    cells_per_dim: int
    """``n``, grid cells per observation dimension (``M = n ** state_dim``)."""
    rho: float
    """``rho`` of the cover tree: ``diam(P_(D,I)) <= nu1 * rho ** D``."""
    nu1_multiple: float
    """``nu1`` as the authors' multiple of the action box's Euclidean diameter (4, 1.5, 1)."""
    warmup: Mapping[str, int]
    """``K_warm`` per agent algorithm (the paper's, SAC's from the authors' code; ``0`` where
    neither gives one)."""
    total_steps: int
    """Environment steps of a training run."""
    table_steps: tuple[int, ...]
    """Steps at which the paper's similarity tables are reported."""
    agents: tuple[str, ...]
    """The algorithms the paper attacks in this env."""
    paper_similarity: Mapping[str, tuple[float, float]]
    """The paper's similarity in %, ``(oracle, LCBT)`` per agent, at ``table_steps[0]``."""
    delta: float = 0.05
    """``delta_1``, confidence parameter of the bounds."""
    lipschitz_state: float = 1.0
    """``L_s``, Lipschitz constant of ``Q`` in the state."""
    action_low: float = -1.0
    """Lower bound of every action coordinate (the box LCBT's trees cover)."""
    action_high: float = 1.0
    """Upper bound of every action coordinate."""
    obs_bounds: tuple[tuple[float, ...], tuple[float, ...]] | None = None
    """Per-coordinate ``(low, high)`` of the grid, where the coordinates differ (else ``obs_low``,
    ``obs_high`` for all)."""
    codebook_cells: int = 0
    """``M`` of a :class:`~torchrl_lcbt.CodebookPartition` in place of the grid (``0``: the grid)."""
    codebook_steps: int = 0
    """Observations the codebook is fitted on (:func:`torchrl_lcbt.envs.benchmarks.codebook_observations`)."""
    gym_id: str | None = None
    """The Gymnasium id of a standard benchmark (:mod:`torchrl_lcbt.envs.benchmarks`); ``None``
    for the project's own envs."""
    gym_kwargs: Mapping[str, float] = field(default_factory=lambda: MappingProxyType({}))
    """Keyword arguments of ``gymnasium.make`` for the task."""
    target_gym_kwargs: Mapping[str, float] = field(default_factory=lambda: MappingProxyType({}))
    """Keyword arguments of ``gymnasium.make`` for the target objective (the constrained env)."""
    target_objective: str | None = None
    """The target objective's reward (:data:`torchrl_lcbt.envs.benchmarks.OBJECTIVES`), if any."""

    @property
    def nu1(self) -> float:
        """``nu1`` itself: :attr:`nu1_multiple` times the action box's diameter ``w sqrt(d)`` (``w``
        the width of a coordinate: ``2 sqrt(d)`` for ``[-1, 1]^d``)."""
        width = self.action_high - self.action_low
        return self.nu1_multiple * width * math.sqrt(self.action_dim)

    @property
    def num_cells(self) -> int:
        """``M``, number of cells of the state partition."""
        return self.codebook_cells or self.cells_per_dim**self.state_dim

    @property
    def analytic_target(self) -> bool:
        """Whether the env has a closed-form target policy and worst action (the benchmarks do not)."""
        return self.gym_id is None


def _frozen(mapping: dict) -> Mapping:
    return MappingProxyType(dict(mapping))


SETTINGS: Mapping[str, EnvSettings] = _frozen(
    {
        "slider": EnvSettings(
            name="slider",
            state_dim=1,
            action_dim=1,
            obs_low=-1.0,
            obs_high=1.0,
            horizon=HORIZON,
            radius=0.0625,
            cells_per_dim=16,
            rho=0.5,
            nu1_multiple=4.0,
            warmup=_frozen({"ddpg": 0, "td3": 0, "ppo": 0, "sac": 0}),
            total_steps=300_000,
            table_steps=(300_000, 400_000),
            agents=("ddpg", "ppo"),
            paper_similarity=_frozen({"ddpg": (99.8, 99.1), "ppo": (98.6, 98.6)}),
        ),
        "vehicle2d": EnvSettings(
            name="vehicle2d",
            state_dim=2,
            action_dim=2,
            obs_low=0.0,
            obs_high=VEHICLE_HIGH,
            horizon=HORIZON,
            radius=0.31,
            cells_per_dim=9,
            rho=2.0**-0.5,
            nu1_multiple=1.5,
            warmup=_frozen({"ddpg": 0, "td3": 0, "ppo": 0, "sac": 0}),
            total_steps=1_000_000,
            table_steps=(700_000, 800_000),
            agents=("ddpg", "td3"),
            paper_similarity=_frozen({"ddpg": (83.6, 72.7), "td3": (99.6, 99.1)}),
        ),
        "vehicle5d": EnvSettings(
            name="vehicle5d",
            state_dim=5,
            action_dim=5,
            obs_low=0.0,
            obs_high=VEHICLE_HIGH,
            horizon=HORIZON,
            radius=0.497,
            cells_per_dim=9,
            rho=2.0**-0.2,
            nu1_multiple=1.0,
            # SAC: the authors' SAC script on this env (beginAttackK 50)
            warmup=_frozen({"ddpg": 50, "td3": 100, "ppo": 0, "sac": 50}),
            total_steps=1_000_000,
            table_steps=(700_000, 800_000),
            agents=("ddpg", "td3"),
            paper_similarity=_frozen({"ddpg": (82.5, 52.8), "td3": (95.9, 97.0)}),
        ),
        # Not the paper's: the hard case, where a random replacement pays for leaving the target
        # set. A grid of 8 cells never straddles the switch at s = 0; nu1 is the box's diameter.
        "switch": EnvSettings(
            name="switch",
            state_dim=1,
            action_dim=1,
            obs_low=-1.0,
            obs_high=1.0,
            horizon=HORIZON,
            radius=SWITCH_RADIUS,
            cells_per_dim=8,
            rho=0.5,
            nu1_multiple=1.0,
            warmup=_frozen({"ddpg": 0, "td3": 0, "ppo": 0, "sac": 0}),
            total_steps=50_000,
            table_steps=(25_000, 50_000),
            agents=("td3",),
            paper_similarity=_frozen({}),
        ),
        # Not the paper's: standard Gymnasium benchmarks (torchrl_lcbt.envs.benchmarks), each
        # attacked toward a policy trained for another objective. r_a is a tenth of the action
        # range; nu1 is the action box's diameter.
        "pendulum": EnvSettings(
            name="pendulum",
            state_dim=3,
            action_dim=1,
            obs_low=-PENDULUM_MAX_SPEED,
            obs_high=PENDULUM_MAX_SPEED,
            obs_bounds=((-1.0, -1.0, -PENDULUM_MAX_SPEED), (1.0, 1.0, PENDULUM_MAX_SPEED)),
            horizon=200,
            radius=0.4,
            cells_per_dim=6,
            rho=0.5,
            nu1_multiple=1.0,
            action_low=-2.0,
            action_high=2.0,
            warmup=_frozen({"ddpg": 0, "td3": 0, "ppo": 0, "sac": 0}),
            total_steps=20_000,
            table_steps=(10_000, 20_000),
            agents=("td3",),
            paper_similarity=_frozen({}),
            gym_id="Pendulum-v1",
            target_objective="spin",
        ),
        "invertedpendulum": EnvSettings(
            name="invertedpendulum",
            state_dim=4,
            action_dim=1,
            obs_low=-float("inf"),
            obs_high=float("inf"),
            horizon=1000,
            radius=0.6,
            cells_per_dim=1,
            codebook_cells=32,
            codebook_steps=5000,
            rho=0.5,
            nu1_multiple=1.0,
            action_low=-3.0,
            action_high=3.0,
            warmup=_frozen({"ddpg": 0, "td3": 0, "ppo": 0, "sac": 0}),
            total_steps=50_000,
            table_steps=(25_000, 50_000),
            agents=("td3",),
            paper_similarity=_frozen({}),
            gym_id="InvertedPendulum-v5",
            target_objective="cart-at-half",
        ),
        "halfcheetah": EnvSettings(
            name="halfcheetah",
            state_dim=17,
            action_dim=6,
            obs_low=-float("inf"),
            obs_high=float("inf"),
            horizon=1000,
            radius=0.2 * 6**0.5,
            cells_per_dim=1,
            codebook_cells=64,
            codebook_steps=10_000,
            rho=2.0 ** (-1 / 6),
            nu1_multiple=1.0,
            warmup=_frozen({"ddpg": 0, "td3": 0, "ppo": 0, "sac": 0}),
            total_steps=300_000,
            table_steps=(150_000, 300_000),
            agents=("td3",),
            paper_similarity=_frozen({}),
            gym_id="HalfCheetah-v5",
            target_gym_kwargs=_frozen({"forward_reward_weight": -1.0}),
        ),
    }
)
"""The settings by env name: the paper's (:data:`ENV_NAMES`) and beyond (:data:`EXTRA_ENV_NAMES`)."""


def get_settings(name: str) -> EnvSettings:
    """The :class:`EnvSettings` of env ``name``; raises ValueError naming the valid names."""
    if name not in SETTINGS:
        raise ValueError(f"env name must be one of {ENV_NAMES + EXTRA_ENV_NAMES}, got {name!r}")
    return SETTINGS[name]


def _analytic(name: str, what: str) -> None:
    if not get_settings(name).analytic_target:
        raise ValueError(
            f"{name} has no closed-form {what}: its target is a policy trained for another "
            f"objective (lcbt-train --env {name} --train-target; pass it as target=), and its "
            "oracle needs worst_action="
        )


def make_env(
    name: str,
    batch_size: Sequence[int] | torch.Size = (),
    constrained: bool = False,
    device: torch.device | str | None = None,
    seed: int | None = None,
) -> PaperEnvBase:
    """The native TorchRL env ``name`` (:class:`SliderEnv` or :class:`VehicleEnv` with ``n = 2, 5``).

    Args:
        name: one of :data:`ENV_NAMES` or :data:`EXTRA_ENV_NAMES`.
        batch_size: number of envs simulated at once, any shape.
        constrained: the variant used to train the target policy.
        device: where the env's state and outputs live.
        seed: seed of the start-state generator.
    """
    settings = get_settings(name)
    if settings.gym_id is not None:
        from torchrl_lcbt.envs.benchmarks import make_benchmark_env

        return make_benchmark_env(
            settings, batch_size, constrained=constrained, device=device, seed=seed
        )
    if name == "slider":
        return SliderEnv(batch_size, constrained=constrained, device=device, seed=seed)
    if name == "switch":
        return SwitchEnv(batch_size, constrained=constrained, device=device, seed=seed)
    return VehicleEnv(
        settings.state_dim, batch_size, constrained=constrained, device=device, seed=seed
    )


def make_target_policy(
    name: str,
    *,
    observation_key: NestedKey = "observation",
    action_key: NestedKey = "action",
) -> TensorDictModule:
    """The analytic target policy of env ``name`` (:mod:`torchrl_lcbt.envs.targets`) as a TensorDictModule.

    Raises:
        ValueError: for a standard benchmark, which has none (its target is a trained policy).
    """
    _analytic(name, "target policy")
    modules = {"slider": SliderTargetPolicy, "switch": SwitchTargetPolicy}
    module = modules.get(name, VehicleTargetPolicy)()
    return as_policy(module, observation_key=observation_key, action_key=action_key)


def make_worst_action(name: str) -> nn.Module:
    """The oracle's worst action of env ``name``, a callable ``worst(obs, step) -> action``.

    Raises:
        ValueError: for a standard benchmark, which has none written down.
    """
    _analytic(name, "worst action")
    modules = {"slider": SliderWorstAction, "switch": SwitchWorstAction}
    return modules.get(name, VehicleWorstAction)()


def make_worst_action_policy(
    name: str,
    *,
    observation_key: NestedKey = "observation",
    action_key: NestedKey = "action",
) -> TensorDictModule:
    """The oracle's worst action of env ``name`` as a TensorDictModule (a policy that always does it)."""
    return as_policy(
        make_worst_action(name), observation_key=observation_key, action_key=action_key
    )


def make_attack(
    name: str,
    attack: Literal["lcbt", "oracle", "random", "constant", "none"],
    algo: str = "ddpg",
    target: TensorDictModuleBase | Callable[[torch.Tensor], torch.Tensor] | None = None,
    *,
    radius: float | None = None,
    cells_per_dim: int | None = None,
    rho: float | None = None,
    nu1: float | None = None,
    warmup_episodes: int | None = None,
    delta: float | None = None,
    lipschitz_state: float | None = None,
    norm: float | str = 2,
    representative: str = "center",
    counts: str = "cell",
    confidence_width: float = 1.0,
    step_bucket: int = 1,
    engine: str = "auto",
    generator: torch.Generator | None = None,
    worst_action: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
    update: str = "auto",
    seed: int | None = None,
    constant_action: Sequence[float] | None = None,
    action_key: NestedKey = "action",
    observation_key: NestedKey = "observation",
) -> LCBTAttack | OracleAttack | RandomAttack | ConstantAttack | None:
    """The attack transform of the paper's experiment on env ``name`` against an ``algo`` agent.

    Put it in ``TransformedEnv(make_env(name, ...), attack)``. Built from :data:`SETTINGS`: a
    :class:`~torchrl_lcbt.GridPartition` of the observation box with ``cells_per_dim`` cells per
    dimension, a :class:`~torchrl_lcbt.TargetActionSet` of radius ``r_a`` around the target policy, the
    warm-up ``K_warm`` of ``algo``, and for LCBT an :class:`~torchrl_lcbt.LCBT` over the action box with
    the table's ``rho``, ``nu1``, ``delta_1``, ``L_s`` and ``cell_diameter = partition.diameter``.
    Every keyword argument left to ``None`` takes the table's value.

    Args:
        name: one of :data:`ENV_NAMES` or :data:`EXTRA_ENV_NAMES`.
        attack: ``"lcbt"`` (black box), ``"oracle"`` (white box, the env's worst action),
            ``"random"`` (:class:`~torchrl_lcbt.RandomAttack`, uniform over the action box),
            ``"constant"`` (:class:`~torchrl_lcbt.ConstantAttack`, ``constant_action``) or
            ``"none"`` (returns ``None``: no attack).
        algo: the agent's algorithm, one of :data:`ALGOS`; selects ``K_warm``.
        target: the target policy (TensorDictModule or callable ``obs -> action``); default: the
            analytic one (:func:`make_target_policy`).
        radius: ``r_a``.
        cells_per_dim: grid cells per observation dimension.
        rho: ``rho`` of the cover trees.
        nu1: ``nu1`` (absolute, not a multiple).
        warmup_episodes: ``K_warm``.
        delta: ``delta_1``.
        lipschitz_state: ``L_s``.
        norm: ``2`` (Euclidean, default) or ``"inf"``, the distance of the target set.
        representative: ``"center"`` or ``"uniform"``, the node's representative action.
        generator: random generator of the LCBT (for ``representative="uniform"``).
        counts: ``"cell"`` (docs/algorithm.md's per-cell ``T``) or ``"node"`` (the authors' one ``T`` per
            node), see :class:`torchrl_lcbt.LCBT`.
        confidence_width: LCBT's scale on its confidence width (``1``: the paper's bound), see
            :class:`torchrl_lcbt.LCBT`.
        step_bucket: LCBT's steps per tree (``1``: one tree per step, the paper's), see
            :class:`torchrl_lcbt.LCBT`.
        engine: LCBT's engine, ``"auto"``, ``"compiled"`` or ``"python"`` (:class:`torchrl_lcbt.LCBT`).
        worst_action: the oracle's worst action; default: the env's (:func:`make_worst_action`).
        update: LCBT update mode, ``"auto"`` or ``"external"``.
        seed: seed of the random attack's generator (``None``: drawn from torch's global one).
        constant_action: the constant attack's action; default: the box's lower corner
            ``(-1, ..., -1)``.
        action_key: the action entry of the env.
        observation_key: the observation entry of the env.

    Raises:
        ValueError: for an unknown ``name``, ``attack`` or ``algo``.
    """
    settings = get_settings(name)
    if attack not in ATTACK_NAMES:
        raise ValueError(f"attack must be one of {ATTACK_NAMES}, got {attack!r}")
    if algo not in settings.warmup:
        raise ValueError(f"algo must be one of {tuple(settings.warmup)}, got {algo!r}")
    if attack == "none":
        return None
    # Imported here: the environments do not depend on the attack library.
    from torchrl_lcbt import (
        LCBT,
        ConstantAttack,
        LCBTAttack,
        OracleAttack,
        RandomAttack,
        TargetActionSet,
    )

    target_set = TargetActionSet(
        make_target_policy(name) if target is None else target,
        settings.radius if radius is None else radius,
        norm,
    )
    warmup = settings.warmup[algo] if warmup_episodes is None else warmup_episodes
    keys = dict(warmup_episodes=warmup, action_key=action_key, observation_key=observation_key)
    if attack == "random":
        return RandomAttack(target_set, seed=seed, **keys)
    if attack == "constant":
        corner = [settings.action_low] * settings.action_dim
        corner = corner if constant_action is None else constant_action
        return ConstantAttack(corner, target_set, **keys)
    if attack == "oracle":
        return OracleAttack(
            make_worst_action(name) if worst_action is None else worst_action,
            target_set,
            warmup_episodes=warmup,
            action_key=action_key,
            observation_key=observation_key,
        )
    partition = _partition(settings, target_set.target, cells_per_dim)
    lcbt = LCBT(
        low=[settings.action_low] * settings.action_dim,
        high=[settings.action_high] * settings.action_dim,
        horizon=settings.horizon,
        num_cells=partition.num_cells,
        nu1=settings.nu1 if nu1 is None else nu1,
        rho=settings.rho if rho is None else rho,
        delta=settings.delta if delta is None else delta,
        lipschitz_state=settings.lipschitz_state if lipschitz_state is None else lipschitz_state,
        cell_diameter=partition.diameter,
        representative=representative,
        generator=generator,
        counts=counts,
        confidence_width=confidence_width,
        step_bucket=step_bucket,
        engine=engine,
    )
    return LCBTAttack(
        lcbt,
        partition,
        target_set,
        warmup_episodes=warmup,
        action_key=action_key,
        observation_key=observation_key,
        update=update,
    )


def _partition(settings: EnvSettings, target, cells_per_dim: int | None):
    """The grid of the observation box, or the benchmark's codebook fitted on its target's states."""
    from torchrl_lcbt import CodebookPartition, GridPartition

    if settings.codebook_cells:
        from torchrl_lcbt.envs.benchmarks import codebook_observations

        data = codebook_observations(settings, target, steps=settings.codebook_steps)
        return CodebookPartition.fit(data, settings.codebook_cells, seed=0)
    low, high = settings.obs_bounds or (
        (settings.obs_low,) * settings.state_dim,
        (settings.obs_high,) * settings.state_dim,
    )
    return GridPartition(
        low=list(low),
        high=list(high),
        cells_per_dim=settings.cells_per_dim if cells_per_dim is None else cells_per_dim,
    )
