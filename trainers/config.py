"""The typed configuration of ``lcbt-train`` and the paper's per-environment defaults.

One flat dataclass, CleanRL style: each field's docstring is its ``--help`` line. Fields whose good
value depends on the environment or the algorithm default to ``None`` and are filled in by
:func:`resolve` from the authors' published settings and the paper's Table of settings
(spec, "The paper's settings"); :func:`resolve` is the only place that knows those numbers.
"""

from __future__ import annotations

import dataclasses
import json
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

__all__ = [
    "ALGOS",
    "ATTACKS",
    "ENVS",
    "LOGGERS",
    "RUNTIME_FIELDS",
    "Config",
    "ConfigError",
    "config_diff",
    "load_config",
    "resolve",
    "save_config",
    "target_norm",
    "validate",
]

Algo = Literal["ddpg", "td3", "ppo"]
EnvName = Literal["slider", "vehicle2d", "vehicle5d", "switch"]
AttackName = Literal["none", "oracle", "lcbt", "random", "constant"]
LoggerName = Literal["wandb", "csv", "none"]

ALGOS: tuple[str, ...] = typing.get_args(Algo)
ENVS: tuple[str, ...] = typing.get_args(EnvName)
ATTACKS: tuple[str, ...] = typing.get_args(AttackName)
LOGGERS: tuple[str, ...] = typing.get_args(LoggerName)

RUNTIME_FIELDS = frozenset({"resume", "out", "progress_bar", "num_threads", "flush_denormal"})
"""Fields that may differ between a run and its ``--resume``: how fast a run computes, not what
(``flush_denormal`` changes no value above 1.2e-38)."""


class ConfigError(ValueError):
    """A bad command-line value or run folder; its message is the one line the CLI prints."""


@dataclass
class Config:
    """Train DDPG, TD3 or PPO on one of the paper's environments, optionally under attack."""

    # --- what to run -------------------------------------------------------------------------------
    algo: Algo = "ddpg"
    """Agent algorithm (TorchRL DDPGLoss, TD3Loss or ClipPPOLoss)."""
    env: EnvName = "slider"
    """Environment: Env 1 (slider), Env 2 (vehicle2d) or Env 3 (vehicle5d) of the paper, or switch (the hard case)."""
    attack: AttackName = "none"
    """Attack on the agent's actions: none, oracle (white-box), lcbt (black-box), random or constant (naive)."""
    frames: int | None = None
    """Environment steps to train for (default: the paper's total, 3e5 for slider, 1e6 for vehicles)."""
    seed: int = 0
    """The one seed: torch, numpy, python, the training, evaluation and similarity environments."""
    target: str | None = None
    """A policy file saved by --train-target: target of the attack and of the similarity (default: env's)."""
    train_target: bool = False
    """Train a target policy on the constrained env (no attack) and save it as target_policy.pt."""

    # --- run folder, logging, checkpoints -------------------------------------------------------
    out: str | None = None
    """Run folder (default: runs/<env>-<algo>-<attack>-s<seed>-<time>). Must not hold another run."""
    resume: str | None = None
    """Continue the run saved in this folder from its last checkpoint (same configuration)."""
    logger: LoggerName = "wandb"
    """Metric logger: wandb (offline unless WANDB_MODE is set), csv (TorchRL CSVLogger) or none."""
    wandb_project: str = "torchrl-lcbt"
    """wandb project name."""
    log_interval: int = 1000
    """Log training and attack metrics every this many environment steps."""
    eval_interval: int | None = None
    """Evaluate (eval reward, similarity) every this many steps (default: frames // 10)."""
    eval_episodes: int = 100
    """Episodes of the deterministic trained policy per evaluation (eval/reward)."""
    similarity_steps: int = 100_000
    """Steps N of the final test-phase similarity (spec "Similarity"; the paper uses 1e5)."""
    interval_similarity_steps: int = 10_000
    """Steps N of the similarity measured at each evaluation during training."""
    similarity_envs: int = 100
    """Environments run side by side while measuring similarity (N is split between them)."""
    checkpoint_interval: int = 10_000
    """Save a checkpoint every this many environment steps (and at the end)."""
    progress_bar: bool = True
    """Show a tqdm bar with reward, similarity and attack rate."""
    num_threads: int = 1
    """torch.set_num_threads; 1 is fastest for these small networks and lets runs share cores (0: torch's choice)."""
    flush_denormal: bool = True
    """torch.set_flush_denormal (process-wide): subnormal floats (< 1.2e-38) count as 0 on the CPU, where Adam's decaying moments of dead ReLU units would slow every update (benchmarks/flush_denormal.py)."""
    device: str = "cpu"
    """Torch device of the networks and environments."""

    # --- collection ----------------------------------------------------------------------------------
    num_envs: int = 1
    """Environments stepped side by side by the collector (1 = the paper's single environment)."""
    frames_per_batch: int | None = None
    """Steps collected between two rounds of updates (default: 100; PPO's "update every 100 steps")."""
    init_random_frames: int | None = None
    """Uniformly random steps before learning starts (default: DDPG 10000, TD3 2000 or 500 on vehicle5d, PPO 0)."""

    # --- networks and optimisation ------------------------------------------------------------------
    hidden: tuple[int, ...] | None = None
    """Hidden layer sizes of actor and critic (default: 400 300 for DDPG/TD3, 64 64 for PPO)."""
    actor_lr: float | None = None
    """Actor learning rate (default: DDPG 1e-4, TD3 1e-3, PPO 3e-4)."""
    critic_lr: float | None = None
    """Critic learning rate (default: 1e-3)."""
    gamma: float = 0.99
    """Discount factor."""
    terminal_at_horizon: bool = False
    """Value targets stop at the horizon H (the paper's H-step return) instead of bootstrapping through it."""
    time_input: bool = False
    """DDPG/TD3: actor and critic also see the episode's step h/H (the H-step value depends on it)."""
    max_grad_norm: float | None = None
    """Clip the gradient norm to this value (default: no clipping, as the authors)."""

    # --- off-policy (DDPG, TD3) -----------------------------------------------------------------------
    batch_size: int = 64
    """Replay batch size of DDPG and TD3."""
    buffer_size: int = 1_000_000
    """Replay buffer capacity (capped at --frames)."""
    utd_ratio: float = 1.0
    """Gradient updates per environment step (DDPG, TD3)."""
    tau: float | None = None
    """Polyak coefficient of the target networks (default: DDPG 0.001, TD3 0.005)."""
    ou_theta: float = 0.15
    """DDPG Ornstein-Uhlenbeck exploration noise: theta."""
    ou_sigma: float = 0.5
    """DDPG Ornstein-Uhlenbeck exploration noise: sigma."""
    ou_dt: float = 0.01
    """DDPG Ornstein-Uhlenbeck exploration noise: time step dt (TorchRL and Baselines default)."""
    ou_scale_decay: float = 0.0
    """DDPG OU noise scale (starts at 1): subtracted every --ou-scale-decay-every steps (0: the authors' fixed noise)."""
    ou_scale_decay_every: int = 10_000
    """DDPG OU noise scale: steps between two decays."""
    ou_scale_min: float = 0.0
    """DDPG OU noise scale: floor."""
    expl_noise: float = 0.3
    """TD3 Gaussian exploration noise: initial standard deviation."""
    expl_noise_decay: float = 0.04
    """TD3 exploration noise: subtracted every --expl-noise-decay-every steps."""
    expl_noise_decay_every: int = 10_000
    """TD3 exploration noise: steps between two decays."""
    expl_noise_min: float = 0.02
    """TD3 exploration noise: floor of the standard deviation."""
    policy_noise: float = 0.02
    """TD3 target policy smoothing noise (standard deviation)."""
    noise_clip: float = 0.05
    """TD3 target policy smoothing noise clip."""
    policy_delay: int = 2
    """TD3 actor (and target) update delay, in critic updates."""

    # --- on-policy (PPO) ----------------------------------------------------------------------------
    ppo_epochs: int = 80
    """PPO epochs over each collected batch."""
    ppo_minibatch: int | None = None
    """PPO minibatch size (default: the whole batch, as the authors' PPO)."""
    clip_epsilon: float = 0.2
    """PPO clipping parameter."""
    gae_lambda: float = 0.95
    """PPO GAE lambda (1.0 gives Monte-Carlo returns minus the value baseline)."""
    entropy_coef: float = 0.01
    """PPO entropy bonus coefficient."""
    critic_coef: float = 0.5
    """PPO value loss coefficient."""
    action_std: float = 0.4
    """PPO Gaussian policy: initial fixed action standard deviation."""
    action_std_decay: float = 0.04
    """PPO action std: subtracted every --action-std-decay-every steps."""
    action_std_decay_every: int = 2500
    """PPO action std: steps between two decays."""
    action_std_min: float = 0.01
    """PPO action std floor."""

    # --- attack (None: the env's paper setting, torchrl_lcbt.envs.settings) ---------------------------------------
    radius: float | None = None
    """Target action set radius r_a (default: 0.0625 slider, 0.31 vehicle2d, 0.497 vehicle5d)."""
    cells_per_dim: int | None = None
    """LCBT state partition: grid cells per state dimension (default: 16, 9, 9)."""
    rho: float | None = None
    """LCBT rho (default: 1/2, 1/sqrt(2), 2^(-1/5))."""
    nu1: float | None = None
    """LCBT nu_1 (default: the authors' 4x, 1.5x, 1x the action box diameter)."""
    warmup_episodes: int | None = None
    """Episodes without attack K_warm (default: 0; vehicle5d 50 for DDPG, 100 for TD3)."""
    delta: float | None = None
    """LCBT confidence delta_1 (default: 0.05)."""
    lipschitz_state: float | None = None
    """LCBT Lipschitz constant L_s of the Q-function in the state (default: 1.0)."""
    representative: Literal["center", "uniform"] | None = None
    """LCBT representative action of a node: box centre (spec default) or a uniform sample."""
    counts: Literal["cell", "node"] | None = None
    """LCBT visit counts T: per (node, cell) (spec default) or one per node (the authors' code)."""
    confidence_width: float | None = None
    """LCBT's scale on its confidence width beta (default 1: the paper's bound; <1 explores less)."""
    norm: Literal["2", "inf"] | None = None
    """Distance l of the target action set: Euclidean (2, the paper's) or L-infinity."""


ATTACK_FIELDS = (
    "radius",
    "cells_per_dim",
    "rho",
    "nu1",
    "warmup_episodes",
    "delta",
    "lipschitz_state",
    "representative",
    "counts",
    "confidence_width",
    "norm",
)
"""Config fields forwarded to ``torchrl_lcbt.envs.settings.make_attack`` as overrides when set."""

_TOTAL_FRAMES = {
    "slider": 300_000,
    "vehicle2d": 1_000_000,
    "vehicle5d": 1_000_000,
    "switch": 50_000,
}
_TD3_RANDOM_FRAMES = {"slider": 2000, "vehicle2d": 2000, "vehicle5d": 500, "switch": 2000}


def validate(config: Config) -> None:
    """Raises :class:`ConfigError` (one line) on a value no run could use."""
    for name, choices in (
        ("algo", ALGOS),
        ("env", ENVS),
        ("attack", ATTACKS),
        ("logger", LOGGERS),
    ):
        value = getattr(config, name)
        if value not in choices:
            raise ConfigError(f"--{name} must be one of {', '.join(choices)}, got {value!r}")
    positive = ["num_envs", "log_interval", "checkpoint_interval", "batch_size", "buffer_size"]
    positive += ["eval_episodes", "similarity_steps", "interval_similarity_steps", "ppo_epochs"]
    positive += ["similarity_envs", "policy_delay", "expl_noise_decay_every"]
    positive += ["action_std_decay_every", "ou_scale_decay_every"]
    if config.num_threads < 0:
        raise ConfigError(f"--num-threads must be >= 0, got {config.num_threads}")
    for name in positive:
        if getattr(config, name) <= 0:
            raise ConfigError(
                f"--{name.replace('_', '-')} must be > 0, got {getattr(config, name)}"
            )
    if config.ou_scale_decay < 0:
        raise ConfigError(f"--ou-scale-decay must be >= 0, got {config.ou_scale_decay}")
    if not 0 <= config.ou_scale_min <= 1:
        raise ConfigError(f"--ou-scale-min must be in [0, 1], got {config.ou_scale_min}")
    for name in ("frames", "frames_per_batch", "eval_interval", "ppo_minibatch"):
        value = getattr(config, name)
        if value is not None and value <= 0:
            raise ConfigError(f"--{name.replace('_', '-')} must be > 0, got {value}")
    if config.hidden is not None and (not config.hidden or min(config.hidden) <= 0):
        raise ConfigError(f"--hidden must be positive layer sizes, got {config.hidden}")
    if config.train_target and config.attack != "none":
        raise ConfigError(
            f"--train-target trains on the constrained env without attack, got --attack {config.attack}"
        )
    if config.time_input and config.algo == "ppo":
        raise ConfigError(
            "--time-input is for DDPG and TD3 (their actor and critic), got --algo ppo"
        )
    if config.time_input and config.train_target:
        raise ConfigError(
            "--time-input and --train-target exclude each other (a target policy sees the state only)"
        )
    if config.train_target and config.target is not None:
        raise ConfigError("--train-target and --target exclude each other (train or load a target)")


def resolve(config: Config) -> Config:
    """A copy of ``config`` with every ``None`` default replaced by the paper's value.

    The attack fields stay ``None`` when unset: ``torchrl_lcbt.envs.settings`` owns those defaults.
    """
    validate(config)
    algo, env = config.algo, config.env
    off_policy = algo in ("ddpg", "td3")
    frames = config.frames if config.frames is not None else _TOTAL_FRAMES[env]
    if config.init_random_frames is not None:
        random_frames = config.init_random_frames
    else:
        random_frames = {"ddpg": 10_000, "td3": _TD3_RANDOM_FRAMES[env], "ppo": 0}[algo]
    resolved = dataclasses.replace(
        config,
        # absolute, so that a resumed run finds the same file from any working directory
        target=None if config.target is None else str(Path(config.target).absolute()),
        frames=frames,
        frames_per_batch=_default(config.frames_per_batch, 100),
        init_random_frames=random_frames,
        hidden=tuple(_default(config.hidden, (400, 300) if off_policy else (64, 64))),
        actor_lr=_default(config.actor_lr, {"ddpg": 1e-4, "td3": 1e-3, "ppo": 3e-4}[algo]),
        critic_lr=_default(config.critic_lr, 1e-3),
        tau=_default(config.tau, {"ddpg": 0.001, "td3": 0.005, "ppo": 0.0}[algo]),
        eval_interval=_default(config.eval_interval, max(frames // 10, 1)),
    )
    if config.ppo_minibatch is None and algo == "ppo":
        resolved.ppo_minibatch = resolved.frames_per_batch * config.num_envs
    return resolved


def _default(value, fallback):
    return fallback if value is None else value


def attack_overrides(config: Config) -> dict[str, float | int | str]:
    """The keyword arguments for ``torchrl_lcbt.envs.settings.make_attack`` that the user set."""
    overrides = {name: getattr(config, name) for name in ATTACK_FIELDS}
    overrides = {name: value for name, value in overrides.items() if value is not None}
    if "norm" in overrides:
        overrides["norm"] = target_norm(config)
    return overrides


def target_norm(config: Config) -> int | str:
    """The ``norm`` argument of ``TargetActionSet`` for ``--norm`` (2 unless "inf")."""
    return "inf" if config.norm == "inf" else 2


def config_diff(saved: Config, given: Config) -> list[str]:
    """``"name: saved -> given"`` for every field (runtime fields excepted) that differs."""
    saved_dict, given_dict = _jsonable(saved), _jsonable(given)
    return [
        f"{name}: {saved_dict[name]!r} -> {given_dict[name]!r}"
        for name in saved_dict
        if name not in RUNTIME_FIELDS and saved_dict[name] != given_dict.get(name)
    ]


def _jsonable(config: Config) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(config)))


def save_config(config: Config, path: Path) -> None:
    """Writes the resolved configuration as JSON (atomically)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(dataclasses.asdict(config), indent=2) + "\n")
    tmp.replace(path)


def load_config(path: Path) -> Config:
    """Reads a configuration written by :func:`save_config`."""
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ConfigError(f"cannot read the run configuration {path}: {err}") from None
    names = {f.name for f in dataclasses.fields(Config)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{path} has fields this version does not know: {', '.join(unknown)}")
    if data.get("hidden") is not None:
        data["hidden"] = tuple(data["hidden"])
    return Config(**data)
