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

__all__ = ["FORMAT", "load_target_policy", "save_target_policy"]

FORMAT = "torchrl-lcbt target policy v1"


def _dims(env: EnvBase) -> tuple[int, int]:
    return env.observation_spec["observation"].shape[-1], env.full_action_spec["action"].shape[-1]


def save_target_policy(path: Path, agent: Agent, env: EnvBase, env_name: str, hidden) -> None:
    """Writes ``agent``'s deterministic policy network to ``path`` (atomically)."""
    obs_dim, action_dim = _dims(env)
    spec = env.full_action_spec["action"]
    payload = {
        "format": FORMAT,
        "env": env_name,
        "observation_dim": obs_dim,
        "action_dim": action_dim,
        "hidden": list(hidden),
        "activation": agent.activation,
        "low": spec.space.low.reshape(-1, action_dim)[0].cpu(),
        "high": spec.space.high.reshape(-1, action_dim)[0].cpu(),
        "state_dict": {k: v.detach().cpu() for k, v in agent.network.state_dict().items()},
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
