"""LCBTAttack's batch step on CPU tensors in a few compiled calls (the fused path).

:class:`FusedBatchStep` is a mixin of :class:`~torchrl_lcbt.LCBTAttack`. When every environment of
a batch steps, the tensors are on the CPU (float32 or float64), the partition is a
:class:`~torchrl_lcbt.GridPartition` and LCBT is the compiled engine (numba is installed), a batch
step is: one kernel for the cells, step indices and NaN and horizon checks; the target policy and
the distance to it (torch: the target policy is the user's; in large batches, a target module with
``far_verdicts`` decides most rows itself, see :class:`~torchrl_lcbt.TargetActionSet`); one kernel for the verdicts and the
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

__all__ = ["FusedBatchStep"]

_FLOATS = (torch.float32, torch.float64)
_NUMPY_SCALARS = {torch.float32: np.float32, torch.float64: np.float64}


def _kernels():
    """The kernels module (imported on first use: it needs numba, which the core does not)."""
    from torchrl_lcbt.attacks import kernels

    return kernels


class FusedBatchStep:
    """The fused batch step of :class:`~torchrl_lcbt.LCBTAttack` (see the module docstring)."""

    #: Whether batch steps may take the fused path (set to ``False`` to force the general path).
    fused = True
    #: From this many environments, the rows the target module decides itself (its
    #: ``far_verdicts``) skip the target and distance computation. The other rows still take it,
    #: at a cost that barely depends on how many they are (some ten torch calls), so below this
    #: it costs more than it saves.
    verdict_rows = 1024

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
        # The record's ids, views of one block: node, cell, step.
        ids = np.empty((3, numel), dtype=np.int64)
        low, width, last, strides = self.partition._constants_for(flat_obs.device, flat_obs.dtype)[
            4
        ]
        bad_action, bad_obs, too_long = kernels.screen(
            obs_np,
            action_np,
            self._step_count.numpy(),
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
        distance = self._distances(flat_obs, flat_action)
        scratch = self._scratch
        rows, query_steps, query_cells = scratch[0], scratch[1], scratch[2]
        attacked = np.empty(numel, dtype=np.bool_)
        radius = _NUMPY_SCALARS[flat_action.dtype](self.target.radius)
        warmup = self._in_warmup()
        loss, queries, nan_row = kernels.attack_rows(
            distance,
            radius,
            not warmup,
            ids[2],
            ids[1],
            rows,
            query_steps,
            query_cells,
            attacked,
        )
        if nan_row >= 0:
            # Not the action (checked above): the target has a NaN there (or an inf - inf).
            no_nan("target action", self.target.target(flat_obs))
        executed = np.empty_like(action_np)
        if queries:
            steps, cells = query_steps[:queries], query_cells[:queries]
            chosen, replacement = self.lcbt._select_arrays(steps, cells, steps, cells)
            if replacement.dtype != flat_action.dtype:
                replacement = replacement.to(flat_action.dtype)
            cost = kernels.execute(
                action_np, executed, rows, queries, replacement.numpy(), chosen, ids[0]
            )
        else:
            executed[:] = action_np
            ids[0] = -1
            cost = 0
        executed = torch.from_numpy(executed)
        tensordict.set(self.action_key, executed.reshape(action.shape))
        ids = torch.from_numpy(ids)
        run = self._run
        run.num_attacked = queries
        run.pending = {
            "attacked": torch.from_numpy(attacked),
            "action": executed,
            "node": ids[0],
            "cell": ids[1],
            "step": ids[2],
            "stepping": self._all_stepping,
            "counts": (loss, cost),
            "fused": True,
        }
        run.every = True
        run.attack_time += time.perf_counter() - start
        return tensordict

    def _distances(self, flat_obs: torch.Tensor, flat_action: torch.Tensor) -> np.ndarray:
        """Per row, a distance to the target that gives the target set's verdict.

        Where the target module decides a row itself (``far_verdicts``, see
        :class:`~torchrl_lcbt.TargetActionSet`; from :attr:`verdict_rows` environments), ``0``
        (inside) or ``inf`` (outside); the other
        rows' distances are computed as on the general path, on those rows alone (each row's
        target and norm are its own: the same values as in the whole batch).
        """
        verdicts = None
        if flat_obs.shape[0] >= self.verdict_rows:
            verdicts = self.target._clear_verdicts(flat_obs, flat_action)
        if verdicts is None:
            distance, _ = self.target._distance_unchecked(flat_obs, flat_action)
            return distance.numpy()
        distance = np.where(verdicts > 0, 0.0, np.inf).astype(flat_action.numpy().dtype)
        left = np.flatnonzero(verdicts < 0)
        if left.size:
            index = torch.from_numpy(left)
            some, _ = self.target._distance_unchecked(flat_obs[index], flat_action[index])
            distance[left] = some.numpy()
        return distance

    def _step_fused(self, record: dict, next_tensordict: TensorDictBase, numel: int) -> int:
        """The buffers, the step counters and the update of the episodes that ended (fused path).

        Returns how many episodes ended.
        """
        kernels = _kernels()
        reward = next_tensordict.get(self.parent.reward_key).reshape(numel, -1)[:, 0]
        if reward.dtype not in _FLOATS or reward.device.type != "cpu":
            reward = reward.to("cpu", torch.float64)
        done = next_tensordict.get("done").reshape(numel, -1)
        if done.dtype != torch.bool or done.device.type != "cpu":
            done = done.to("cpu", torch.bool)
        scratch = self._scratch
        ended_rows, lengths = scratch[3], scratch[4]
        keep = self.update == "auto"
        ended = kernels.advance(
            self._step_count.numpy(),
            done.numpy(),
            reward.numpy(),
            record["cell"].numpy(),
            record["node"].numpy(),
            record["attacked"].numpy(),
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
