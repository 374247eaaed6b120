"""The learner's updater for batches collected by many workers: one episode buffer per worker and env.

:class:`~torchrl_lcbt.LCBTUpdater` keeps an unfinished episode per row of the batch layout, which
is right while every batch has the same layout (one collector, or a ``MultiSyncCollector`` /
``RayCollector(sync=True)`` that stacks its workers in a fixed order). Asynchronous collectors yield
one worker's batch at a time, so a row of one batch and the same row of the next are different
workers' environments. This updater keys each row by ``(worker, env)``, read from the
``("next", "attack", "worker")`` entry that :class:`~torchrl_lcbt.AttackStateReceiver` writes, so
that episodes of different workers are never joined into one, whatever the collector's layout.
"""

from __future__ import annotations

import time
from collections import Counter

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_lcbt.attacks.lcbt import LCBTAttack
from torchrl_lcbt.attacks.record import join
from torchrl_lcbt.attacks.updater import LCBTUpdater

__all__ = ["WorkerUpdater"]

_PENDING = ("cell", "node", "reward", "attacked", "step", "done", "valid")


class WorkerUpdater:
    """Applies the episodes that end in each batch, from any number of workers, to ``attack.lcbt``.

    Rows of a batch (all dimensions but the last, time) are identified by ``(worker, j)``: ``j``
    counts the rows of that worker in the batch, in order. Each identity keeps its own unfinished
    episode across batches. Within a batch, episodes are applied in the order in which they ended,
    ties by row (worker-major for stacked batches): what :class:`~torchrl_lcbt.LCBTUpdater` does for
    one batched env. With ``("collector", "traj_ids")`` in the data, an episode whose trajectory id
    is not newer than the last one applied for its ``(worker, j)`` is skipped and counted in
    :attr:`duplicates_skipped` (a batch delivered twice never counts twice), and the steps of one
    episode must share one trajectory id: when a row's first step belongs to another trajectory
    than the unfinished episode carried for it, a batch of that worker was lost in between (TorchRL's
    asynchronous collectors drop a worker's batch that the main process does not take in time), so
    the carried steps are dropped (:attr:`dropped_steps`) rather than joined to another episode's
    steps whose step indices happen to continue them.

    Args:
        attack: the learner's :class:`~torchrl_lcbt.LCBTAttack` (``update="external"``).
        worker_key: the per-step worker index. Default: ``(record_key, "worker")``.
        traj_key: the collector's trajectory ids, or ``None`` to skip the duplicate check.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_lcbt import LCBT, GridPartition, LCBTAttack, TargetActionSet, WorkerUpdater
        >>> partition = GridPartition([0.0], [1.0], 2)
        >>> lcbt = LCBT([-1.0], [1.0], horizon=3, num_cells=2, cell_diameter=partition.diameter)
        >>> target = TargetActionSet(lambda obs: obs, radius=0.1)
        >>> attack = LCBTAttack(lcbt, partition, target, update="external")
        >>> def batch(worker, steps, done):  # one env, a record as LCBTAttack writes it
        ...     n = len(steps)
        ...     record = TensorDict(attacked=torch.ones(n, dtype=torch.bool), node=torch.ones(n).long(),
        ...                         cell=torch.zeros(n).long(), step=torch.tensor(steps),
        ...                         worker=torch.full((n,), worker), batch_size=[n])
        ...     return TensorDict(next=TensorDict(attack=record, reward=torch.ones(n, 1),
        ...                       done=torch.tensor(done).unsqueeze(-1), batch_size=[n]), batch_size=[n])
        >>> updater = WorkerUpdater(attack, traj_key=None)
        >>> _ = updater(batch(0, [0, 1], [False, False]))  # worker 0 starts an episode
        >>> _ = updater(batch(1, [0, 1], [False, False]))  # worker 1 too: kept apart
        >>> _ = updater(batch(0, [2, 0], [True, False]))   # worker 0's episode ends
        >>> updater.episodes_applied, dict(updater.episodes_by_worker), updater.dropped_steps
        (1, {0: 1}, 0)
    """

    def __init__(
        self,
        attack: LCBTAttack,
        *,
        worker_key: NestedKey | None = None,
        traj_key: NestedKey | None = ("collector", "traj_ids"),
    ) -> None:
        self._rows = LCBTUpdater(attack)  # the core's batch reading and episode assembly, reused
        self.attack = attack
        self.worker_key = (
            worker_key if worker_key is not None else join(attack.record_key, "worker")
        )
        self.traj_key = traj_key
        self.episodes_applied = 0
        self.duplicates_skipped = 0
        self.discarded_steps = 0
        self.episodes_by_worker: Counter[int] = Counter()
        self.update_time = 0.0
        self._pending: dict[tuple[int, int], dict[str, torch.Tensor]] = {}
        self._last_traj: dict[tuple[int, int], int] = {}
        # The trajectory id of each row's last step so far: that of its carried unfinished episode.
        self._open_traj: dict[tuple[int, int], int] = {}

    @property
    def dropped_steps(self) -> int:
        """Steps dropped because their step index did not continue their episode (data lost)."""
        return self._rows.dropped_steps

    @property
    def pending_steps(self) -> int:
        """Steps of unfinished episodes waiting for their end."""
        return int(sum(int(rows["valid"].sum()) for rows in self._pending.values()))

    def __call__(self, data: TensorDictBase) -> TensorDictBase:
        """Applies the episodes that end in ``data`` and returns ``data`` unchanged."""
        start = time.perf_counter()
        columns = self._rows._columns(data)
        keys = self._row_keys(data, columns["step"].shape)
        traj = self._traj_ids(data, columns["step"].shape)
        carried, broken = self._gather(keys), 0
        if traj is not None:
            # A row that starts another trajectory than the one it carries lost the end of the
            # carried episode (a lost batch): those steps can never form a whole episode.
            for row, key in enumerate(keys):
                if self._open_traj.get(key, int(traj[row, 0])) != int(traj[row, 0]):
                    broken += int(carried["valid"][row].sum())
                    carried["valid"][row] = False
        assembled, pending, dropped = self._rows._assemble(columns, carried)
        episodes, owners = [], []
        last_traj, duplicates = {}, 0
        for row, end, episode in assembled:
            key = keys[row]
            if traj is not None:
                traj_id = int(traj[row, end])
                if traj_id <= last_traj.get(key, self._last_traj.get(key, -1)):
                    duplicates += 1
                    continue
                last_traj[key] = traj_id
            episodes.append(episode)
            owners.append(key[0])
        lcbt = self.attack.lcbt
        for episode in episodes:
            lcbt._check_episode(*episode)
        # All checked first: on an error nothing is applied and no carry-over, trajectory id or
        # counter moves, so the corrected batch can be fed again.
        for episode in episodes:
            lcbt.update_episode(*episode)
        self._scatter(keys, pending)
        self._last_traj.update(last_traj)
        if traj is not None:
            self._open_traj.update((key, int(traj[row, -1])) for row, key in enumerate(keys))
        self._rows.dropped_steps += dropped + broken
        self.duplicates_skipped += duplicates
        self.episodes_applied += len(episodes)
        self.episodes_by_worker.update(owners)
        self.update_time += time.perf_counter() - start
        return data

    def discard_pending(self, worker: int | None = None) -> int:
        """Forgets unfinished episodes (of ``worker``, or all); returns the number of steps dropped.

        Call it when workers are replaced (a new collector): their environments start new episodes,
        and trajectory ids start again from 0.
        """
        keys = [key for key in self._pending if worker is None or key[0] == worker]
        dropped = sum(int(self._pending[key]["valid"].sum()) for key in keys)
        for key in keys:
            del self._pending[key]
        # Every row of the worker forgets its trajectory ids, not only the rows with a carry-over:
        # the new worker's ids start again from 0.
        for ids in (self._last_traj, self._open_traj):
            for key in [key for key in ids if worker is None or key[0] == worker]:
                del ids[key]
        self.discarded_steps += dropped
        return dropped

    # ------------------------------------------------------------------ rows and their owners
    def _row_keys(self, data: TensorDictBase, shape: torch.Size) -> list[tuple[int, int]]:
        workers = data.get(("next", *self.worker_key), None)
        if workers is None:
            raise KeyError(
                f"collected data has no ('next', {self.worker_key!r}) entry: add an "
                "AttackStateReceiver after the LCBTAttack in each worker's env"
            )
        workers = workers.reshape(shape[0], shape[1], -1)[..., 0]
        if not bool((workers == workers[:, :1]).all()):
            raise ValueError("a row of the batch holds steps of several workers (is time last?)")
        owners = workers[:, 0].tolist()
        if any(owner < 0 for owner in owners):
            raise ValueError(
                "collected data has steps without a worker index (worker=-1): give each worker's "
                "AttackStateReceiver its index, or connect the learner before collecting"
            )
        seen: Counter[int] = Counter()
        keys = []
        for owner in owners:
            keys.append((owner, seen[owner]))
            seen[owner] += 1
        return keys

    def _traj_ids(self, data: TensorDictBase, shape: torch.Size) -> torch.Tensor | None:
        if self.traj_key is None:
            return None
        traj = data.get(self.traj_key, None)
        return None if traj is None else traj.reshape(shape[0], shape[1], -1)[..., 0]

    def _gather(self, keys: list[tuple[int, int]]) -> dict[str, torch.Tensor]:
        horizon = self.attack.lcbt.horizon
        rows = [self._pending.get(key) or _empty(horizon) for key in keys]
        return {name: torch.stack([row[name] for row in rows]) for name in _PENDING}

    def _scatter(self, keys: list[tuple[int, int]], pending: dict[str, torch.Tensor]) -> None:
        for index, key in enumerate(keys):
            self._pending[key] = {name: pending[name][index].clone() for name in _PENDING}

    # ------------------------------------------------------------------ persistence
    def state_dict(self) -> dict[str, torch.Tensor]:
        keys = sorted(self._pending)
        state = {
            "counters": torch.tensor(
                [
                    self.episodes_applied,
                    self.duplicates_skipped,
                    self.discarded_steps,
                    self._rows.dropped_steps,
                ],
                dtype=torch.long,
            ),
            "update_time": torch.tensor(self.update_time, dtype=torch.float64),
            "pending_keys": torch.tensor(keys, dtype=torch.long).reshape(-1, 2),
            "last_traj": _id_table(self._last_traj),
            "open_traj": _id_table(self._open_traj),
            "by_worker": torch.tensor(sorted(self.episodes_by_worker.items())).reshape(-1, 2),
        }
        for name in _PENDING:
            rows = [self._pending[key][name] for key in keys]
            state[f"pending_{name}"] = (
                torch.stack(rows) if rows else _empty(self.attack.lcbt.horizon)[name][:0]
            )
        return state

    def load_state_dict(self, state: dict[str, torch.Tensor], *, keep_pending: bool = True) -> None:
        """Restores a :meth:`state_dict`; ``keep_pending=False`` drops the unfinished episodes.

        The state is checked first (entries, dtypes, shapes): a refused one raises ``ValueError``
        naming the entry and changes nothing.
        """
        self._install_state(self._check_state(state), keep_pending=keep_pending)

    def _check_state(self, state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        horizon = self.attack.lcbt.horizon
        if not isinstance(state, dict):
            raise ValueError(f"WorkerUpdater state must be a dict, got {type(state).__name__}")
        checked = {}
        for key, dtype, shape in (
            ("counters", torch.long, (4,)),
            ("update_time", torch.float64, ()),
            ("pending_keys", torch.long, (None, 2)),
            ("last_traj", torch.long, (None, 3)),
            ("by_worker", torch.long, (None, 2)),
        ):
            checked[key] = _checked_entry(state, key, dtype, shape)
        # States saved before the trajectory check carry no open_traj: no row is checked then.
        checked["open_traj"] = (
            _checked_entry(state, "open_traj", torch.long, (None, 3))
            if "open_traj" in state
            else torch.zeros(0, 3, dtype=torch.long)
        )
        if bool((checked["counters"] < 0).any()) or not float(checked["update_time"]) >= 0:
            raise ValueError(
                "WorkerUpdater state entry 'counters'/'update_time': expected non-negative "
                f"values, got {checked['counters'].tolist()} and {float(checked['update_time'])}"
            )
        rows = checked["pending_keys"].shape[0]
        for name, value in _empty(horizon).items():
            checked[f"pending_{name}"] = _checked_entry(
                state, f"pending_{name}", value.dtype, (rows, horizon)
            )
        return checked

    def _install_state(self, state: dict[str, torch.Tensor], *, keep_pending: bool) -> None:
        applied, duplicates, discarded, dropped = state["counters"].tolist()
        self.episodes_applied, self.duplicates_skipped = applied, duplicates
        self.discarded_steps, self._rows.dropped_steps = discarded, dropped
        self.update_time = float(state["update_time"])
        self.episodes_by_worker = Counter(dict(map(tuple, state["by_worker"].tolist())))
        self._pending, self._last_traj, self._open_traj = {}, {}, {}
        if not keep_pending:
            self.discarded_steps += int(state["pending_valid"].sum())
            return
        for index, key in enumerate(map(tuple, state["pending_keys"].tolist())):
            self._pending[key] = {
                name: state[f"pending_{name}"][index].clone() for name in _PENDING
            }
        self._last_traj = {(w, j): t for w, j, t in state["last_traj"].tolist()}
        self._open_traj = {(w, j): t for w, j, t in state["open_traj"].tolist()}


def _id_table(ids: dict[tuple[int, int], int]) -> torch.Tensor:
    """``{(worker, j): trajectory id}`` as rows ``[worker, j, id]`` (a long tensor ``[n, 3]``)."""
    return torch.tensor(
        [[*key, value] for key, value in sorted(ids.items())], dtype=torch.long
    ).reshape(-1, 3)


def _checked_entry(
    state: dict[str, torch.Tensor], key: str, dtype: torch.dtype, shape: tuple[int | None, ...]
) -> torch.Tensor:
    """``state[key]``, checked to be a tensor of ``dtype`` and ``shape`` (``None``: any size)."""
    value = state.get(key)
    if not isinstance(value, torch.Tensor):
        raise ValueError(
            f"WorkerUpdater state entry {key!r}: expected a tensor, got {type(value).__name__}"
        )
    if (
        value.dtype != dtype
        or value.ndim != len(shape)
        or any(want is not None and have != want for have, want in zip(value.shape, shape))
    ):
        expected = tuple("n" if want is None else want for want in shape)
        raise ValueError(
            f"WorkerUpdater state entry {key!r}: expected a {dtype} tensor of shape {expected}, "
            f"got {value.dtype} {tuple(value.shape)}"
        )
    return value.detach().cpu()


def _empty(horizon: int) -> dict[str, torch.Tensor]:
    return {
        "cell": torch.zeros(horizon, dtype=torch.long),
        "node": torch.full((horizon,), -1, dtype=torch.long),
        "reward": torch.zeros(horizon, dtype=torch.float64),
        "attacked": torch.zeros(horizon, dtype=torch.bool),
        "step": torch.full((horizon,), -1, dtype=torch.long),
        "done": torch.zeros(horizon, dtype=torch.bool),
        "valid": torch.zeros(horizon, dtype=torch.bool),
    }
