"""One training run, top to bottom: check the input, lock the run folder, then the algorithm's loop.

:func:`train` checks everything the user gave before it writes anything (the configuration, the
device, the ``--target`` file, the run folder), takes the folder's lock, then hands a :class:`Run`
to ``trainers/<algo>.py``'s ``train()``: one loop over a TorchRL ``Collector`` that collects,
extends the replay buffer, updates with TorchRL's loss module and ``SoftUpdate``, and lets
:class:`~torchrl_lcbt.trainers.monitor.RunMonitor` log, evaluate and checkpoint. The attack is one
transform in the env, built in one place (:func:`torchrl_lcbt.trainers.builders.make_attack`): no
loop knows which attack runs.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import json
import os
import random
import shutil
import signal
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import Transform
from torchrl.record.loggers import Logger, WandbLogger
from torchrl_lcbt.envs import settings
from torchrl_lcbt.trainers import ddpg, ppo, sac, td3
from torchrl_lcbt.trainers.builders import make_attack, make_base_env, make_logger
from torchrl_lcbt.trainers.config import (
    Config,
    ConfigError,
    config_diff,
    load_config,
    resolve,
    save_config,
)
from torchrl_lcbt.trainers.monitor import CHECKPOINT, SUMMARY, Interrupted, make_schedule
from torchrl_lcbt.trainers.policy_file import load_target_policy
from torchrl_lcbt.trainers.process import configure_process

__all__ = [
    "ALGORITHMS",
    "Interrupt",
    "Interrupted",
    "Run",
    "check_compiler",
    "check_device",
    "make_schedule",
    "prepare_run_dir",
    "resume_config",
    "seed_everything",
    "train",
]

ALGORITHMS: dict[str, ModuleType] = {"ddpg": ddpg, "td3": td3, "ppo": ppo, "sac": sac}
"""Each module provides ``make_agent(config, env)`` and ``train(run)``, its loop."""

LOCK = ".lock"


def seed_everything(seed: int) -> None:
    """The one place the global RNGs are seeded (environments get theirs from the config)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


class Interrupt:
    """Ctrl-C as a request: the loop stops after the current batch, with a checkpoint.

    While :meth:`catching`, the first SIGINT sets :attr:`requested` (the run's monitor writes the
    checkpoint and raises :class:`Interrupted` at the end of the batch); a second one interrupts at
    once, as Python does.
    """

    def __init__(self) -> None:
        self.requested = False

    @contextlib.contextmanager
    def catching(self) -> Iterator[None]:
        if threading.current_thread() is not threading.main_thread():
            yield  # signal handlers can only be set from the main thread
            return

        def handler(signum, frame) -> None:
            if self.requested:
                raise KeyboardInterrupt
            self.requested = True
            print(
                "lcbt-train: stopping after this batch (Ctrl-C again to stop now)",
                file=sys.stderr,
            )

        previous = signal.signal(signal.SIGINT, handler)
        try:
            yield
        finally:
            signal.signal(signal.SIGINT, previous)


@dataclasses.dataclass
class Run:
    """What a training loop gets: the checked run.

    Attributes:
        config: the resolved configuration (``out`` is the run folder).
        run_dir: the run folder, locked by this process.
        attack: the attack transform for the training env, or None.
        target_policy: the ``--target`` policy, or None (the env's analytic target).
        logger: TorchRL logger (wandb, csv) or None; ``metrics.csv`` is always written.
        resuming: whether the loop continues from ``run_dir``'s checkpoint.
        interrupt: the Ctrl-C flag the monitor checks between batches.
    """

    config: Config
    run_dir: Path
    attack: Transform | None
    target_policy: TensorDictModule | None
    logger: Logger | None
    resuming: bool
    interrupt: Interrupt = dataclasses.field(default_factory=Interrupt)


def check_device(device: str) -> torch.device:
    """``--device`` parsed and checked to exist on this machine, before anything is written.

    Raises:
        ConfigError: an unknown device string, or a device this machine does not have.
    """
    try:
        parsed = torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise ConfigError(f"--device {device!r} is not a torch device ({err})") from None
    if parsed.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        index = parsed.index or 0
        if index >= count:
            raise ConfigError(
                f"--device {device}: this machine has {count} CUDA device(s) "
                f"(torch.cuda.is_available() is {torch.cuda.is_available()}); use --device cpu"
            )
    elif parsed.type == "mps" and not torch.backends.mps.is_available():
        raise ConfigError(f"--device {device}: MPS is not available here; use --device cpu")
    elif parsed.type not in ("cpu", "cuda", "mps"):
        raise ConfigError(f"--device {device}: expected cpu, cuda[:N] or mps")
    return parsed


CXX_COMPILERS = ("g++", "c++", "clang++")
"""The C++ compilers :func:`check_compiler` looks for on ``PATH`` (besides ``$CXX``)."""


def check_compiler(config: Config) -> None:
    """``--compile`` on the CPU: a C++ compiler must be on ``PATH`` (``$CXX``, g++, c++ or
    clang++), for torch.compile's inductor, checked before anything is written; without one
    the run would fail at its first update, after the warm-up.

    Raises:
        ConfigError: ``--compile`` on the CPU and no C++ compiler found.
    """
    if not config.compile or torch.device(config.device).type != "cpu":
        return
    candidates = [os.environ["CXX"]] if os.environ.get("CXX") else []
    if not any(shutil.which(name) for name in candidates + list(CXX_COMPILERS)):
        raise ConfigError(
            "--compile on the CPU needs a C++ compiler for torch.compile (g++ or clang++ on "
            "PATH, or $CXX): none found; install one or leave out --compile"
        )


def prepare_run_dir(config: Config) -> Path:
    """The run folder, checked before anything is built.

    Raises:
        ConfigError: the ``--out`` folder cannot be written or already holds a run, or the
            ``--resume`` folder holds no run or a run of another configuration.
    """
    if config.resume is not None:
        run_dir = Path(config.resume)
        try:
            saved = resolve(load_config(run_dir / "config.json"))
        except ConfigError as err:
            raise ConfigError(f"--resume {run_dir}: {err}") from None
        differences = config_diff(saved, config)
        if differences:
            raise ConfigError(
                f"--resume {run_dir} was run with another configuration ({'; '.join(differences)})"
            )
        return run_dir
    stamp = time.strftime("%Y%m%d-%H%M%S")
    default = f"runs/{config.env}-{config.algo}-{config.attack}-s{config.seed}-{stamp}"
    run_dir = Path(config.out if config.out is not None else default)
    if (run_dir / "config.json").exists():
        raise ConfigError(
            f"--out {run_dir} already holds a run; pass --resume {run_dir} to continue it "
            "or choose another folder"
        )
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        probe = run_dir / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as err:
        raise ConfigError(f"--out {run_dir} is not writable ({err.strerror or err})") from None
    return run_dir


@contextlib.contextmanager
def locked(run_dir: Path) -> Iterator[None]:
    """Holds ``run_dir``'s lock (an exclusive ``flock`` on ``.lock``) while a run writes there.

    The kernel releases it when the process ends, however it ends.

    Raises:
        ConfigError: another process holds the lock.
    """
    with open(run_dir / LOCK, "a+") as file:
        try:
            fcntl.flock(file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            file.seek(0)
            holder = file.read().strip() or "another process"
            raise ConfigError(
                f"{run_dir} is in use: another lcbt-train (pid {holder}) is writing to it; "
                "wait for it to finish or stop it (Ctrl-C saves its checkpoint) and resume then"
            ) from None
        file.seek(0)
        file.truncate()
        file.write(f"{os.getpid()}\n")
        file.flush()
        try:
            yield
        finally:
            fcntl.flock(file, fcntl.LOCK_UN)


def _truncate_csv_logger(run_dir: Path, frames: int) -> None:
    """Drops the CSVLogger rows written after the checkpoint (they will be written again)."""
    for path in (run_dir / "csv" / "scalars").rglob("*.csv"):
        lines = path.read_text().splitlines(keepends=True)
        path.write_text("".join(line for line in lines if int(line.split(",")[0]) <= frames))


def _checkpoint_frames(run_dir: Path) -> int:
    from torchrl_lcbt.trainers.checkpoint import load_checkpoint

    return int(load_checkpoint(run_dir / CHECKPOINT)["monitor"]["frames"])


def train(config: Config, notice: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Runs (or resumes) one training run and returns its summary (also in ``summary.json``).

    Every bad input raises :class:`~torchrl_lcbt.trainers.config.ConfigError` before anything is
    written; Ctrl-C (SIGINT) stops the run after the current batch with a checkpoint and raises
    :class:`~torchrl_lcbt.trainers.monitor.Interrupted`. ``notice`` gets the messages for the
    user (a frame count rounded up to whole batches); default: stderr.
    """
    notice = notice or (lambda message: print(f"lcbt-train: {message}", file=sys.stderr))
    # 1. check everything the user gave, before anything is written
    given_frames = config.frames
    config = resolve(config)
    check_device(config.device)
    check_compiler(config)
    if given_frames is not None and given_frames != config.frames:
        notice(
            f"--frames {given_frames} is rounded up to {config.frames}, a whole number of "
            f"batches of --frames-per-batch {config.frames_per_batch}"
        )
    target_policy = None
    if config.target is not None:
        target_policy = load_target_policy(config.target, make_base_env(config))
    run_dir = prepare_run_dir(config)
    config = dataclasses.replace(config, out=str(run_dir))
    with locked(run_dir):
        resuming = config.resume is not None and (run_dir / CHECKPOINT).is_file()
        if resuming and (run_dir / SUMMARY).is_file():
            # The run is complete (summary.json is written last): nothing to train again.
            return json.loads((run_dir / SUMMARY).read_text())
        if resuming and not settings.get_settings(config.env).analytic_target:
            # A checkpoint restores the project's envs exactly (their tensors and start-state
            # RNG); a Gymnasium simulator's state (Pendulum's angle, MuJoCo's qpos) is not saved.
            raise ConfigError(
                f"--resume {run_dir}: a run on the Gymnasium benchmark {config.env} cannot be "
                "resumed (the simulator's state is not in the checkpoint); start it again with --out"
            )
        if resuming:
            frames = _checkpoint_frames(run_dir)  # a corrupt checkpoint fails here, one line
        else:
            save_config(config, run_dir / "config.json")
            if config.resume is not None and config.logger == "csv":
                # --resume of a run stopped before its first checkpoint: it starts again
                _truncate_csv_logger(run_dir, 0)
        id_file = run_dir / "wandb_run_id"
        if not id_file.is_file():
            id_file.write_text(uuid.uuid4().hex[:12])

        # 2. the process-wide settings, the one seed, the attack and the logger
        configure_process(config)
        seed_everything(config.seed)
        attack = make_attack(config, target_policy)
        logger = make_logger(config, run_dir, id_file.read_text().strip())
        if resuming and config.logger == "csv":
            _truncate_csv_logger(run_dir, frames)
        run = Run(config, run_dir, attack, target_policy, logger, resuming)

        # 3. the algorithm's loop
        try:
            with run.interrupt.catching():
                return ALGORITHMS[config.algo].train(run)
        finally:
            if isinstance(logger, WandbLogger):
                logger.experiment.finish()


def resume_config(run_dir: str | Path) -> Config:
    """The configuration saved in a run folder, ready to pass to :func:`train` (with ``resume``)."""
    try:
        config = load_config(Path(run_dir) / "config.json")
    except ConfigError as err:
        raise ConfigError(f"--resume {run_dir}: {err}") from None
    return dataclasses.replace(config, resume=str(run_dir))
