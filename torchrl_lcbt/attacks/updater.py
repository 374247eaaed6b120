"""Rebuilds finished episodes from collected data and applies them to the LCBT trees.

With ``LCBTAttack(..., update="external")`` the transform only records; this updater, called on every
collected batch (as a collector ``postproc`` or ``post_collect_hook``, or in a training loop), is the
single writer of the trees. Episodes cut by batch boundaries are carried over to the next batch.
"""

from __future__ import annotations

import time

import torch
from tensordict import TensorDictBase

from torchrl_lcbt.attacks.lcbt import LCBTAttack
from torchrl_lcbt.attacks.record import join

__all__ = ["LCBTUpdater"]

_FIELDS = ("cell", "node", "reward", "attacked", "step")


class LCBTUpdater:
    """Applies the episodes that end in each collected batch to ``attack.lcbt``.

    The batch's last dimension is time and the dimensions before it index environments (the layout of
    TorchRL's collectors with ``split_trajs=False``). Episodes are applied in the order in which they
    ended, lower environment index first on ties, exactly as ``update="auto"`` would. A step whose
    ``("next", "attack", "step")`` does not continue the episode it is appended to (data lost in
    between) starts over: the broken prefix is dropped and counted in :attr:`dropped_steps`. A row
    that did not step in a partial step (its record repeats the step index before it) is skipped.

    Args:
        attack: an :class:`~torchrl_lcbt.LCBTAttack` built with ``update="external"``.

    Examples:
        >>> import torch
        >>> from torchrl.collectors import Collector
        >>> from torchrl.envs import GymEnv, StepCounter, TransformedEnv, Compose
        >>> from torchrl_lcbt import GridPartition, LCBT, LCBTAttack, LCBTUpdater, TargetActionSet
        >>> partition = GridPartition([-1.0, -1.0, -8.0], [1.0, 1.0, 8.0], cells_per_dim=4)
        >>> lcbt = LCBT([-2.0], [2.0], 10, partition.num_cells, cell_diameter=partition.diameter)
        >>> target = TargetActionSet(lambda obs: torch.zeros(*obs.shape[:-1], 1), radius=0.5)
        >>> attack = LCBTAttack(lcbt, partition, target, update="external")
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), Compose(StepCounter(10), attack))
        >>> updater = LCBTUpdater(attack)
        >>> collector = Collector(env, lambda td: td.set("action", torch.ones(1)), frames_per_batch=7,
        ...                       total_frames=28, postproc=updater)
        >>> for batch in collector:
        ...     pass
        >>> collector.shutdown()
        >>> updater.episodes_applied, lcbt.episodes  # 28 steps: two episodes of 10 finished
        (2, 2)
    """

    def __init__(self, attack: LCBTAttack) -> None:
        if not isinstance(attack, LCBTAttack):
            raise TypeError(f"LCBTUpdater needs an LCBTAttack, got {type(attack).__name__}")
        if attack.update != "external":
            raise ValueError(
                "LCBTUpdater needs an LCBTAttack built with update='external' (with update='auto' "
                "the transform applies episodes itself and they would be applied twice)"
            )
        self.attack = attack
        self.episodes_applied = 0
        self.dropped_steps = 0
        self.update_time = 0.0
        self._pending: dict[str, torch.Tensor] | None = None

    def __call__(self, data: TensorDictBase) -> TensorDictBase:
        """Applies the episodes that end in ``data`` and returns ``data`` unchanged."""
        start = time.perf_counter()
        columns = self._columns(data)
        assembled, pending, dropped = self._assemble(columns, self._pending)
        episodes = [episode for _, _, episode in assembled]
        for episode in episodes:
            self.attack.lcbt._check_episode(*episode)
        # All checked first: on an error nothing is applied and the carry-over stays the one
        # before this batch, so the corrected batch can be fed again.
        for episode in episodes:
            self.attack.lcbt.update_episode(*episode)
        self._pending = pending
        self.dropped_steps += dropped
        self.episodes_applied += len(episodes)
        self.update_time += time.perf_counter() - start
        return data

    # ------------------------------------------------------------------ reading the batch
    def _columns(self, data: TensorDictBase) -> dict[str, torch.Tensor]:
        key = self.attack.record_key
        if data.batch_dims == 0:
            raise ValueError("LCBTUpdater needs a batch with a time dimension, got batch size []")
        record = data.get(("next", key) if isinstance(key, str) else ("next", *key), None)
        if record is None:
            raise KeyError(
                f"collected data has no ('next', {key!r}) record: is the attack transform in the env?"
            )
        envs = data.batch_size[:-1].numel()
        steps = data.batch_size[-1]

        def flat(value: torch.Tensor) -> torch.Tensor:
            return value.reshape(envs, steps, -1)[..., 0]

        columns = {
            field: flat(data.get(("next", *join(key, field))))
            for field in _FIELDS
            if field != "reward"
        }
        columns["reward"] = flat(data.get(("next", "reward"))).double()
        columns["done"] = flat(data.get(("next", "done"))).bool()
        columns["valid"] = columns["step"] >= 0
        previous = data.get(join(key, "step"), None)
        if previous is not None:
            # A row that did not step in a partial step (a "_step" mask) keeps its record, step
            # index included: that transition is not part of any episode (docs/algorithm.md,
            # "Batches"), as the transform's own update="auto" skips it.
            columns["valid"] &= columns["step"] != flat(previous)
        return columns

    def _assemble(
        self, columns: dict[str, torch.Tensor], pending: dict[str, torch.Tensor] | None
    ) -> tuple[list[tuple[int, int, tuple]], dict[str, torch.Tensor], int]:
        """The episodes ending in ``columns`` after the carry-over ``pending``, changing nothing.

        Returns ``(episodes, carry-over, dropped)``: ``(row, end, episode)`` of every episode in
        application order (``end``: the time index of its last step in this batch), the new
        carry-over and the steps dropped as not contiguous; the caller commits the last two once
        the episodes are accepted. (The multi-worker updater of
        :mod:`torchrl_lcbt.distributed.worker_updater` reuses this with one buffer per worker.)
        """
        horizon = self.attack.lcbt.horizon
        envs, steps = columns["step"].shape
        if pending is None or pending["step"].shape[0] != envs:
            pending = {
                "cell": torch.zeros(envs, horizon, dtype=torch.long),
                "node": torch.full((envs, horizon), -1, dtype=torch.long),
                "reward": torch.zeros(envs, horizon, dtype=torch.float64),
                "attacked": torch.zeros(envs, horizon, dtype=torch.bool),
                "step": torch.full((envs, horizon), -1, dtype=torch.long),
                "done": torch.zeros(envs, horizon, dtype=torch.bool),
                "valid": torch.zeros(envs, horizon, dtype=torch.bool),
            }
        # Each row: the unfinished prefix carried from earlier batches, then this batch, in time order.
        joined = {name: torch.cat([pending[name], columns[name]], dim=1) for name in pending}
        ends = (joined["done"] & joined["valid"]).nonzero()
        order = torch.argsort(ends[:, 1] * envs + ends[:, 0])  # by end time, then env index
        last_end = torch.full((envs,), -1, dtype=torch.long)
        episodes = []
        dropped = 0
        for env, end in ends[order].tolist():
            begin = int(last_end[env]) + 1
            valid = joined["valid"][env, begin : end + 1]
            segment = {name: joined[name][env, begin : end + 1][valid] for name in _FIELDS}
            segment, lost = _contiguous(segment)
            dropped += lost
            if segment is not None:
                episodes.append((env, end - horizon, tuple(segment[name] for name in _FIELDS[:4])))
            last_end[env] = end
        # Carry the valid steps that follow each row's last end (at most `horizon`) to the next
        # batch, moved to the right end of the buffer in their order: with partial steps an
        # unfinished episode may span more than `horizon` transitions, but never more steps.
        width = joined["step"].shape[1]
        keep = (torch.arange(width).unsqueeze(0) > last_end.unsqueeze(1)) & joined["valid"]
        order = torch.argsort(keep.to(torch.int8), dim=1, stable=True)[:, width - horizon :]
        carry = {name: value.gather(1, order) for name, value in joined.items()}
        carry["valid"] = keep.gather(1, order)
        return episodes, carry, dropped

    # ------------------------------------------------------------------ persistence
    def state_dict(self) -> dict[str, torch.Tensor]:
        state = {
            "counters": torch.tensor(
                [self.episodes_applied, self.dropped_steps, self.update_time], dtype=torch.float64
            )
        }
        if self._pending is not None:
            state.update({f"pending_{name}": value for name, value in self._pending.items()})
        return state

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restores :meth:`state_dict`, once checked (a refused state raises ``ValueError``, naming
        the entry, and changes nothing)."""
        counters = state.get("counters") if isinstance(state, dict) else None
        if (
            not isinstance(counters, torch.Tensor)
            or counters.shape != (3,)
            or not bool(torch.isfinite(counters).all() and (counters >= 0).all())
        ):
            raise ValueError(
                "LCBTUpdater state entry 'counters': expected 3 non-negative finite values "
                f"(episodes applied, dropped steps, seconds), got {counters!r}"
            )
        horizon = self.attack.lcbt.horizon
        names = sorted(key[len("pending_") :] for key in state if key.startswith("pending_"))
        if names and names != sorted(_PENDING_DTYPES):
            raise ValueError(
                f"LCBTUpdater state: expected the pending entries {sorted(_PENDING_DTYPES)} or "
                f"none, got {names}"
            )
        shapes = set()
        for name in names:
            value = state[f"pending_{name}"]
            if (
                not isinstance(value, torch.Tensor)
                or value.dtype != _PENDING_DTYPES[name]
                or value.ndim != 2
                or value.shape[1] != horizon
            ):
                raise ValueError(
                    f"LCBTUpdater state entry 'pending_{name}': expected a "
                    f"{_PENDING_DTYPES[name]} tensor of shape (envs, {horizon}), got {value!r}"
                )
            shapes.add(tuple(value.shape))
        if len(shapes) > 1:
            raise ValueError(f"LCBTUpdater state: the pending entries differ in shape: {shapes}")
        applied, dropped, seconds = counters.tolist()
        self.episodes_applied, self.dropped_steps, self.update_time = (
            int(applied),
            int(dropped),
            float(seconds),
        )
        names = [key[len("pending_") :] for key in state if key.startswith("pending_")]
        self._pending = {name: state[f"pending_{name}"].clone() for name in names} or None


def _contiguous(segment: dict[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor] | None, int]:
    """The part of ``segment`` whose step indices run 0, 1, ..., L-1 up to its end (or ``None``),
    and the number of steps dropped before it."""
    step = segment["step"]
    starts = (step == 0).nonzero()
    if starts.numel() == 0:
        return None, step.numel()
    first = int(starts[-1])
    segment = {name: value[first:] for name, value in segment.items()}
    if not torch.equal(segment["step"], torch.arange(segment["step"].shape[0])):
        return None, first + segment["step"].numel()
    return segment, first


_PENDING_DTYPES = {
    "cell": torch.long,
    "node": torch.long,
    "reward": torch.float64,
    "attacked": torch.bool,
    "step": torch.long,
    "done": torch.bool,
    "valid": torch.bool,
}
