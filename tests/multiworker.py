"""Shared pieces of the multi-worker tests: worker envs, a fixed policy, and an independent replay.

The replay rebuilds finished episodes from collected batches by ``(worker, trajectory id)`` with
plain Python loops, independently of the updaters' position-based buffers, and applies them to a
fresh LCBT in the order docs/algorithm.md fixes (per batch: by end time, then row).
"""

from __future__ import annotations

import os
import signal
from collections import Counter
from pathlib import Path
from typing import NamedTuple

import torch
from drift_env import DriftEnv
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import Compose, TransformedEnv

from torchrl_lcbt import LCBT, AttackStateReceiver, GridPartition, LCBTAttack, TargetActionSet

HORIZON = 10
# Each worker runs two envs whose episodes end at different steps and cross batch boundaries.
LENGTHS = ((3, 7), (4, 10))


def make_attack() -> LCBTAttack:
    """LCBT on DriftEnv with a large nu1, so that trees expand within a few hundred steps."""
    partition = GridPartition([0.0], [1.0], cells_per_dim=4)
    lcbt = LCBT([-1.0], [1.0], horizon=HORIZON, num_cells=4, nu1=40.0, rho=0.5, cell_diameter=0.0)
    target = TargetActionSet(lambda obs: torch.full((*obs.shape[:-1], 1), 0.5), radius=0.2)
    return LCBTAttack(lcbt, partition, target, update="external")


class DyingDriftEnv(DriftEnv):
    """DriftEnv whose process kills itself (SIGKILL) at its ``die_at``-th step: a crashed worker."""

    def __init__(self, lengths, die_at: int) -> None:
        super().__init__(list(lengths))
        self.die_at = die_at
        self.steps_done = 0

    def _step(self, tensordict):
        self.steps_done += 1
        if self.steps_done == self.die_at:
            os.kill(os.getpid(), signal.SIGKILL)
        return super()._step(tensordict)


class MarkingDriftEnv(DriftEnv):
    """DriftEnv that creates the file ``steps-<n>`` in ``folder`` as it takes its n-th step.

    A test in the main process waits for such a file: how far a worker process has collected.
    """

    def __init__(self, lengths, folder) -> None:
        super().__init__(list(lengths))
        self.folder = Path(folder)
        self.steps_done = 0

    def _step(self, tensordict):
        self.steps_done += 1
        (self.folder / f"steps-{self.steps_done}").touch()
        return super()._step(tensordict)


def make_worker_env(
    lengths=LENGTHS[0],
    worker: int | None = None,
    die_at: int | None = None,
    marks: str | Path | None = None,
):
    """A worker's env; ``die_at``: a :class:`DyingDriftEnv`; ``marks``: a :class:`MarkingDriftEnv`."""
    attack = make_attack()
    if die_at is not None:
        base = DyingDriftEnv(lengths, die_at)
    elif marks is not None:
        base = MarkingDriftEnv(lengths, marks)
    else:
        base = DriftEnv(list(lengths))
    return TransformedEnv(base, Compose(attack, AttackStateReceiver(attack, worker=worker)))


def worker_env_0():
    return make_worker_env(LENGTHS[0])


def worker_env_1():
    return make_worker_env(LENGTHS[1])


class PushAway(nn.Module):
    """Always -1: outside the target set, so every step is attacked."""

    def forward(self, observation):
        return torch.full(observation.shape, -1.0)


def push_away_policy() -> TensorDictModule:
    return TensorDictModule(PushAway(), in_keys=["observation"], out_keys=["action"])


class Replay(NamedTuple):
    """What :func:`replay` rebuilt: the trees, and where every delivered step went."""

    lcbt: LCBT
    applied: int  # whole episodes applied
    dropped: int  # steps of episodes not delivered whole (their start or their end was lost)
    discarded: int  # steps of episodes unfinished when their collector was replaced
    pending: int  # steps of the episodes still unfinished at the end (each env's newest trajectory)
    applied_before: list[int]  # episodes applied before each batch (the learner's k on arrival)


def replay(batches, generations=None, check_decisions: bool = False) -> Replay:
    """Applies the whole episodes of ``batches`` to a fresh LCBT, in the order docs/algorithm.md fixes.

    An episode is the steps of one ``(worker, trajectory id)``; it is applied when its ``done`` step
    arrives if its steps ``0, 1, ..., L-1`` were all delivered. A batch that never arrived (TorchRL's
    asynchronous collector drops one when the main process is slow) leaves episodes without their
    start or their end: their steps are counted in ``dropped``, never applied in part.
    ``generations[i]`` numbers the collector that delivered batch ``i``: unfinished episodes do not
    carry over from one collector to the next (``discarded``). With ``check_decisions``, every
    attacked step of a batch must have selected the node that the replayed trees (after the earlier
    batches) select.
    """
    lcbt = make_attack().lcbt
    open_steps: dict[tuple, list[tuple]] = {}
    newest: dict[
        tuple, tuple
    ] = {}  # (generation, worker, j) -> its newest (generation, worker, traj)
    applied = applied_steps = delivered = 0
    applied_before = []
    for index, batch in enumerate(batches):
        generation = 0 if generations is None else generations[index]
        applied_before.append(applied)
        time = batch.shape[-1]
        rows = batch.reshape(-1, time)
        record = rows["next", "attack"]
        columns = {
            name: record[name].reshape(rows.shape[0], time).tolist()
            for name in ("cell", "node", "attacked", "step", "worker")
        }
        reward = rows["next", "reward"].reshape(rows.shape[0], time).double().tolist()
        done = rows["next", "done"].reshape(rows.shape[0], time).tolist()
        traj = rows["collector", "traj_ids"].reshape(rows.shape[0], time).tolist()
        if check_decisions:
            attacked = record["attacked"].reshape(-1)
            step = record["step"].reshape(-1)[attacked]
            cell = record["cell"].reshape(-1)[attacked]
            node, _ = lcbt.select(step, cell)
            assert torch.equal(node, record["node"].reshape(-1)[attacked]), f"batch {index}"
        ends = []
        seen: Counter[int] = Counter()
        for row in range(rows.shape[0]):
            worker = columns["worker"][row][0]
            env = (generation, worker, seen[worker])  # the j-th env of this worker in the batch
            seen[worker] += 1
            for t in range(time):
                key = (generation, worker, traj[row][t])
                newest[env] = key
                delivered += 1
                open_steps.setdefault(key, []).append(
                    tuple(columns[name][row][t] for name in ("cell", "node", "attacked", "step"))
                    + (reward[row][t],)
                )
                if done[row][t]:
                    ends.append((t, row, key))
        for _, _, key in sorted(ends):
            cells, nodes, attacked, steps, rewards = zip(*open_steps.pop(key))
            if list(steps) != list(range(len(steps))):
                continue  # its start was lost with a batch: dropped
            lcbt.update_episode(
                torch.tensor(cells),
                torch.tensor(nodes),
                torch.tensor(rewards),
                torch.tensor(attacked),
            )
            applied += 1
            applied_steps += len(steps)
    last = 0 if generations is None or not generations else generations[-1]
    unfinished = {
        key: len(open_steps.get(key, ())) for env, key in newest.items()
    }  # each env's newest trajectory, if it has not ended
    pending = sum(count for key, count in unfinished.items() if key[0] == last)
    discarded = sum(count for key, count in unfinished.items() if key[0] != last)
    dropped = delivered - applied_steps - pending - discarded
    return Replay(lcbt, applied, dropped, discarded, pending, applied_before)


def same_state(one: LCBT, two: LCBT) -> bool:
    left, right = one.state_dict(), two.state_dict()
    return left.keys() == right.keys() and all(torch.equal(left[k], right[k]) for k in left)


def done_count(batches) -> int:
    return sum(int(batch["next", "done"].sum()) for batch in batches)
