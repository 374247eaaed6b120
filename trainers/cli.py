"""``lcbt-train``: train DDPG, TD3 or PPO on the paper's environments, optionally under attack.

Examples::

    lcbt-train --algo ddpg --env slider --attack lcbt --frames 30000 --logger csv --out runs/demo
    lcbt-train --resume runs/demo                       # continue a killed run
    lcbt-train --algo ddpg --env slider --train-target --out runs/target
    lcbt-train --algo ddpg --env slider --attack oracle --target runs/target/target_policy.pt

Every option is a field of :class:`torchrl_lcbt.trainers.config.Config`; ``lcbt-train --help`` lists them.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import typing
from collections.abc import Sequence

import tyro
from torchrl_lcbt.trainers.config import Config, ConfigError

__all__ = ["main", "parse"]


def _literal_choices(annotation) -> tuple[str, ...]:
    """The string values of a ``Literal`` annotation (or of the Literals inside a union)."""
    if typing.get_origin(annotation) is typing.Literal:
        return typing.get_args(annotation)
    choices = tuple(c for arg in typing.get_args(annotation) for c in _literal_choices(arg))
    optional = type(None) in typing.get_args(annotation)
    return (*choices, "None") if choices and optional else choices


def _check_choices(args: Sequence[str]) -> None:
    """One-line errors for unknown choices (tyro's own message is a multi-line box)."""
    hints = typing.get_type_hints(Config)
    for field in dataclasses.fields(Config):
        choices = _literal_choices(hints[field.name])
        if not choices:
            continue
        flag = "--" + field.name.replace("_", "-")
        for i, arg in enumerate(args):
            if arg == flag and i + 1 < len(args):
                value = args[i + 1]
            elif arg.startswith(flag + "="):
                value = arg.split("=", 1)[1]
            else:
                continue
            if value not in choices:
                raise ConfigError(f"{flag} must be one of {', '.join(choices)}, got {value!r}")


def _resume_dir(args: Sequence[str]) -> str | None:
    for i, arg in enumerate(args):
        if arg == "--resume" and i + 1 < len(args):
            return args[i + 1]
        if arg.startswith("--resume="):
            return arg.split("=", 1)[1]
    return None


def parse(args: Sequence[str]) -> Config:
    """The configuration of a command line; with ``--resume DIR``, DIR's saved one is the default.

    Options given next to ``--resume`` must agree with the saved configuration (checked by
    :func:`torchrl_lcbt.trainers.run.prepare_run_dir`), except the runtime ones (``--progress-bar`` ...).
    """
    _check_choices(args)
    default = Config()
    resume = _resume_dir(args)
    if resume is not None:
        from torchrl_lcbt.trainers.run import resume_config

        try:
            default = resume_config(resume)
        except ConfigError:
            raise ConfigError(f"--resume {resume}: no run there (config.json is missing)") from None
    return tyro.cli(Config, args=list(args), default=default, description=Config.__doc__)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``lcbt-train``; prints one line and exits 2 on bad input."""
    args = sys.argv[1:] if argv is None else list(argv)
    try:
        config = parse(args)
        from torchrl_lcbt.trainers.run import train

        summary = train(config)
    except ConfigError as err:
        print(f"lcbt-train: error: {err}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
