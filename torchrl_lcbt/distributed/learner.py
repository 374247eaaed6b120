"""The learner of a multi-worker attack: the single writer of the trees, which pushes them to workers.

Each collection worker (a process of a TorchRL multi-process collector, or a Ray actor of a
``RayCollector``) runs the env with its own :class:`~torchrl_lcbt.LCBTAttack` (``update="external"``)
followed by an :class:`~torchrl_lcbt.AttackStateReceiver`. The learner receives the collected
batches, applies the episodes that finished (:class:`~torchrl_lcbt.WorkerUpdater`, one buffer per
worker and env) to its own LCBT, then pushes the new state to every worker:

* multi-process collectors: through TorchRL's weight-sync mechanism,
  ``collector.update_policy_weights_(state, model_id=receiver_path)`` with the
  :class:`~torchrl_lcbt.LCBTStateScheme` that :meth:`AttackLearner.weight_sync_schemes` provides;
* ``RayCollector``: through Ray's object store, one ``ray.put`` per update and a
  ``cascade_execute`` call per actor. TorchRL's ``RayWeightSyncScheme`` is not used: it receives
  into buffers pre-allocated from the receiving module's parameters (fixed shapes, over
  ``torch.distributed``), and the attack state changes size as the trees grow. Ray runs an actor's
  calls in submission order, so a state pushed after batch ``n`` is installed before the actor
  collects anything it is asked for later;
* a single-process ``Collector``: directly.

See ``docs/multiprocess.md`` for the ordering this gives and the measured comparison.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.collectors import BaseCollector, MultiCollector
from torchrl.weight_update.utils import _resolve_attr

from torchrl_lcbt.algorithm.state_checks import check_lcbt_state
from torchrl_lcbt.attacks.lcbt import LCBTAttack
from torchrl_lcbt.distributed.shared_state import lcbt_state
from torchrl_lcbt.distributed.state_sync import LCBTStateScheme
from torchrl_lcbt.distributed.worker_updater import WorkerUpdater

__all__ = ["AttackLearner", "WorkerLostError"]


class WorkerLostError(RuntimeError):
    """A collection worker died or stopped answering; the learner's attack state is intact."""


class AttackLearner:
    """Applies every worker's finished episodes to one LCBT and sends the result back to the workers.

    Args:
        attack: the learner's own :class:`~torchrl_lcbt.LCBTAttack` (``update="external"``), built
            like the workers' (same LCBT settings, partition and target); it is not put in any env.
        receiver_path: where each worker collector finds its env's receiver, e.g.
            ``receiver_path(make_worker_env())`` (:func:`~torchrl_lcbt.receiver_path`).
        state_timeout: seconds after which a multi-process worker that is alive but has not
            acknowledged a pushed state is declared stuck. Default ``None``: wait while it lives
            (see :class:`~torchrl_lcbt.LCBTStateScheme`).

    Examples:
        >>> import torch
        >>> from torchrl.collectors import Collector
        >>> from torchrl.envs import Compose, StepCounter, TransformedEnv
        >>> from torchrl_lcbt import (AttackLearner, AttackStateReceiver, GridPartition, LCBT,
        ...                           LCBTAttack, TargetActionSet, receiver_path)
        >>> from torchrl_lcbt.envs import make_env
        >>> def make_attack():
        ...     partition = GridPartition([-1.0], [1.0], cells_per_dim=16)
        ...     lcbt = LCBT([-1.0], [1.0], 10, 16, cell_diameter=partition.diameter, nu1=8.0, rho=0.5)
        ...     target = TargetActionSet(lambda obs: -obs / 2, radius=0.0625)
        ...     return LCBTAttack(lcbt, partition, target, update="external")
        >>> def make_worker_env():
        ...     attack = make_attack()
        ...     return TransformedEnv(make_env("slider", seed=0), Compose(
        ...         StepCounter(10), attack, AttackStateReceiver(attack)))
        >>> learner = AttackLearner(make_attack(), receiver_path(make_worker_env()))
        >>> learner.receiver_path
        'env.transform[2]'
        >>> make = lambda: Collector(make_worker_env(), lambda td: td.set("action", torch.ones(1)),
        ...                          frames_per_batch=50, total_frames=200)
        >>> for batch in learner.collect(make):
        ...     pass
        >>> learner.stats()["frames"], learner.attack.lcbt.episodes == learner.stats()["episodes"]
        (200, True)
    """

    def __init__(
        self, attack: LCBTAttack, receiver_path: str, *, state_timeout: float | None = None
    ) -> None:
        if not isinstance(attack, LCBTAttack):
            raise TypeError(f"attack must be an LCBTAttack, got {type(attack).__name__}")
        if attack.update != "external":
            raise ValueError(
                f"the learner's attack must be built with update='external', got {attack.update!r}"
            )
        if not isinstance(receiver_path, str) or not receiver_path.startswith("env"):
            raise ValueError(
                f"receiver_path must be an attribute path from a collector such as "
                f"'env.transform[1]', got {receiver_path!r}"
            )
        self.attack = attack
        self.receiver_path = receiver_path
        self.state_timeout = None if state_timeout is None else float(state_timeout)
        self.updater = WorkerUpdater(attack)
        self.frames = 0
        self.attack_cost = 0
        self.attack_loss = 0
        self.attacked = 0
        self.max_lag = 0
        self._lag_sum = 0
        self.pushes = 0
        self.push_time = 0.0
        self.restarts = 0
        self._ray_pending: list[Any] = []

    # ------------------------------------------------------------------ wiring
    def weight_sync_schemes(self) -> dict[str, LCBTStateScheme]:
        """``{receiver_path: scheme}`` for a multi-process collector's ``weight_sync_schemes``.

        A scheme serves one collector: call this again for each new collector.
        """
        return {self.receiver_path: LCBTStateScheme(timeout=self.state_timeout)}

    def state(self) -> TensorDict:
        """The current attack state (:func:`~torchrl_lcbt.lcbt_state` of the learner's trees)."""
        return lcbt_state(self.attack.lcbt)

    def connect(self, collector: BaseCollector) -> None:
        """Gives every worker its index (Ray, one process) and the current state, before collecting."""
        if _is_ray(collector):
            import ray

            ray.get(
                [
                    remote.cascade_execute.remote(f"{self.receiver_path}.bind", index)
                    for index, remote in enumerate(collector.remote_collectors)
                ]
            )
        elif not isinstance(collector, MultiCollector):
            receiver = _resolve_attr(collector, self.receiver_path)
            if receiver.worker is None:
                receiver.bind(0)
        self.push(collector, wait=True)

    # ------------------------------------------------------------------ one batch
    def update(self, batch: TensorDictBase) -> int:
        """Applies the episodes that end in ``batch``; returns how many were applied."""
        k_before = self.attack.lcbt.episodes
        before, dropped = self.updater.episodes_applied, self.updater.dropped_steps
        self.updater(batch)
        self._count(batch, k_before)
        if self.updater.dropped_steps > dropped:
            warnings.warn(
                f"AttackLearner dropped {self.updater.dropped_steps - dropped} collected steps "
                "whose episode was not delivered whole (no episode is applied in part): a batch "
                "was lost between a worker and the learner. TorchRL's asynchronous collectors "
                "drop a worker's batch when the main process has not made room for it within "
                "1 s; stats()['dropped_steps'] counts them",
                stacklevel=2,
            )
        return self.updater.episodes_applied - before

    def _count(self, batch: TensorDictBase, k_before: int) -> None:
        attack = self.attack
        key = attack.record_key
        record = batch.get(("next", key) if isinstance(key, str) else ("next", *key))
        dim = attack.lcbt.dim
        agent = batch.get(attack.action_key).reshape(-1, dim)
        executed = record.get("action").reshape(-1, dim)
        observation = batch.get(attack.observation_key)
        observation = observation.reshape(agent.shape[0], -1)
        attacked = record.get("attacked").reshape(-1)
        self.frames += agent.shape[0]
        self.attack_cost += int((executed != agent).any(-1).sum())
        self.attack_loss += int((~attack.target.contains(observation, agent)).sum())
        self.attacked += int(attacked.sum())
        version = record.get("version", None)
        if version is not None and bool(attacked.any()):
            # Lag of a decision: episodes the learner had applied when the batch arrived that the
            # deciding worker's trees did not hold yet.
            lag = k_before - version.reshape(-1)[attacked]
            self.max_lag = max(self.max_lag, int(lag.max()))
            self._lag_sum += int(lag.sum())

    def push(self, collector: BaseCollector, *, wait: bool = False) -> None:
        """Sends the current state to every worker of ``collector``.

        Multi-process collectors block until every worker acknowledged. Ray pushes block only with
        ``wait=True``: otherwise failures of earlier pushes are raised here, at the next push.
        """
        start = time.perf_counter()
        state = self.state()
        if _is_ray(collector):
            self._push_ray(collector, state, wait)
        elif isinstance(collector, MultiCollector):
            schemes = getattr(collector, "_weight_sync_schemes", None) or {}
            if self.receiver_path not in schemes:
                raise KeyError(
                    f"the collector has no weight-sync scheme for {self.receiver_path!r}: build it "
                    "with weight_sync_schemes={..., **learner.weight_sync_schemes()}"
                )
            collector.update_policy_weights_(
                TensorDict({"__extra_state__": state}, batch_size=[]), model_id=self.receiver_path
            )
        else:
            _resolve_attr(collector, self.receiver_path).receive(state)
        self.pushes += 1
        self.push_time += time.perf_counter() - start

    def _push_ray(self, collector: Any, state: TensorDict, wait: bool) -> None:
        import ray

        done, self._ray_pending = ray.wait(
            self._ray_pending, num_returns=len(self._ray_pending), timeout=0
        )
        ray.get(done)  # raises the error of a failed earlier push
        reference = ray.put(state)
        futures = [
            remote.cascade_execute.remote(f"{self.receiver_path}.receive", reference)
            for remote in collector.remote_collectors
        ]
        if wait:
            ray.get(futures)
        else:
            self._ray_pending += futures

    # ------------------------------------------------------------------ the run
    def collect(
        self,
        make_collector: Callable[[], BaseCollector],
        *,
        total_frames: int | None = None,
        max_restarts: int = 0,
        checkpoint: str | Path | None = None,
        push_every: int = 1,
    ) -> Iterator[TensorDictBase]:
        """Iterates over the batches of ``make_collector()``, updating and pushing after each.

        If a worker dies, the batch it was collecting never arrives (with a synchronous collector,
        neither do the other workers' parts of it); nothing of it is applied and every episode
        already applied stays. With ``max_restarts > 0`` a new collector is built, the unfinished
        episodes of the old one are discarded (their envs are gone), the state is pushed to the new
        workers and the run goes on; otherwise :class:`WorkerLostError` is raised. ``checkpoint``:
        a file where the learner's state is saved when a worker is lost.

        Args:
            make_collector: builds the collector (called again on each restart). Multi-process
                collectors must carry ``weight_sync_schemes=self.weight_sync_schemes()``.
            total_frames: stop after this many frames (default: when the collector ends).
            max_restarts: how many lost workers the run survives.
            checkpoint: where to save :meth:`state_dict` when a worker is lost.
            push_every: push the state after every ``push_every``-th batch only. Each push sends
                the whole state (see ``docs/multiprocess.md``, "Cost"); fewer pushes make
                decisions lag by up to ``push_every`` batches.
        """
        if isinstance(push_every, bool) or not isinstance(push_every, int) or push_every < 1:
            raise ValueError(f"push_every must be a positive int, got {push_every!r}")
        collector = make_collector()
        batches = 0
        try:
            self.connect(collector)
            iterator = iter(collector)
            while total_frames is None or self.frames < total_frames:
                try:
                    batch = next(iterator)
                    self.update(batch)
                    batches += 1
                    if batches % push_every == 0:
                        self.push(collector)
                except StopIteration:
                    return
                except Exception as error:
                    if not _is_worker_failure(error, collector):
                        raise
                    message = self._lost_message(error, checkpoint)
                    _shutdown(collector)
                    if self.restarts >= max_restarts:
                        raise WorkerLostError(message) from error
                    warnings.warn(f"{message} Restarting the collector.", stacklevel=2)
                    self.restarts += 1
                    self.updater.discard_pending()
                    collector = make_collector()
                    self.connect(collector)
                    iterator = iter(collector)
                    continue
                yield batch
        finally:
            _shutdown(collector)

    def _lost_message(self, error: Exception, checkpoint: str | Path | None) -> str:
        lcbt = self.attack.lcbt
        message = (
            f"a collection worker was lost ({type(error).__name__}: {error}). The attack state is "
            f"consistent: it holds k={lcbt.episodes} whole episodes ({lcbt.num_nodes} nodes) "
            f"after {self.frames} frames; the batch in flight was not applied and "
            f"{self.updater.pending_steps} steps of unfinished episodes are discarded."
        )
        if checkpoint is not None:
            self.save(checkpoint)
            message += f" Saved to {checkpoint} (AttackLearner.load resumes from it)."
        return message

    # ------------------------------------------------------------------ counters and persistence
    def stats(self) -> dict[str, float]:
        """Counters of the whole run, summed over workers (``|tau|``, ``|alpha|``, lag, timing)."""
        return {
            "frames": self.frames,
            "episodes": self.attack.lcbt.episodes,
            "num_nodes": self.attack.lcbt.num_nodes,
            "attack_cost": self.attack_cost,
            "attack_loss": self.attack_loss,
            "attacked": self.attacked,
            "max_lag": self.max_lag,
            "mean_lag": self._lag_sum / self.attacked if self.attacked else math.nan,
            "pushes": self.pushes,
            "push_time": self.push_time,
            "update_time": self.updater.update_time,
            "dropped_steps": self.updater.dropped_steps,
            "discarded_steps": self.updater.discarded_steps,
            "duplicates_skipped": self.updater.duplicates_skipped,
            "restarts": self.restarts,
        }

    def state_dict(self) -> dict[str, Any]:
        counters = [self.frames, self.attack_cost, self.attack_loss, self.attacked, self.max_lag]
        counters += [self._lag_sum, self.pushes, self.restarts]
        return {
            "lcbt": self.attack.lcbt.state_dict(),
            "updater": self.updater.state_dict(),
            "counters": torch.tensor(counters, dtype=torch.long),
            "push_time": torch.tensor(self.push_time, dtype=torch.float64),
        }

    def load_state_dict(self, state: dict[str, Any], *, keep_pending: bool = False) -> None:
        """Restores :meth:`state_dict`. ``keep_pending=False`` (default): the workers are new.

        Every part is checked before any is installed: a refused state raises ``ValueError``
        naming the entry and leaves the learner, its LCBT and its updater as they were.
        """
        for key in ("lcbt", "updater", "counters", "push_time"):
            if key not in state:
                raise ValueError(
                    f"AttackLearner state has no {key!r} entry (keys: {sorted(state)})"
                )
        lcbt = check_lcbt_state(self.attack.lcbt, state["lcbt"])
        updater = self.updater._check_state(state["updater"])
        counters, push_time = state["counters"], state["push_time"]
        if (
            not isinstance(counters, torch.Tensor)
            or counters.dtype != torch.long
            or counters.shape != (8,)
            or bool((counters < 0).any())
        ):
            raise ValueError(
                "AttackLearner state entry 'counters': expected 8 non-negative longs, got "
                f"{counters!r}"
            )
        if not isinstance(push_time, torch.Tensor) or push_time.numel() != 1:
            raise ValueError(
                f"AttackLearner state entry 'push_time': expected a scalar tensor, got {push_time!r}"
            )
        self.attack.lcbt._install_state(lcbt)
        self.updater._install_state(updater, keep_pending=keep_pending)
        (
            self.frames,
            self.attack_cost,
            self.attack_loss,
            self.attacked,
            self.max_lag,
            self._lag_sum,
            self.pushes,
            self.restarts,
        ) = counters.tolist()
        self.push_time = float(state["push_time"])

    def save(self, path: str | Path) -> None:
        """Writes :meth:`state_dict` to ``path`` atomically (a crash never leaves half a file)."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        torch.save(self.state_dict(), tmp)
        tmp.replace(path)

    def load(self, path: str | Path, *, keep_pending: bool = False) -> None:
        self.load_state_dict(torch.load(path, weights_only=True), keep_pending=keep_pending)


def _is_ray(collector: Any) -> bool:
    return type(collector).__name__ == "RayCollector" and hasattr(collector, "remote_collectors")


def _is_worker_failure(error: Exception, collector: BaseCollector | None = None) -> bool:
    """Whether ``error`` means a collection worker was lost (rather than a bug to re-raise).

    Besides the errors TorchRL raises for a dead worker, any error raised while one of the
    collector's worker processes has died counts: TorchRL's own teardown of the other workers can
    fail first (it closes a worker 0.1 s after terminating it and raises ``ValueError`` when that
    worker has not exited yet, which happens on a loaded machine).
    """
    if isinstance(error, TimeoutError):
        return True
    if isinstance(error, RuntimeError) and (
        "process failed" in str(error) or "Failed to gather" in str(error)
    ):
        return True
    if collector is not None and _dead_workers(collector):
        return True
    try:
        from ray.exceptions import RayActorError
    except ImportError:
        return False
    return isinstance(error, RayActorError)


def _dead_workers(collector: BaseCollector) -> list[int]:
    """Indices of the collector's worker processes that exited with an error (killed included)."""
    dead = []
    for index, process in enumerate(getattr(collector, "procs", None) or ()):
        try:
            code = process.exitcode
        except ValueError:  # a closed Process object: TorchRL closed it after it died
            continue
        if code is not None and code != 0:
            dead.append(index)
    return dead


def _shutdown(collector: BaseCollector) -> None:
    try:
        collector.shutdown()
    except Exception:  # a collector whose workers died may fail to shut down cleanly
        pass
