"""What a finished run leaves in wandb besides its metrics: plots, the checkpoint, the target policy.

Two artifacts per run, both named after the run (``{env}-{algo}-{attack}-s{seed}``):

- ``<name>-checkpoint`` (type ``checkpoint``): the final ``checkpoint.pt`` and ``config.json``;
- ``<name>-target`` (type ``target-policy``): the policy the attack steers towards and the
  similarity is measured against: the ``--target`` file, the ``--train-target`` result, or, for the
  env's analytic target policy, ``target_policy.json`` naming it (rebuild it with
  ``torchrl_lcbt.envs.make_target_policy(env)``), with the target set's radius and norm.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

from torchrl.record.loggers import WandbLogger
from torchrl_lcbt.trainers.builders import run_name

if TYPE_CHECKING:
    from torchrl_lcbt.trainers.run import Run

__all__ = ["log_run_artifacts", "target_policy_file"]


def target_policy_file(run: Run) -> Path:
    """The file that holds (or names) the run's target policy; written for the analytic one."""
    config = run.config
    if config.train_target:
        return run.run_dir / "target_policy.pt"
    if config.target is not None:
        return Path(config.target)
    from torchrl_lcbt.envs import make_target_policy

    module = make_target_policy(config.env).module
    path = run.run_dir / "target_policy.json"
    description = {
        "env": config.env,
        "policy": f"{type(module).__module__}.{type(module).__qualname__}",
        "rebuild": f"torchrl_lcbt.envs.make_target_policy({config.env!r})",
        "radius": config.radius,
        "norm": config.norm,
    }
    path.write_text(json.dumps(description, indent=2) + "\n")
    return path


def log_run_artifacts(logger: WandbLogger, run: Run, plots: list[Path]) -> None:
    """Logs the end-of-run plots as images and the two artifacts of the module docstring."""
    import wandb

    experiment = logger.experiment
    experiment.log({f"plots/{path.stem}": wandb.Image(str(path)) for path in plots})
    name = run_name(run.config)
    checkpoint = wandb.Artifact(f"{name}-checkpoint", type="checkpoint")
    checkpoint.add_file(str(run.run_dir / "checkpoint.pt"))
    checkpoint.add_file(str(run.run_dir / "config.json"))
    experiment.log_artifact(checkpoint)
    target = wandb.Artifact(f"{name}-target", type="target-policy")
    target.add_file(str(target_policy_file(run)))
    experiment.log_artifact(target)
