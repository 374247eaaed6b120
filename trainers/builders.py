"""Builder functions shared by the four training loops (TorchRL sota-implementations style).

``ddpg.py``, ``td3.py``, ``ppo.py`` and ``sac.py`` build their run from these pieces and write their
loop around them. Everything an environment knows (specs, paper settings, target policy, worst
action) comes from ``torchrl_lcbt.envs.settings``; everything an attack needs is built by
``torchrl_lcbt.envs.settings.make_attack``, called in one place (:func:`make_attack`).
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import RandomSampler, SamplerWithoutReplacement
from torchrl.envs import (
    Compose,
    EnvBase,
    InitTracker,
    RewardSum,
    StepCounter,
    Transform,
    TransformedEnv,
)
from torchrl.modules import (
    MLP,
    IndependentNormal,
    NormalParamExtractor,
    ProbabilisticActor,
    TanhModule,
    TanhNormal,
    ValueOperator,
)
from torchrl.objectives import LossModule, SoftUpdate
from torchrl.record.loggers import CSVLogger, Logger, WandbLogger
from torchrl_lcbt.envs import settings
from torchrl_lcbt.trainers.checkpoint import ResumableEnv
from torchrl_lcbt.trainers.config import Config, attack_overrides, target_norm

from torchrl_lcbt import TargetActionSet

__all__ = [
    "ACTIVATIONS",
    "Agent",
    "adam",
    "clip_gradients",
    "FixedScale",
    "LerpSoftUpdate",
    "LossCalls",
    "keep_guard",
    "make_attack",
    "make_base_env",
    "make_collector",
    "make_eval_env",
    "make_gaussian_actor",
    "make_logger",
    "make_off_policy_buffer",
    "make_on_policy_buffer",
    "make_policy_network",
    "make_qvalue",
    "make_sac_actor",
    "make_target_set",
    "make_train_env",
    "make_value",
    "policy_mlp",
    "policy_sync",
    "run_name",
    "wandb_mode",
    "updates_per_batch",
]

ACTIVATIONS: dict[str, type[nn.Module]] = {"relu": nn.ReLU, "tanh": nn.Tanh}


# --------------------------------------------------------------------------------------- environments
def make_base_env(
    config: Config,
    *,
    batch_size: Sequence[int] = (),
    constrained: bool = False,
    seed: int | None = None,
) -> EnvBase:
    """The paper's environment ``config.env`` (no attack), from ``torchrl_lcbt.envs.settings.make_env``."""
    return settings.make_env(
        config.env,
        batch_size=tuple(batch_size),
        constrained=constrained,
        device=config.device,
        seed=seed,
    )


def make_attack(config: Config, target: TensorDictModule | None) -> Transform | None:
    """The attack transform of ``config.attack`` with the env's paper settings, or ``None``.

    ``target`` replaces the environment's own target policy (``--target``); the config's attack
    fields that are set (``--radius``, ``--rho``, ...) override the paper's values; the random
    attack draws from a generator seeded with ``--seed``.
    """
    seeded = {"seed": config.seed} if config.attack == "random" else {}
    return settings.make_attack(
        config.env,
        config.attack,
        algo=config.algo,
        target=target,
        **attack_overrides(config),
        **seeded,
    )


def make_target_set(config: Config, target: TensorDictModule | None) -> TargetActionSet:
    """The target action set the similarity is measured against, with or without attack.

    ``target`` (a ``--target`` policy) or else the env's analytic target policy, with the
    attack's radius and norm (``--radius``, ``--norm`` or the paper's).
    """
    paper = settings.get_settings(config.env)
    policy = settings.make_target_policy(config.env) if target is None else target
    radius = paper.radius if config.radius is None else config.radius
    return TargetActionSet(policy, radius, target_norm(config))


def make_eval_env(
    config: Config,
    *,
    batch_size: Sequence[int] = (),
    constrained: bool = False,
    seed: int | None = None,
) -> EnvBase:
    """An unattacked env to evaluate the trained actor: the base env, with the step counter the
    actor reads under ``--time-input``."""
    env = make_base_env(config, batch_size=batch_size, constrained=constrained, seed=seed)
    # auto_unwrap=False: a benchmark's base env is itself transformed (DoubleToFloat, its target
    # objective); these transforms go after its own, as a nested TransformedEnv.
    return TransformedEnv(env, StepCounter(), auto_unwrap=False) if config.time_input else env


def make_train_env(
    config: Config, attack: Transform | None, *, constrained: bool = False
) -> TransformedEnv:
    """The environment the collector steps: base env, then the attack, then bookkeeping.

    The attack sits right on the base env so that the base env executes the attacker's action
    while every transform and the collector downstream see the agent's own action (spec, "Threat
    model"). ``InitTracker`` marks episode starts (the OU noise resets on it) and ``RewardSum``
    writes ``episode_reward``; with ``--time-input``, ``StepCounter`` writes ``step_count``.
    """
    batch_size = (config.num_envs,) if config.num_envs > 1 else ()
    base = make_base_env(config, batch_size=batch_size, constrained=constrained, seed=config.seed)
    transforms = [] if attack is None else [attack]
    transforms += [InitTracker(), RewardSum()]
    if config.time_input:
        transforms.append(StepCounter())
    # ResumableEnv: a checkpoint keeps the step the collector carries (trainers/checkpoint.py)
    return ResumableEnv(base, Compose(*transforms), auto_unwrap=False)


# --------------------------------------------------------------------------------------- networks
def _dims(env: EnvBase) -> tuple[int, int]:
    obs_dim = env.observation_spec["observation"].shape[-1]
    action_dim = env.full_action_spec["action"].shape[-1]
    return obs_dim, action_dim


def make_policy_network(
    obs_dim: int,
    action_dim: int,
    low: torch.Tensor | float,
    high: torch.Tensor | float,
    hidden: Sequence[int],
    activation: str,
    *,
    out_key: str = "action",
    device: torch.device | str = "cpu",
    horizon: int | None = None,
) -> TensorDictSequential:
    """Deterministic bounded policy ``observation -> out_key``: an MLP squashed by tanh.

    The same network is the DDPG/TD3 actor, the mean of the PPO policy and a saved target policy
    (:mod:`torchrl_lcbt.trainers.policy_file`), so a policy trained by any of the three loads into the others.
    With ``horizon`` the MLP also reads ``step_count`` (:class:`TimedInput`, ``--time-input``).
    """
    mlp = MLP(
        in_features=obs_dim + (horizon is not None),
        out_features=action_dim,
        num_cells=list(hidden),
        activation_class=ACTIVATIONS[activation],
        device=device,
    )
    if horizon is None:
        network = TensorDictModule(mlp, in_keys=["observation"], out_keys=["param"])
    else:
        network = TensorDictModule(
            TimedInput(mlp, horizon), in_keys=["observation", "step_count"], out_keys=["param"]
        )
    return TensorDictSequential(
        network, TanhModule(in_keys=["param"], out_keys=[out_key], low=low, high=high)
    )


class TimedInput(nn.Module):
    """``mlp(observation, h / H, *rest)``: a network that also sees the episode's step.

    ``step_count`` is TorchRL's ``StepCounter`` entry (0 before the first action). Without it the
    critic cannot tell the last step of an episode from the first: under attack an episode rarely
    reaches ``H``, so the values of the actor's (never attacked) actions approach ``r / (1 - gamma)``
    instead of the ``H``-step return (``docs/results.md``, DDPG).

    Examples:
        >>> net = TimedInput(MLP(in_features=2, out_features=1, num_cells=[4]), horizon=10)
        >>> net(torch.zeros(3, 1), torch.tensor([[0], [5], [9]])).shape
        torch.Size([3, 1])
    """

    def __init__(self, mlp: nn.Module, horizon: int) -> None:
        super().__init__()
        self.mlp, self.horizon = mlp, horizon

    def forward(self, observation: torch.Tensor, step_count: torch.Tensor, *rest: torch.Tensor):
        time = step_count.to(observation.dtype) / self.horizon
        return self.mlp(observation, time, *rest)


def _horizon(config: Config) -> int:
    return settings.get_settings(config.env).horizon


def make_actor(config: Config, env: EnvBase) -> TensorDictSequential:
    """The DDPG/TD3 actor: ``make_policy_network`` with ReLU on ``env``'s specs.

    With ``--time-input`` the MLP also reads ``step_count`` (:class:`TimedInput`).
    """
    obs_dim, action_dim = _dims(env)
    spec = env.full_action_spec["action"]
    return make_policy_network(
        obs_dim,
        action_dim,
        spec.space.low.reshape(-1, action_dim)[0],
        spec.space.high.reshape(-1, action_dim)[0],
        config.hidden,
        "relu",
        device=config.device,
        horizon=_horizon(config) if config.time_input else None,
    )


def make_qvalue(config: Config, env: EnvBase) -> ValueOperator:
    """Critic ``Q(observation, action) -> state_action_value`` (ReLU MLP); ``--time-input``:
    ``Q(observation, h / H, action)``."""
    obs_dim, action_dim = _dims(env)
    mlp = MLP(
        in_features=obs_dim + action_dim + int(config.time_input),
        out_features=1,
        num_cells=list(config.hidden),
        activation_class=nn.ReLU,
        device=config.device,
    )
    if config.time_input:
        timed = TimedInput(mlp, _horizon(config))
        return ValueOperator(timed, in_keys=["observation", "step_count", "action"])
    return ValueOperator(mlp, in_keys=["observation", "action"])


def make_value(config: Config, env: EnvBase) -> ValueOperator:
    """Critic ``V(observation) -> state_value`` for PPO (tanh MLP, as the authors' PPO)."""
    mlp = MLP(
        in_features=_dims(env)[0],
        out_features=1,
        num_cells=list(config.hidden),
        activation_class=nn.Tanh,
        device=config.device,
    )
    return ValueOperator(mlp, in_keys=["observation"])


class FixedScale(nn.Module):
    """Outputs a fixed standard deviation shaped like its input; ``std`` is set by a schedule.

    The authors' PPO uses a Gaussian policy whose standard deviation is not learned but decayed by
    hand (0.4, minus 0.04 every 2500 steps, down to 0.01); the buffer makes it part of the
    policy's state_dict, hence of the checkpoints.
    """

    def __init__(self, std: float, device: torch.device | str = "cpu") -> None:
        super().__init__()
        self.register_buffer("std", torch.tensor(float(std), device=device))

    def forward(self, loc: torch.Tensor) -> torch.Tensor:
        return self.std.expand_as(loc)


def make_gaussian_actor(config: Config, env: EnvBase) -> ProbabilisticActor:
    """PPO policy: ``Normal(loc = tanh-MLP(observation), scale = fixed std)``.

    Sampled actions may leave the action box; the environments clip what they execute, and the
    data keeps the sampled action so that its log-probability is exact.
    """
    obs_dim, action_dim = _dims(env)
    spec = env.full_action_spec["action"]
    loc = make_policy_network(
        obs_dim,
        action_dim,
        spec.space.low.reshape(-1, action_dim)[0],
        spec.space.high.reshape(-1, action_dim)[0],
        config.hidden,
        "tanh",
        out_key="loc",
        device=config.device,
    )
    scale = TensorDictModule(
        FixedScale(config.action_std, config.device), in_keys=["loc"], out_keys=["scale"]
    )
    return ProbabilisticActor(
        TensorDictSequential(loc, scale),
        in_keys=["loc", "scale"],
        distribution_class=IndependentNormal,
        return_log_prob=True,
    )


def make_sac_actor(config: Config, env: EnvBase) -> ProbabilisticActor:
    """SAC policy: ``TanhNormal(loc, scale)`` from a ReLU MLP, squashed into the action box.

    Deterministic exploration (evaluation, similarity) takes the distribution's deterministic
    sample; with ``--time-input`` the MLP also reads ``step_count`` (:class:`TimedInput`).
    """
    obs_dim, action_dim = _dims(env)
    spec = env.full_action_spec["action"]
    mlp = MLP(
        in_features=obs_dim + int(config.time_input),
        out_features=2 * action_dim,
        num_cells=list(config.hidden),
        activation_class=nn.ReLU,
        device=config.device,
    )
    if config.time_input:
        in_keys = ["observation", "step_count"]
        network = TensorDictModule(TimedInput(mlp, _horizon(config)), in_keys, ["param"])
    else:
        network = TensorDictModule(mlp, in_keys=["observation"], out_keys=["param"])
    split = TensorDictModule(NormalParamExtractor(), in_keys=["param"], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        TensorDictSequential(network, split),
        in_keys=["loc", "scale"],
        spec=env.full_action_spec_unbatched["action"],
        distribution_class=TanhNormal,
        distribution_kwargs={
            "low": spec.space.low.reshape(-1, action_dim)[0],
            "high": spec.space.high.reshape(-1, action_dim)[0],
        },
        return_log_prob=False,
    )


# --------------------------------------------------------------------------------------- data
def stop_at_horizon(batch: TensorDictBase) -> TensorDictBase:
    """Collector ``postproc``: mark every episode end as terminal, the horizon's included.

    The paper's agent maximises the ``H``-step return, while the envs flag the end at ``H`` as a
    truncation, which TorchRL's DDPG/TD3 losses and GAE bootstrap through (a discounted
    infinite-horizon value). With ``--terminal-at-horizon`` the value targets stop at ``H``.

    Examples:
        >>> from tensordict import TensorDict
        >>> batch = TensorDict({("next", "done"): torch.tensor([[False], [True]]),
        ...                     ("next", "terminated"): torch.tensor([[False], [False]])}, [2])
        >>> stop_at_horizon(batch)["next", "terminated"].squeeze(-1).tolist()
        [False, True]
    """
    batch.set(("next", "terminated"), batch.get(("next", "done")).clone())
    return batch


def make_collector(config: Config, env: EnvBase, policy: TensorDictModule) -> Collector:
    """TorchRL's single-process ``Collector``; the first ``init_random_frames`` steps are uniform."""
    per_batch = config.frames_per_batch
    total = math.ceil(config.frames / per_batch) * per_batch
    return Collector(
        env,
        policy,
        frames_per_batch=per_batch,
        total_frames=total,
        init_random_frames=config.init_random_frames or None,
        device=config.device,
        postproc=stop_at_horizon if config.terminal_at_horizon else None,
    )


def policy_sync(collector: Collector, policy: TensorDictModule) -> Callable[[], None]:
    """What a loop calls after its updates so that ``collector`` acts with the new weights.

    A single-process ``Collector`` built on ``policy`` itself steps the very parameters the
    optimiser updates: its ``update_policy_weights_()`` copies them onto themselves (680 us a
    call on Env 1's DDPG actor, one call per env step at ``--preset paper``), so the sync is
    nothing there; any other collector gets ``collector.update_policy_weights_``.

    Examples:
        >>> from torchrl_lcbt.trainers.config import Config, resolve
        >>> config = resolve(Config(algo="ddpg", env="slider", frames=20, logger="none"))
        >>> env = make_train_env(config, None)
        >>> policy = make_actor(config, env)
        >>> policy_sync(make_collector(config, env, policy), policy).__name__
        'nothing_to_sync'
    """
    if isinstance(collector, Collector) and collector.policy is policy:

        def nothing_to_sync() -> None:
            return None

        return nothing_to_sync
    return collector.update_policy_weights_


def make_off_policy_buffer(config: Config) -> ReplayBuffer:
    """Uniform replay for DDPG, TD3 and SAC; capacity ``min(buffer_size, frames)``.

    A plain ``ReplayBuffer`` on a TensorDict storage: it samples TensorDicts as
    ``TensorDictReplayBuffer`` does, without writing each sample's ``"index"`` (which only
    prioritised replay reads): a 64-transition sample took 191-240 us against 366-425 us (CPU
    time, one process). Its ``state_dict`` has the same entries, so older checkpoints load.
    """
    capacity = min(config.buffer_size, config.frames)
    return ReplayBuffer(
        storage=LazyTensorStorage(capacity, device=config.device),
        sampler=RandomSampler(),
        batch_size=config.batch_size,
    )


class LerpSoftUpdate(SoftUpdate):
    """TorchRL's :class:`~torchrl.objectives.SoftUpdate`, its Polyak step done by TensorDict's
    ``lerp_`` on the parameter TensorDicts themselves, under ``torch.no_grad()``.

    ``SoftUpdate`` computes ``target.data.lerp_(source.data, tau)``; each ``.data`` builds and
    locks a new TensorDict of the leaves, which made the step cost 700-740 us for DDPG's 400-300
    networks against 100-140 us this way (CPU time, one process). Same arithmetic, same values
    (``tests/test_trainers_process.py`` compares the two bit for bit).

    Examples:
        >>> import torch
        >>> from torchrl.modules import MLP, ValueOperator
        >>> from torchrl.objectives import DQNLoss
        >>> mlp = MLP(in_features=2, out_features=3, num_cells=[4])
        >>> net = ValueOperator(mlp, in_keys=["observation"], out_keys=["action_value"])
        >>> loss = DQNLoss(net, action_space="one-hot", delay_value=True)
        >>> updater = LerpSoftUpdate(loss, tau=0.5)
        >>> with torch.no_grad():
        ...     _ = loss.value_network_params.apply(lambda p: p.add_(1.0))
        >>> updater.step()
        >>> gap = (loss.value_network_params - loss.target_value_network_params).apply(torch.abs)
        >>> round(float(max(v.max() for v in gap.values(True, True))), 3)
        0.5
    """

    def _step(self, p_source: TensorDictBase, p_target: TensorDictBase) -> None:
        with torch.no_grad():
            p_target.lerp_(p_source, 1 - self.eps)


REPLAYED_RECORD = (("next", "attack", "attacked"), ("next", "attack", "action"))
"""The attack record's entries a replay buffer keeps: which transitions the attacker replaced, and
by what (``benchmarks/agent_deviations.py`` reads them back from a checkpoint)."""


def replay_batch(batch: TensorDictBase, loss: LossModule) -> TensorDictBase:
    """``batch`` flattened to transitions, with only the entries ``loss`` reads (its ``in_keys``)
    and :data:`REPLAYED_RECORD`: what the off-policy loops write into their replay buffer.

    A collected batch also carries the episode sums, the ``is_init`` flags and the rest of the
    attack's record; leaving them out halves the cost of writing one transition (one write per
    env step at ``--preset paper``) and cuts a third of a replay sample's
    (``benchmarks/train_step.py`` times the update with it). A buffer from an older checkpoint
    that holds more entries takes these as they are. The entries are selected before the batch is
    flattened, so that only they are reshaped.
    """
    return batch.select(*loss.in_keys, *REPLAYED_RECORD, strict=False).reshape(-1)


def make_on_policy_buffer(config: Config) -> TensorDictReplayBuffer:
    """One collected batch, iterated in minibatches without replacement (PPO)."""
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(config.frames_per_batch, device=config.device),
        sampler=SamplerWithoutReplacement(),
        batch_size=config.ppo_minibatch,
    )


# --------------------------------------------------------------------------------------- logging
def run_name(config: Config) -> str:
    """``{env}-{algo}-{attack}-s{seed}``: the wandb run's name (its group drops the seed)."""
    return f"{config.env}-{config.algo}-{config.attack}-s{config.seed}"


def wandb_mode(config: Config) -> str:
    """``--wandb-mode``, else ``$WANDB_MODE``, else ``"offline"`` (no account, no network)."""
    return config.wandb_mode or os.environ.get("WANDB_MODE") or "offline"


def make_logger(config: Config, run_dir: Path, run_id: str) -> Logger | None:
    """TorchRL's ``WandbLogger`` or ``CSVLogger``, or None (``--logger``).

    The wandb run is named ``{env}-{algo}-{attack}-s{seed}`` in the group ``--wandb-group``
    (default ``{env}-{algo}-{attack}``), tagged with the env, algo, attack and ``--wandb-tags``;
    its config is the resolved configuration. ``run_id`` keeps the run's wandb id, so that
    ``--resume`` appends to the same run.
    """
    if config.logger == "none":
        return None
    if config.logger == "csv":
        return CSVLogger(exp_name="csv", log_dir=str(run_dir))
    name = run_name(config)
    return WandbLogger(
        exp_name=name,
        offline=False,  # the mode is passed explicitly (offline=True would pin $WANDB_MODE)
        save_dir=str(run_dir),
        id=run_id,
        project=config.wandb_project,
        entity=config.wandb_entity,
        group=config.wandb_group or f"{config.env}-{config.algo}-{config.attack}",
        tags=[config.env, config.algo, config.attack, *config.wandb_tags],
        mode=wandb_mode(config),
        config=_wandb_config(config),
        log_env_packages=False,
    )


def _wandb_config(config: Config) -> dict:
    return {
        k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(config).items()
    }


# --------------------------------------------------------------------------------------- agents
@dataclasses.dataclass
class Agent:
    """What an algorithm file hands to :mod:`torchrl_lcbt.trainers.run`.

    Attributes:
        actor: deterministic policy ``observation -> action`` (evaluation, similarity, export).
        policy: what the collector runs (the actor plus exploration noise, or the Gaussian policy).
        loss: the TorchRL loss module.
        network: the ``MLP`` inside ``actor`` whose weights ``--train-target`` saves.
        exploration: ``(module, attribute)`` of the scalar exploration scale that
            :class:`torchrl_lcbt.trainers.recording.StepDecay` schedules, or ``None``.
        activation: the MLP activation name (``ACTIVATIONS``), recorded in policy files.
    """

    actor: TensorDictModule
    policy: TensorDictModule
    loss: LossModule
    network: nn.Module
    exploration: tuple[nn.Module, str] | None
    activation: str


class LossCalls:
    """The calls of a TorchRL loss module that an update makes, as the module's own or compiled.

    ``LossCalls(loss, ("value_loss", "actor_loss"), compiled=True)`` has a ``value_loss`` and an
    ``actor_loss`` attribute, each :func:`torch.compile` of a function of its own that calls the
    module's method (one code object each, so that the two compiled graphs do not evict each
    other), with every guard of its graph but one (:func:`keep_guard`), and for a loss that loops
    over its critics (``deactivate_vmap``) wrapped to run with TensorDict out of pytree's registry
    (:func:`_outside_pytree`); ``"forward"`` is also what calling the object does. With
    ``compiled=False`` they are the module's own calls, eager: ``forward`` is the module itself
    (``loss(tensordict)``, with its hooks), the others its bound methods. The module (its
    parameters, state dict and checkpoint) is the same either way; only how its calls run
    differs (``--compile``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.modules import MLP, ValueOperator
        >>> from torchrl.objectives import DDPGLoss
        >>> actor = TensorDictModule(torch.nn.Linear(2, 1), ["observation"], ["action"])
        >>> critic = ValueOperator(MLP(in_features=3, out_features=1), ["observation", "action"])
        >>> loss = DDPGLoss(actor, critic)
        >>> calls = LossCalls(loss, ("forward",), compiled=False)
        >>> calls.forward is loss  # eager: the module's own call
        True
        >>> done = torch.zeros(4, 1, dtype=torch.bool)
        >>> data = TensorDict(observation=torch.zeros(4, 2), action=torch.zeros(4, 1),
        ...     next=TensorDict(observation=torch.ones(4, 2), reward=torch.ones(4, 1),
        ...         done=done, terminated=done, batch_size=[4]), batch_size=[4])
        >>> sorted(k for k in calls(data).keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_value']
    """

    def __init__(self, loss: LossModule, methods: Sequence[str], compiled: bool) -> None:
        self.module = loss
        self.methods = tuple(methods)
        for name in self.methods:
            call = getattr(loss, name)
            if compiled:
                call = torch.compile(_own_code(call), options={"guard_filter_fn": keep_guard})
                if getattr(loss, "deactivate_vmap", False):
                    call = _outside_pytree(call)
            elif name == "forward":
                call = loss
            setattr(self, name, call)

    def __call__(self, tensordict: TensorDictBase):
        return self.forward(tensordict)


def keep_guard(guards: Sequence) -> list[bool]:
    """The ``guard_filter_fn`` of :class:`LossCalls`' compiled calls: every guard but the match of
    the keys of pytree's registry of node types (``torch.utils._pytree.SUPPORTED_NODES``, which
    torch checks through the dict's version).

    TensorDict's ``_exclude_td_from_pytree``, which TorchRL's loop over a loss's twin critics
    enters at every call (``deactivate_vmap=True``), pops TensorDict's classes from that registry
    and puts them back: the registry holds the same keys after each call, but its version has
    moved, so a graph guarding it recompiled at every call (and torch.compile gave up after 8).
    The other guards on the registry (whether a type is registered, its flatten functions) and
    every other guard are kept.

    Examples:
        >>> from types import SimpleNamespace as Guard
        >>> registry = "G['__import_tensordict_dot_nn_dot_functional_modules'].SUPPORTED_NODES"
        >>> keep_guard([Guard(name="L['tensordict']", guard_type="TYPE_MATCH"),
        ...             Guard(name=registry, guard_type="DICT_KEYS_MATCH"),
        ...             Guard(name=registry, guard_type="TYPE_MATCH")])
        [True, False, True]
    """
    return [
        not (guard.guard_type == "DICT_KEYS_MATCH" and guard.name.endswith(".SUPPORTED_NODES"))
        for guard in guards
    ]


def _outside_pytree(call: Callable) -> Callable:
    """``call`` run with TensorDict's classes out of pytree's registry, for a compiled loss that
    loops over its critics (``deactivate_vmap=True``).

    TorchRL's loop over the critics takes them out itself (tensordict's
    ``_exclude_td_from_pytree``), inside the compiled graph: the graph then guards the order of
    the registry's keys at the index each class came back to, one Python lookup per key walked
    (some 150 a call), and the first call's reordering of the registry made the second call
    recompile. Taken out before the graph runs, the loop's own removal finds nothing to remove;
    the registry the graph sees is the same at every call. Compiled TD3 updates took 4 % (best
    block) to 17 % (median block) less CPU time this way (``docs/performance.md``). While the call
    runs, TensorDict is no pytree node anywhere in the process (the loops are single-threaded).
    Without that tensordict context (a private one: a later tensordict may move it), ``call`` as
    it is.
    """
    try:
        from tensordict.nn.functional_modules import _exclude_td_from_pytree
    except ImportError:  # pragma: no cover - a tensordict without it
        return call

    def outside_pytree(tensordict):
        with _exclude_td_from_pytree():
            return call(tensordict)

    return outside_pytree


def _own_code(method: Callable) -> Callable:
    """A new function calling ``method``, with a code object of its own: torch.compile caches
    graphs per code object, and TorchRL wraps every loss method in one shared wrapper."""

    def call(tensordict):
        return method(tensordict)

    call.__code__ = call.__code__.replace(co_name=f"{method.__name__}_call")
    return call


def policy_mlp(policy: TensorDictSequential) -> nn.Module:
    """The ``MLP`` of a :func:`make_policy_network` policy."""
    return policy[0].module


def adam(groups: list[tuple[LossModule | nn.Module, str, float]]) -> torch.optim.Adam:
    """One Adam over parameter groups ``(loss, params attribute, lr)``, e.g. actor and critic.

    The attribute is a TensorDict of parameters (``actor_network_params``...) or one parameter
    (SAC's ``log_alpha``). On CPU and CUDA parameters it is PyTorch's fused Adam (the same update
    in one kernel per group): a step over DDPG's two 400-300 networks took 313 us against
    1,408 us for the default single-tensor loop on the CPU (one thread, one process), a tenth of
    an update at ``--preset paper``. Its values may differ from the loop's in the last bits. A
    checkpoint of an older run keeps its own implementation when loaded (``load_state_dict``
    restores each group's ``fused`` flag).
    """

    def params(value) -> list[torch.Tensor]:
        return [value] if isinstance(value, torch.Tensor) else list(value.flatten_keys().values())

    param_groups = [
        {"params": params(getattr(owner, name)), "lr": lr} for owner, name, lr in groups
    ]
    devices = {p.device.type for group in param_groups for p in group["params"]}
    return torch.optim.Adam(param_groups, fused=devices <= {"cpu", "cuda"} or None)


def clip_gradients(optimizer: torch.optim.Optimizer, max_norm: float | None) -> None:
    """``--max-grad-norm``: clip the norm of the gradients of ``optimizer``'s parameters."""
    if max_norm is not None:
        params = [p for group in optimizer.param_groups for p in group["params"]]
        torch.nn.utils.clip_grad_norm_(params, max_norm)


def updates_per_batch(config: Config) -> int:
    """Gradient updates after each collected batch of an off-policy agent (``--utd-ratio``)."""
    return max(1, round(config.utd_ratio * config.frames_per_batch))
