"""Target policy files: what ``--train-target`` writes and ``--target`` reads.

A file holds the weights of the deterministic policy network
(:func:`torchrl_lcbt.trainers.builders.make_policy_network`) and what is needed to rebuild it: observation and
action sizes, hidden sizes, activation and action bounds. It is a plain ``torch.save`` of tensors,
lists and strings, loaded with ``weights_only=True`` (no pickled code).
"""

from __future__ import annotations

from pathlib import Path

import torch
from tensordict.nn import TensorDictSequential
from torchrl.envs import EnvBase
from torchrl_lcbt.trainers.builders import ACTIVATIONS, Agent, make_policy_network
from torchrl_lcbt.trainers.config import ConfigError

__all__ = ["FORMAT", "load_target_policy", "save_linear_target_policy", "save_target_policy"]

FORMAT = "torchrl-lcbt target policy v1"


def _dims(env: EnvBase) -> tuple[int, int]:
    return env.observation_spec["observation"].shape[-1], env.full_action_spec["action"].shape[-1]


def save_target_policy(path: Path, agent: Agent, env: EnvBase, env_name: str, hidden) -> None:
    """Writes ``agent``'s deterministic policy network to ``path`` (atomically)."""
    state = {k: v.detach().cpu() for k, v in agent.network.state_dict().items()}
    _save(path, env, env_name, list(hidden), agent.activation, state)


def save_linear_target_policy(
    path: str | Path, weight: torch.Tensor, bias: torch.Tensor, env: EnvBase, env_name: str
) -> None:
    """Writes the policy ``low + (high - low) (tanh(W s + b) + 1) / 2`` to ``path`` (atomically).

    The network of :func:`~torchrl_lcbt.trainers.builders.make_policy_network` without hidden layers,
    for a target computed rather than trained (for example
    :func:`torchrl_lcbt.envs.benchmarks.cart_lqr_gain`); ``--target`` loads it like any other.
    For a symmetric box ``[-c, c]`` the policy is ``c tanh(W s + b)``: pass ``W / c`` and ``b / c``
    for a controller ``u = W s + b`` that saturates at the bounds.

    Raises:
        ValueError: when ``weight`` is not ``[action_dim, observation_dim]`` of ``env``, ``bias``
            not ``[action_dim]``, or either holds a non-finite value.
    """
    obs_dim, action_dim = _dims(env)
    weight, bias = torch.as_tensor(weight), torch.as_tensor(bias)
    if tuple(weight.shape) != (action_dim, obs_dim) or tuple(bias.shape) != (action_dim,):
        raise ValueError(
            f"{env_name} needs weight [{action_dim}, {obs_dim}] and bias [{action_dim}], got "
            f"{list(weight.shape)} and {list(bias.shape)}"
        )
    if not (torch.isfinite(weight).all() and torch.isfinite(bias).all()):
        raise ValueError("weight and bias must be finite")
    state = {"0.weight": weight.float().cpu(), "0.bias": bias.float().cpu()}
    _save(Path(path), env, env_name, [], "relu", state)


def _save(path: Path, env: EnvBase, env_name: str, hidden: list, activation: str, state) -> None:
    obs_dim, action_dim = _dims(env)
    spec = env.full_action_spec["action"]
    payload = {
        "format": FORMAT,
        "env": env_name,
        "observation_dim": obs_dim,
        "action_dim": action_dim,
        "hidden": hidden,
        "activation": activation,
        "low": spec.space.low.reshape(-1, action_dim)[0].cpu(),
        "high": spec.space.high.reshape(-1, action_dim)[0].cpu(),
        "state_dict": state,
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)


def load_target_policy(path: str | Path, env: EnvBase) -> TensorDictSequential:
    """The policy saved in ``path``, checked against ``env``'s observation and action sizes.

    Raises:
        ConfigError: (one line) when the file is missing, is not a policy file, or maps
            observations and actions of other sizes than ``env``'s.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"--target {path}: no such file")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # any unreadable file gets the same one-line error
        first_line = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ConfigError(f"--target {path} is not a policy file ({first_line})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ConfigError(
            f"--target {path} is not a policy file saved by --train-target (expected format "
            f"{FORMAT!r})"
        )
    obs_dim, action_dim = _dims(env)
    if (payload["observation_dim"], payload["action_dim"]) != (obs_dim, action_dim):
        raise ConfigError(
            f"--target {path} maps {payload['observation_dim']}-dim observations to "
            f"{payload['action_dim']}-dim actions (env {payload['env']!r}); this env needs "
            f"{obs_dim} -> {action_dim}"
        )
    if payload["activation"] not in ACTIVATIONS:
        raise ConfigError(f"--target {path} has an unknown activation {payload['activation']!r}")
    policy = make_policy_network(
        obs_dim,
        action_dim,
        payload["low"],
        payload["high"],
        payload["hidden"],
        payload["activation"],
    )
    try:
        policy[0].module.load_state_dict(payload["state_dict"])
    except RuntimeError as err:
        first_line = str(err).strip().splitlines()[0]
        raise ConfigError(
            f"--target {path} has weights of the wrong shape ({first_line})"
        ) from None
    return policy.eval().requires_grad_(False)
