"""LCBTAttack's batch step on CPU tensors in a few compiled calls (the fused path).

:class:`FusedBatchStep` is a mixin of :class:`~torchrl_lcbt.LCBTAttack`. When every environment of
a batch steps, the tensors are on the CPU (float32 or float64), the partition is a
:class:`~torchrl_lcbt.GridPartition` and LCBT is the compiled engine (numba is installed), a batch
step is: one kernel for the cells, step indices and NaN and horizon checks; the target policy and
the distance to it (torch: the target policy is the user's; a target module with ``far_verdicts``
decides the rows it can itself, see :class:`~torchrl_lcbt.TargetActionSet`); one kernel for the verdicts and the
attacked rows' queries; one ``select`` call (each distinct ``(step, cell)`` walked once, in the
compiled engine); one kernel for the executed action, the nodes and the attack cost; and after the
base env's step one kernel for the episode buffers and the step counters, then one update call for
the episodes that ended. The values are those of the general path of
:class:`~torchrl_lcbt.attacks.base.ActionAttack` (the same IEEE operations; tested equal on the
same runs), and so are the errors, raised before anything changes. Anything else (a partial step,
another device, other dtypes, a custom partition, the Python engine) takes the general path.
"""

from __future__ import annotations

import time

import numpy as np
import torch
from tensordict import TensorDictBase

from torchrl_lcbt._checks import no_nan
from torchrl_lcbt.attacks.partition import GridPartition
from torchrl_lcbt.attacks.record import _get, _put

__all__ = ["FusedBatchStep"]

_FLOATS = (torch.float32, torch.float64)
_NUMPY_SCALARS = {torch.float32: np.float32, torch.float64: np.float64}


_KERNELS = []


def _kernels():
    """The kernels module (imported on first use: it needs numba, which the core does not)."""
    if not _KERNELS:
        from torchrl_lcbt.attacks import kernels

        _KERNELS.append(kernels)
    return _KERNELS[0]


class FusedBatchStep:
    """The fused batch step of :class:`~torchrl_lcbt.LCBTAttack` (see the module docstring)."""

    #: Whether batch steps may take the fused path (set to ``False`` to force the general path).
    fused = True
    #: From this many environments, the rows the target module decides itself (its
    #: ``far_verdicts``) skip the target and distance computation. The other rows still take it
    #: (some ten torch calls, whatever their number); the Vehicle policy leaves only rows near
    #: its sphere, at the radius or not finite, so most batch steps make no torch call at all.
    verdict_rows = 2

    def _fused_ok(self, obs: torch.Tensor, action: torch.Tensor) -> bool:
        return (
            self.fused
            and self.lcbt.engine == "compiled"
            and type(self.partition) is GridPartition
            and obs.shape[-1] == self.partition.dim
            and obs.dtype in _FLOATS
            and action.dtype in _FLOATS
            and obs.device.type == "cpu"
            and action.device.type == "cpu"
            and not (obs.requires_grad or action.requires_grad)
        )

    def _fused_scratch(self, numel: int) -> None:
        # Reused every step (read only within a call): the attacked rows and their queries, the
        # rows and lengths of the episodes that end.
        self._scratch = np.empty((5, numel), dtype=np.int64)

    def _inv_fused(
        self,
        tensordict: TensorDictBase,
        action: torch.Tensor,
        flat_obs: torch.Tensor,
        flat_action: torch.Tensor,
        start: float,
    ) -> TensorDictBase:
        """:meth:`ActionAttack._inv_call` when every env steps, on CPU tensors (module docstring)."""
        kernels = _kernels()
        numel = flat_obs.shape[0]
        obs_np, action_np = flat_obs.numpy(), flat_action.numpy()
        step_count = self._step_count.numpy()
        # The record's ids, rows of one block: node, cell, step.
        ids = np.empty((3, numel), dtype=np.int64)
        low, width, last, strides = self.partition._constants_for(flat_obs.device, flat_obs.dtype)[
            4
        ]
        bad_action, bad_obs, too_long = kernels.screen(
            obs_np,
            action_np,
            step_count,
            self.lcbt.horizon,
            low,
            width,
            last,
            strides,
            ids[1],
            ids[2],
        )
        if bad_action >= 0:
            no_nan(f"action ({self.action_key!r})", flat_action)
        if bad_obs >= 0:
            no_nan(f"observation ({self.observation_key!r})", flat_obs)
        if too_long >= 0:
            self._check_step(self._step_count, self._all_stepping)  # raises the usual error
        scratch = self._scratch
        rows, query_steps, query_cells = scratch[0], scratch[1], scratch[2]
        attacked = np.empty(numel, dtype=np.bool_)
        attacking = not self._in_warmup()
        loss, queries = self._target_rows(
            flat_obs, flat_action, attacking, ids, rows, query_steps, query_cells, attacked
        )
        executed = np.empty_like(action_np)
        if queries:
            steps, cells = query_steps[:queries], query_cells[:queries]
            chosen, replacement = self.lcbt._select_raw(steps, cells, steps, cells)
            if replacement is None or replacement.dtype != action_np.dtype:
                # Torch's cast, as the general path's (the kernel writes the dtype of low).
                if replacement is None:
                    replacement = self.lcbt._actions_np(steps, chosen)
                else:
                    replacement = torch.from_numpy(replacement)
                replacement = replacement.to(flat_action.dtype).numpy()
            cost = kernels.execute(action_np, executed, rows, queries, replacement, chosen, ids[0])
        else:
            executed[:] = action_np
            ids[0] = -1
            cost = 0
        executed = torch.from_numpy(executed)
        _put(
            tensordict,
            self.action_key,
            executed if action.dim() == 2 else executed.reshape(action.shape),
        )
        run = self._run
        run.num_attacked = queries
        run.pending = {
            "attacked": torch.from_numpy(attacked),
            "action": executed,
            "node": torch.from_numpy(ids[0]),
            "cell": torch.from_numpy(ids[1]),
            "step": torch.from_numpy(ids[2]),
            "stepping": self._all_stepping,
            "counts": (loss, cost),
            "fused": True,
            # What the kernels after the step read: the step counters, cells, nodes, verdicts.
            "arrays": (step_count, ids[1], ids[0], attacked),
        }
        run.every = True
        run.attack_time += time.perf_counter() - start
        return tensordict

    def _target_rows(self, flat_obs, flat_action, attacking, ids, rows, steps, cells, attacked):
        """The target set's verdict of every row, the attacked rows and their queries.

        Returns ``(loss, queries)``. Where the target module decides rows itself (``far_verdicts``,
        see :class:`~torchrl_lcbt.TargetActionSet`; from :attr:`verdict_rows` environments), only
        the rows it leaves take the target and distance computation of the general path, on
        those rows alone (each row's target and norm are its own: the same values as in the whole
        batch); otherwise every row does. A NaN distance raises the general path's error.
        """
        kernels = _kernels()
        radius = _NUMPY_SCALARS[flat_action.dtype](self.target.radius)
        verdicts = None
        if flat_obs.shape[0] >= self.verdict_rows:
            verdicts = self.target._clear_verdicts(flat_obs, flat_action)
        if verdicts is None:
            distance, _ = self.target._distance_unchecked(flat_obs, flat_action)
            loss, queries, nan_row = kernels.attack_rows(
                distance.numpy(), radius, attacking, ids[2], ids[1], rows, steps, cells, attacked
            )
            if nan_row >= 0:
                # Not the action (checked above): the target has a NaN there (or an inf - inf).
                no_nan("target action", self.target.target(flat_obs))
            return loss, queries
        arguments = (verdicts, attacking, ids[2], ids[1], rows, steps, cells, attacked)
        loss, queries, undecided = kernels.attack_verdicts(*arguments)
        if undecided:
            left = np.flatnonzero(verdicts < 0)
            index = torch.from_numpy(left)
            some, _ = self.target._distance_unchecked(flat_obs[index], flat_action[index])
            some = some.numpy()
            if np.isnan(some).any():
                no_nan("target action", self.target.target(flat_obs))
            verdicts[left] = some <= radius  # as attack_rows compares: radius in their dtype
            loss, queries, _ = kernels.attack_verdicts(*arguments)
        return loss, queries

    def _step_fused(self, record: dict, next_tensordict: TensorDictBase, numel: int) -> int:
        """The buffers, the step counters and the update of the episodes that ended (fused path).

        Returns how many episodes ended.
        """
        kernels = _kernels()
        reward = _get(next_tensordict, self.parent.reward_key)
        if reward.dtype not in _FLOATS or reward.device.type != "cpu" or reward.requires_grad:
            reward = reward.detach().to("cpu", torch.float64)
        done = _get(next_tensordict, "done")
        if done.dtype != torch.bool or done.device.type != "cpu":
            done = done.to("cpu", torch.bool)
        scratch = self._scratch
        ended_rows, lengths = scratch[3], scratch[4]
        keep = self.update == "auto"
        # numpy's reshape: a view where torch's would be one (a copy otherwise), at a fraction
        # of a torch call's cost.
        step_count, cells, nodes, attacked = record["arrays"]
        ended = kernels.advance(
            step_count,
            done.numpy().reshape(numel, -1),
            reward.numpy().reshape(numel, -1)[:, 0],
            cells,
            nodes,
            attacked,
            keep,
            *self._buffer_views,
            ended_rows,
            lengths,
        )
        if ended and keep:
            # Read in place from the buffers, in row order (LCBT._update_rows checks them first).
            try:
                self.lcbt._update_rows(ended_rows[:ended], lengths[:ended], *self._buffer_views)
            except Exception:
                # Refused (nothing applied): the step counters stay where they were, as on the
                # general path, which moves them after the update.
                self._step_count.copy_(record["step"])
                raise
        return ended
