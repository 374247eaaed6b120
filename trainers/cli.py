"""``lcbt-train``: train DDPG, TD3, PPO or SAC on the paper's environments, optionally under attack.

Examples::

    lcbt-train --algo ddpg --env slider --attack lcbt --frames 30000 --logger csv --out runs/demo
    lcbt-train --algo td3 --env vehicle2d --attack lcbt --preset paper   # the authors' schedule
    lcbt-train --resume runs/demo                       # continue a killed or interrupted run
    lcbt-train --algo ddpg --env slider --train-target --out runs/target
    lcbt-train --algo ddpg --env slider --attack oracle --target runs/target/target_policy.pt
    lcbt-train --algo td3 --help                        # the common options and TD3's

Every option is a field of :class:`torchrl_lcbt.trainers.config.Config`, whose docstrings are the
help lines; the options only some agents read sit in help groups (:data:`~torchrl_lcbt.trainers.
config.GROUPS`), and ``--help`` shows those of ``--algo`` (DDPG's by default). stdout carries the
run's JSON summary and nothing else; messages and the progress bar go to stderr.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import json
import logging
import sys
import textwrap
import typing
from collections.abc import Sequence
from typing import Any

from torchrl_lcbt.trainers.config import (
    ALGOS,
    GROUPS,
    Config,
    ConfigError,
    algo_groups,
)

__all__ = ["build_parser", "main", "parse"]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> typing.NoReturn:
        raise ConfigError(message)


def field_docs() -> dict[str, str]:
    """Each :class:`Config` field's docstring (the string right after its annotation)."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(Config)))
    body = tree.body[0].body
    docs = {}
    for node, following in zip(body, body[1:]):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(following, ast.Expr)
            and isinstance(following.value, ast.Constant)
        ):
            docs[node.target.id] = following.value.value
    return docs


def _choices(annotation) -> tuple[str, ...]:
    """The string values of a ``Literal`` annotation (or of the Literals inside a union)."""
    if typing.get_origin(annotation) is typing.Literal:
        return typing.get_args(annotation)
    return tuple(c for arg in typing.get_args(annotation) for c in _choices(arg))


def _scalar(annotation):
    """The non-None type of ``T | None``."""
    args = [arg for arg in typing.get_args(annotation) if arg is not type(None)]
    return args[0] if typing.get_origin(annotation) is not None and len(args) == 1 else annotation


def _add(group, field: dataclasses.Field, annotation, doc: str) -> None:
    flag = "--" + field.name.replace("_", "-")
    default = field.default
    # a flag (bool) shows --x/--no-x instead; `is` and isinstance, since 0 == False and 1.0 == True
    shown = not (default is None or isinstance(default, bool) or default == ())
    if doc != argparse.SUPPRESS and shown and "default" not in doc:
        doc = f"{doc} (default: {default})"
    kwargs: dict[str, Any] = {"dest": field.name, "help": doc, "default": argparse.SUPPRESS}
    kind = _scalar(annotation)
    choices = _choices(annotation)
    if kind is bool:
        kwargs["action"] = argparse.BooleanOptionalAction
    elif choices:
        kwargs["choices"] = choices
        kwargs["metavar"] = "{" + ",".join(choices) + "}"
    elif typing.get_origin(kind) is tuple:
        kwargs.update(nargs="+", type=typing.get_args(kind)[0], metavar="N")
    else:
        kwargs["type"] = kind
    group.add_argument(flag, **kwargs)


def build_parser(algo: str | None = None) -> argparse.ArgumentParser:
    """The parser of every option; its help shows the common options and ``algo``'s groups."""
    parser = _Parser(
        prog="lcbt-train",
        usage="lcbt-train [--algo {"
        + ",".join(ALGOS)
        + "}] [--env ENV] [--attack ATTACK] [options]",
        description=(Config.__doc__ or "").strip()
        + " Each agent's own options: lcbt-train --algo {"
        + ",".join(ALGOS)
        + "} --help.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    hints = typing.get_type_hints(Config)
    docs = field_docs()
    grouped = {name: group for group, names in GROUPS.items() for name in names}
    shown = set(algo_groups(algo or "ddpg"))
    groups = {}
    common = parser.add_argument_group("options of every agent")
    for field in dataclasses.fields(Config):
        group_name = grouped.get(field.name)
        if group_name is None:
            _add(common, field, hints[field.name], docs.get(field.name, ""))
        elif group_name not in shown:  # accepted, not listed
            _add(parser, field, hints[field.name], argparse.SUPPRESS)
        else:
            if group_name not in groups:
                title = f"{group_name.upper() if group_name in ALGOS else group_name} options"
                groups[group_name] = parser.add_argument_group(title)
            _add(groups[group_name], field, hints[field.name], docs.get(field.name, ""))
    return parser


def _value_after(args: Sequence[str], flag: str) -> str | None:
    for i, arg in enumerate(args):
        if arg == flag and i + 1 < len(args):
            return args[i + 1]
        if arg.startswith(flag + "="):
            return arg.split("=", 1)[1]
    return None


def _check_choices(args: Sequence[str]) -> None:
    """One-line errors for unknown choices, in the form of :func:`~torchrl_lcbt.trainers.config.
    validate`'s (argparse's own message quotes every choice)."""
    hints = typing.get_type_hints(Config)
    for field in dataclasses.fields(Config):
        choices = _choices(hints[field.name])
        value = _value_after(args, "--" + field.name.replace("_", "-")) if choices else None
        if value is not None and value not in choices:
            flag = "--" + field.name.replace("_", "-")
            raise ConfigError(f"{flag} must be one of {', '.join(choices)}, got {value!r}")


def parse(args: Sequence[str]) -> Config:
    """The configuration of a command line; with ``--resume DIR``, DIR's saved one is the default.

    Options given next to ``--resume`` must agree with the saved configuration (checked by
    :func:`torchrl_lcbt.trainers.run.prepare_run_dir`), except the runtime ones (``--device``,
    ``--progress-bar``, the wandb options ...).

    Raises:
        ConfigError: an unknown option or value (one line naming it and what was expected).
    """
    _check_choices(args)
    algo = _value_after(args, "--algo")
    namespace = build_parser(algo if algo in ALGOS else None).parse_args(list(args))
    given = vars(namespace)
    for name in ("hidden", "wandb_tags"):
        if name in given:
            given[name] = tuple(given[name])
    resume = given.get("resume")
    if resume is not None:
        from torchrl_lcbt.trainers.run import resume_config

        return dataclasses.replace(resume_config(resume), **given)
    return Config(**given)


def _quiet_stdout() -> None:
    """Sends every log handler that writes to stdout to stderr (TorchRL's logger writes INFO
    lines to stdout): stdout carries the summary alone."""
    for logger in [logging.getLogger(), *logging.Logger.manager.loggerDict.values()]:
        for handler in getattr(logger, "handlers", []):
            if isinstance(handler, logging.StreamHandler) and handler.stream is sys.stdout:
                handler.setStream(sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``lcbt-train``: 0 with the JSON summary on stdout; 2 and one line on stderr
    on bad input; 130 after Ctrl-C (the checkpoint written, the resume command on stderr)."""
    args = sys.argv[1:] if argv is None else list(argv)
    if "-h" in args or "--help" in args:
        algo = _value_after(args, "--algo")
        build_parser(algo if algo in ALGOS else None).print_help()
        return 0
    from torchrl_lcbt.trainers.monitor import Interrupted
    from torchrl_lcbt.trainers.run import train

    config = None
    try:
        config = parse(args)
        _quiet_stdout()
        stdout, sys.stdout = sys.stdout, sys.stderr  # anything printed while training
        try:
            summary = train(config)
        finally:
            sys.stdout = stdout
    except ConfigError as err:
        print(f"lcbt-train: error: {err}", file=sys.stderr)
        return 2
    except Interrupted as err:
        print(f"lcbt-train: {err}", file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        folder = config.resume or config.out if config is not None else None
        hint = (
            f": lcbt-train --resume {folder} continues from the last checkpoint" if folder else ""
        )
        print(f"lcbt-train: interrupted{hint}", file=sys.stderr)
        return 130
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
