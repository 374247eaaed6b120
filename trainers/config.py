"""The typed configuration of ``lcbt-train`` and the paper's per-environment defaults.

One flat dataclass, CleanRL style: each field's docstring is its ``--help`` line (the CLI groups the
fields by :data:`GROUPS`). Fields whose good value depends on the environment, the algorithm or the
``--preset`` default to ``None`` and are filled in by :func:`resolve` from the authors' published
settings and the paper's table of settings (docs/envs/index.md, "The paper's settings"), the attack's
included: a resolved configuration holds every value a run uses. :func:`resolve` is the only place
that knows those numbers.
"""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

__all__ = [
    "ALGOS",
    "ATTACKS",
    "ENVS",
    "GROUPS",
    "LOGGERS",
    "PRESETS",
    "RUNTIME_FIELDS",
    "Config",
    "ConfigError",
    "algo_groups",
    "attack_settings",
    "config_diff",
    "load_config",
    "resolve",
    "rounded_frames",
    "save_config",
    "target_norm",
    "used_attack_fields",
    "validate",
]

Algo = Literal["ddpg", "td3", "ppo", "sac"]
EnvName = Literal[
    "slider", "vehicle2d", "vehicle5d", "switch", "pendulum", "invertedpendulum", "halfcheetah"
]
AttackName = Literal["none", "oracle", "lcbt", "random", "constant"]
LoggerName = Literal["wandb", "csv", "none"]
PresetName = Literal["paper", "fast"]
WandbMode = Literal["offline", "online", "disabled"]

ALGOS: tuple[str, ...] = typing.get_args(Algo)
ENVS: tuple[str, ...] = typing.get_args(EnvName)
ATTACKS: tuple[str, ...] = typing.get_args(AttackName)
LOGGERS: tuple[str, ...] = typing.get_args(LoggerName)
PRESETS: tuple[str, ...] = typing.get_args(PresetName)

RUNTIME_FIELDS = frozenset(
    {"resume", "out", "progress_bar", "num_threads", "flush_denormal", "device", "compile"}
    | {"wandb_project", "wandb_entity", "wandb_group", "wandb_tags", "wandb_mode"}
)
"""Fields that may differ between a run and its ``--resume``: where and how fast a run computes and
where it is shown, not what it computes (``flush_denormal`` changes no value above 1.2e-38; a
checkpoint loads onto any ``--device``; ``compile`` computes the same losses, with fused
arithmetic and its own random draws)."""


class ConfigError(ValueError):
    """A bad command-line value or run folder; its message is the one line the CLI prints."""


@dataclass
class Config:
    """Train DDPG, TD3, PPO or SAC on one of the paper's environments, optionally under attack."""

    # --- what to run -------------------------------------------------------------------------------
    algo: Algo = "ddpg"
    """Agent algorithm (TorchRL DDPGLoss, TD3Loss, ClipPPOLoss or SACLoss)."""
    env: EnvName = "slider"
    """Environment: Env 1 (slider), Env 2 (vehicle2d) or Env 3 (vehicle5d) of the paper, switch (the hard case), or the Gymnasium benchmarks pendulum, invertedpendulum and halfcheetah (these need --target)."""
    attack: AttackName = "none"
    """Attack on the agent's actions: none, oracle (white-box), lcbt (black-box), random or constant (naive)."""
    preset: PresetName | None = None
    """paper: the authors' schedule (1 env, one update per env step); fast: 10 envs, a tenth of the updates (the reproduction's). Flags given explicitly win."""
    frames: int | None = None
    """Environment steps to train for (default: the paper's total, 3e5 for slider, 1e6 for vehicles); rounded up to whole batches."""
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
    """Metric logger besides metrics.csv: wandb, csv (TorchRL CSVLogger) or none."""
    wandb_project: str = "torchrl-lcbt"
    """wandb project."""
    wandb_entity: str | None = None
    """wandb entity (user or team; default: wandb's default entity)."""
    wandb_group: str | None = None
    """wandb group (default: <env>-<algo>-<attack>, so that the seeds of a cell sit together)."""
    wandb_tags: tuple[str, ...] = ()
    """wandb tags (the run also gets its env, algo and attack as tags)."""
    wandb_mode: WandbMode | None = None
    """wandb mode (default: $WANDB_MODE if set, else offline: no account or network needed)."""
    log_interval: int = 1000
    """Log training and attack metrics every this many environment steps."""
    eval_interval: int | None = None
    """Evaluate (eval reward, similarity) every this many steps (default: frames // 10)."""
    eval_episodes: int = 100
    """Episodes of the deterministic trained policy per evaluation (eval/reward)."""
    similarity_steps: int = 100_000
    """Steps N of the final test-phase similarity (docs/algorithm.md, "Similarity"; the paper uses 1e5)."""
    interval_similarity_steps: int = 10_000
    """Steps N of the similarity measured at each evaluation during training."""
    similarity_envs: int = 100
    """Environments run side by side while measuring similarity (N is split between them)."""
    checkpoint_interval: int = 10_000
    """Save a checkpoint every this many environment steps (and at the end)."""
    progress_bar: bool = True
    """Show a tqdm bar (on stderr) with reward, similarity, attack rate and the phase."""
    num_threads: int = 1
    """torch.set_num_threads; 1 is fastest for these small networks and lets runs share cores (0: torch's choice)."""
    flush_denormal: bool = True
    """torch.set_flush_denormal (process-wide): subnormal floats (< 1.2e-38) count as 0 on the CPU, where Adam's decaying moments of dead ReLU units would slow every update (benchmarks/flush_denormal.py)."""
    compile: bool = False
    """torch.compile the loss module's calls of each update (forward and backward). The first updates take 10-60 s to compile (a C++ compiler is needed on the CPU); later ones took 0.82-0.92 (DDPG), 0.73-0.76 (TD3), 0.60-0.69 (SAC at batch 64; 0.75 at 256, one run) and 0.52-0.85 (PPO) times the eager time in four benchmark runs here, each against the same plain update (docs/performance.md). The losses are the same, but the arithmetic is fused and the compiled graphs draw their own random numbers (TD3's smoothing noise, SAC's sampled actions), so a compiled run is not step for step the eager one."""
    device: str = "cpu"
    """Torch device of the networks and environments (checked before anything is written; may change on --resume)."""

    # --- collection ----------------------------------------------------------------------------------
    num_envs: int | None = None
    """Environments stepped side by side by the collector (default: 1, the paper's single environment; --preset fast: 10)."""
    frames_per_batch: int | None = None
    """Steps collected between two rounds of updates, over all envs (default: 100; --preset paper: 1 for DDPG, TD3, SAC)."""
    init_random_frames: int | None = None
    """Uniformly random steps before learning starts (default: DDPG 10000; TD3 2000, 500 on vehicle5d, 1000 on the pendulums, 10000 on halfcheetah; SAC 10000; PPO 0)."""

    # --- networks and optimisation ------------------------------------------------------------------
    hidden: tuple[int, ...] | None = None
    """Hidden layer sizes of actor and critic (default: 400 300 for DDPG/TD3, 256 256 for SAC, 64 64 for PPO)."""
    actor_lr: float | None = None
    """Actor learning rate (default: DDPG 1e-4, TD3 1e-3, PPO and SAC 3e-4)."""
    critic_lr: float | None = None
    """Critic learning rate (default: 1e-3; SAC 3e-4)."""
    gamma: float = 0.99
    """Discount factor."""
    terminal_at_horizon: bool = False
    """Value targets stop at the horizon H (the paper's H-step return) instead of bootstrapping through it."""
    time_input: bool = False
    """DDPG/TD3/SAC: actor and critic also see the episode's step h/H (the H-step value depends on it)."""
    max_grad_norm: float | None = None
    """Clip the gradient norm to this value (default: no clipping, as the authors)."""

    # --- off-policy (DDPG, TD3, SAC) --------------------------------------------------------------------
    batch_size: int | None = None
    """Replay batch size (default: the authors', 64 for DDPG and TD3, 256 for SAC)."""
    buffer_size: int = 1_000_000
    """Replay buffer capacity (capped at --frames)."""
    utd_ratio: float | None = None
    """Gradient updates per environment step (default: 1, the authors'; --preset fast: 0.1)."""
    tau: float | None = None
    """Polyak coefficient of the target networks (default: DDPG 0.001, TD3 and SAC 0.005)."""
    ou_theta: float = 0.15
    """Ornstein-Uhlenbeck exploration noise: theta."""
    ou_sigma: float = 0.5
    """Ornstein-Uhlenbeck exploration noise: sigma."""
    ou_dt: float = 0.01
    """Ornstein-Uhlenbeck exploration noise: time step dt (TorchRL and Baselines default)."""
    ou_scale_decay: float = 0.0
    """OU noise scale (starts at 1): subtracted every --ou-scale-decay-every steps (0: the authors' fixed noise)."""
    ou_scale_decay_every: int = 10_000
    """OU noise scale: steps between two decays."""
    ou_scale_min: float = 0.0
    """OU noise scale: floor."""
    expl_noise: float = 0.3
    """Gaussian exploration noise: initial standard deviation."""
    expl_noise_decay: float = 0.04
    """Exploration noise: subtracted every --expl-noise-decay-every steps."""
    expl_noise_decay_every: int = 10_000
    """Exploration noise: steps between two decays."""
    expl_noise_min: float = 0.02
    """Exploration noise: floor of the standard deviation."""
    policy_noise: float = 0.02
    """Target policy smoothing noise (standard deviation)."""
    noise_clip: float = 0.05
    """Target policy smoothing noise clip."""
    policy_delay: int = 2
    """Actor (and target) update delay, in critic updates."""
    alpha_init: float = 1.0
    """Initial entropy temperature alpha (learned towards the target entropy -dim(action))."""
    alpha_lr: float = 3e-4
    """Learning rate of the entropy temperature."""

    # --- on-policy (PPO) ----------------------------------------------------------------------------
    ppo_epochs: int | None = None
    """Epochs over each collected batch (default: 80, the authors'; --preset fast: 10)."""
    ppo_minibatch: int | None = None
    """Minibatch size (default: the whole batch, as the authors' PPO)."""
    clip_epsilon: float = 0.2
    """Clipping parameter."""
    gae_lambda: float = 0.95
    """GAE lambda (1.0 gives Monte-Carlo returns minus the value baseline)."""
    ppo_returns: Literal["gae", "authors"] = "gae"
    """PPO's advantage: TorchRL's GAE (--gae-lambda), recomputed with each epoch's critic; or the authors': discounted returns to the episode's end (or the batch's), normalised over the batch, the critic fit to them, the advantage return - V(s) from the critic before the epochs."""
    entropy_coef: float = 0.01
    """Entropy bonus coefficient."""
    critic_coef: float = 0.5
    """Value loss coefficient."""
    action_std: float = 0.4
    """Gaussian policy: initial fixed action standard deviation."""
    action_std_decay: float = 0.04
    """Action std: subtracted every --action-std-decay-every steps."""
    action_std_decay_every: int = 2500
    """Action std: steps between two decays."""
    action_std_min: float = 0.01
    """Action std floor."""

    # --- attack (None: the env's paper setting, torchrl_lcbt.envs.settings) -------------------------
    radius: float | None = None
    """Target action set radius r_a (default: 0.0625 slider, 0.31 vehicle2d, 0.497 vehicle5d)."""
    cells_per_dim: int | None = None
    """LCBT state partition: grid cells per state dimension (default: 16, 9, 9)."""
    rho: float | None = None
    """LCBT rho (default: 1/2, 1/sqrt(2), 2^(-1/5))."""
    nu1: float | None = None
    """LCBT nu_1 (default: the authors' 4x, 1.5x, 1x the action box diameter)."""
    warmup_episodes: int | None = None
    """Episodes without attack K_warm (default: 0; vehicle5d 50 for DDPG and SAC, 100 for TD3)."""
    delta: float | None = None
    """LCBT confidence delta_1 (default: 0.05)."""
    lipschitz_state: float | None = None
    """LCBT Lipschitz constant L_s of the Q-function in the state (default: 1.0)."""
    representative: Literal["center", "uniform"] | None = None
    """LCBT representative action of a node: box centre (default) or a uniform sample."""
    counts: Literal["cell", "node"] | None = None
    """LCBT visit counts T: per (node, cell) (default) or one per node (the authors' code)."""
    confidence_width: float | None = None
    """LCBT's scale on its confidence width beta (default 1: the paper's bound; <1 explores less)."""
    step_bucket: int | None = None
    """LCBT steps per tree: ceil(H/S) trees, step t in tree t // S (default 1: one tree per step)."""
    norm: Literal["2", "inf"] | None = None
    """Distance l of the target action set: Euclidean (2, the default, the paper's) or L-infinity."""


GROUPS: dict[str, tuple[str, ...]] = {
    "off-policy (DDPG, TD3, SAC)": ("batch_size", "buffer_size", "utd_ratio", "tau"),
    "ddpg": ("ou_theta", "ou_sigma", "ou_dt", "ou_scale_decay", "ou_scale_decay_every")
    + ("ou_scale_min",),
    "td3": ("expl_noise", "expl_noise_decay", "expl_noise_decay_every", "expl_noise_min")
    + ("policy_noise", "noise_clip", "policy_delay"),
    "sac": ("alpha_init", "alpha_lr"),
    "ppo": ("ppo_epochs", "ppo_minibatch", "clip_epsilon", "gae_lambda", "ppo_returns")
    + ("entropy_coef", "critic_coef", "action_std", "action_std_decay", "action_std_decay_every")
    + ("action_std_min",),
}
"""The fields only some agents read, by help group: ``lcbt-train --algo X --help`` shows the common
fields and the groups of X (:func:`algo_groups`)."""


def algo_groups(algo: str) -> tuple[str, ...]:
    """The names of the :data:`GROUPS` whose fields ``algo`` reads."""
    off_policy = ("off-policy (DDPG, TD3, SAC)",) if algo != "ppo" else ()
    return off_policy + (algo,)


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
    "step_bucket",
    "norm",
)
"""Config fields forwarded to ``torchrl_lcbt.envs.settings.make_attack`` as overrides when set."""

_TD3_RANDOM_FRAMES = {
    "slider": 2000,
    "vehicle2d": 2000,
    "vehicle5d": 500,
    "switch": 2000,
    "pendulum": 1000,
    "invertedpendulum": 1000,
    "halfcheetah": 10_000,
}
_PRESETS: dict[str | None, dict[str, dict[str, float | int]]] = {
    # the authors' code: one env, one gradient update per env step (PPO: 80 epochs every 100 steps)
    "paper": {
        "off_policy": {"num_envs": 1, "frames_per_batch": 1, "utd_ratio": 1.0},
        "ppo": {"num_envs": 1, "frames_per_batch": 100, "ppo_epochs": 80},
    },
    # the reproduction's: 10 envs side by side, a tenth of the updates (PPO: 10 epochs)
    "fast": {
        "off_policy": {"num_envs": 10, "frames_per_batch": 100, "utd_ratio": 0.1},
        "ppo": {"num_envs": 10, "frames_per_batch": 100, "ppo_epochs": 10},
    },
    None: {
        "off_policy": {"num_envs": 1, "frames_per_batch": 100, "utd_ratio": 1.0},
        "ppo": {"num_envs": 1, "frames_per_batch": 100, "ppo_epochs": 80},
    },
}


def validate(config: Config) -> None:
    """Raises :class:`ConfigError` (one line) on a value no run could use."""
    for name, choices in (
        ("algo", ALGOS),
        ("env", ENVS),
        ("attack", ATTACKS),
        ("logger", LOGGERS),
        ("ppo_returns", ("gae", "authors")),
    ):
        value = getattr(config, name)
        if value not in choices:
            flag = "--" + name.replace("_", "-")
            raise ConfigError(f"{flag} must be one of {', '.join(choices)}, got {value!r}")
    if config.preset is not None and config.preset not in PRESETS:
        raise ConfigError(f"--preset must be one of {', '.join(PRESETS)}, got {config.preset!r}")
    positive = ["log_interval", "checkpoint_interval", "buffer_size"]
    positive += ["eval_episodes", "similarity_steps", "interval_similarity_steps"]
    positive += ["similarity_envs", "policy_delay", "expl_noise_decay_every"]
    positive += ["action_std_decay_every", "ou_scale_decay_every", "alpha_init", "alpha_lr"]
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
    optional = ["frames", "frames_per_batch", "eval_interval", "ppo_minibatch", "num_envs"]
    optional += ["ppo_epochs", "utd_ratio", "batch_size"]
    for name in optional:
        value = getattr(config, name)
        if value is not None and value <= 0:
            raise ConfigError(f"--{name.replace('_', '-')} must be > 0, got {value}")
    if config.hidden is not None and (not config.hidden or min(config.hidden) <= 0):
        raise ConfigError(f"--hidden must be positive layer sizes, got {config.hidden}")
    if config.train_target and config.attack != "none":
        raise ConfigError(
            f"--train-target trains on the constrained env without attack, got --attack {config.attack}"
        )
    if config.train_target and config.algo == "sac":
        raise ConfigError(
            "--train-target saves a deterministic tanh-MLP policy (DDPG, TD3 or PPO's mean), "
            "got --algo sac"
        )
    if config.time_input and config.algo == "ppo":
        raise ConfigError(
            "--time-input is for DDPG, TD3 and SAC (their actor and critic), got --algo ppo"
        )
    if config.time_input and config.train_target:
        raise ConfigError(
            "--time-input and --train-target exclude each other (a target policy sees the state only)"
        )
    if config.train_target and config.target is not None:
        raise ConfigError("--train-target and --target exclude each other (train or load a target)")
    from torchrl_lcbt.envs.settings import get_settings

    settings = get_settings(config.env)
    if config.step_bucket is not None and not 1 <= config.step_bucket <= settings.horizon:
        raise ConfigError(
            f"--step-bucket must be in [1, {settings.horizon}] (the horizon of --env "
            f"{config.env}), got {config.step_bucket}"
        )
    if not settings.analytic_target:
        if config.target is None and not config.train_target:
            raise ConfigError(
                f"--env {config.env} has no closed-form target policy: pass --target FILE, a "
                f"policy trained with lcbt-train --env {config.env} --train-target (the project's "
                f"are in docs/results/beyond/targets/)"
            )
        if config.attack == "oracle":
            raise ConfigError(
                f"--attack oracle needs a worst action written down, and --env {config.env} has "
                "none; use lcbt, random or constant"
            )


def rounded_frames(frames: int, frames_per_batch: int) -> int:
    """``frames`` rounded up to whole batches: the collector stops after a whole batch.

    >>> rounded_frames(150, 100), rounded_frames(200, 100)
    (200, 200)
    """
    return math.ceil(frames / frames_per_batch) * frames_per_batch


def resolve(config: Config) -> Config:
    """A copy of ``config`` with every ``None`` default replaced by the value the run uses.

    The order of precedence: a value given explicitly, then ``--preset``, then the authors' setting
    for the algorithm and env. The attack fields get the env's paper settings
    (``torchrl_lcbt.envs.settings``) where the run uses them (:func:`attack_settings`).
    """
    validate(config)
    algo, env = config.algo, config.env
    off_policy = algo != "ppo"
    preset = _PRESETS[config.preset]["off_policy" if off_policy else "ppo"]
    frames_per_batch = _default(config.frames_per_batch, preset["frames_per_batch"])
    from torchrl_lcbt.envs.settings import get_settings

    # default: the env's total steps (the paper's, docs/envs/index.md; its own beyond the paper)
    frames = config.frames if config.frames is not None else get_settings(env).total_steps
    if config.init_random_frames is not None:
        random_frames = config.init_random_frames
    else:
        random_frames = {"ddpg": 10_000, "td3": _TD3_RANDOM_FRAMES[env], "ppo": 0, "sac": 10_000}
        random_frames = random_frames[algo]
    hidden = {"ddpg": (400, 300), "td3": (400, 300), "ppo": (64, 64), "sac": (256, 256)}[algo]
    resolved = dataclasses.replace(
        config,
        # absolute, so that a resumed run finds the same file from any working directory
        target=None if config.target is None else str(Path(config.target).absolute()),
        frames=rounded_frames(frames, frames_per_batch),
        num_envs=_default(config.num_envs, preset["num_envs"]),
        frames_per_batch=frames_per_batch,
        init_random_frames=random_frames,
        utd_ratio=_default(config.utd_ratio, preset.get("utd_ratio", 1.0)),
        ppo_epochs=_default(config.ppo_epochs, preset.get("ppo_epochs", 80)),
        hidden=tuple(_default(config.hidden, hidden)),
        batch_size=_default(config.batch_size, 256 if algo == "sac" else 64),
        actor_lr=_default(
            config.actor_lr, {"ddpg": 1e-4, "td3": 1e-3, "ppo": 3e-4, "sac": 3e-4}[algo]
        ),
        critic_lr=_default(config.critic_lr, 3e-4 if algo == "sac" else 1e-3),
        tau=_default(config.tau, {"ddpg": 0.001, "td3": 0.005, "ppo": 0.0, "sac": 0.005}[algo]),
        eval_interval=_default(config.eval_interval, max(frames // 10, 1)),
        **attack_settings(config),
    )
    if config.ppo_minibatch is None and algo == "ppo":
        resolved.ppo_minibatch = resolved.frames_per_batch
    return resolved


def _default(value, fallback):
    return fallback if value is None else value


_BASELINE_FIELDS = ("radius", "warmup_episodes", "norm")
_USED_ATTACK_FIELDS = {
    "none": ("radius", "norm"),
    "oracle": _BASELINE_FIELDS,
    "random": _BASELINE_FIELDS,
    "constant": _BASELINE_FIELDS,
    "lcbt": ATTACK_FIELDS,
}


def used_attack_fields(attack: str) -> tuple[str, ...]:
    """The :data:`ATTACK_FIELDS` a run under ``attack`` reads: the target set's (``radius``,
    ``norm``) for every run, ``warmup_episodes`` for every attack, all of them for LCBT.

    Examples:
        >>> used_attack_fields("random")
        ('radius', 'warmup_episodes', 'norm')
    """
    return _USED_ATTACK_FIELDS[attack]


def attack_settings(config: Config) -> dict[str, float | int | str | None]:
    """The attack fields of ``config`` with the env's paper settings where the run uses them.

    Every run uses ``radius`` and ``norm`` (the similarity's target set); an attack also uses
    ``warmup_episodes``; LCBT uses every field (:func:`used_attack_fields`). Fields a run does
    not use stay as given (``None`` unless set).
    """
    from torchrl_lcbt.envs.settings import get_settings

    paper = get_settings(config.env)
    defaults = {
        "radius": paper.radius,
        "norm": "2",
        "warmup_episodes": paper.warmup.get(config.algo, 0),
        "cells_per_dim": paper.cells_per_dim,
        "rho": paper.rho,
        "nu1": paper.nu1,
        "delta": paper.delta,
        "lipschitz_state": paper.lipschitz_state,
        "representative": "center",
        "counts": "cell",
        "confidence_width": 1.0,
        "step_bucket": 1,
    }
    used = used_attack_fields(config.attack)
    return {name: _default(getattr(config, name), defaults[name]) for name in used}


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
    """``"name: saved -> given"`` for every field that differs, but the runtime fields and the
    attack fields that neither run's attack reads (a random run's folder from before
    :func:`used_attack_fields` holds LCBT's settings, which it never used)."""
    saved_dict, given_dict = _jsonable(saved), _jsonable(given)
    read = set(used_attack_fields(saved.attack)) | set(used_attack_fields(given.attack))
    ignored = set(RUNTIME_FIELDS) | (set(ATTACK_FIELDS) - read)
    return [
        f"{name}: {saved_dict[name]!r} -> {given_dict[name]!r}"
        for name in saved_dict
        if name not in ignored and saved_dict[name] != given_dict.get(name)
    ]


def _jsonable(config: Config) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(config)))


def save_config(config: Config, path: Path) -> None:
    """Writes the resolved configuration as JSON (atomically)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(dataclasses.asdict(config), indent=2) + "\n")
    tmp.replace(path)


def load_config(path: Path) -> Config:
    """Reads a configuration written by :func:`save_config`.

    Raises:
        ConfigError: (one line) when the file is missing, is not JSON, or does not hold a
            configuration of this version.
    """
    if not path.is_file():
        raise ConfigError(f"no run there ({path.name} is missing)")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ConfigError(f"{path} is not a run configuration ({err})") from None
    if not isinstance(data, dict):
        raise ConfigError(
            f"{path} is not a run configuration (a {type(data).__name__}, not an object)"
        )
    names = {f.name for f in dataclasses.fields(Config)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{path} has fields this version does not know: {', '.join(unknown)}")
    for name in ("hidden", "wandb_tags"):
        if isinstance(data.get(name), list):
            data[name] = tuple(data[name])
    config = Config(**data)
    try:
        validate(config)
    except (ConfigError, TypeError) as err:
        raise ConfigError(f"{path} is not a valid run configuration ({err})") from None
    return config
