"""Shared pieces of the multi-worker tests: worker envs, a fixed policy, and an independent replay.

The replay rebuilds finished episodes from collected batches by ``(worker, trajectory id)`` with
plain Python loops, independently of the updaters' position-based buffers, and applies them to a
fresh LCBT in the order docs/algorithm.md fixes (per batch: by end time, then row).
"""

from __future__ import annotations

import os
import signal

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


def make_worker_env(lengths=LENGTHS[0], worker: int | None = None, die_at: int | None = None):
    attack = make_attack()
    base = DriftEnv(list(lengths)) if die_at is None else DyingDriftEnv(lengths, die_at)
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


def replay(batches, generations=None, check_decisions: bool = False) -> tuple[LCBT, int]:
    """Applies the finished episodes of ``batches`` to a fresh LCBT; returns it and the count.

    ``generations[i]`` numbers the collector that delivered batch ``i``: unfinished episodes do not
    carry over from one collector to the next. With ``check_decisions``, every attacked step of a
    batch must have selected the node that the replayed trees (after the earlier batches) select.
    """
    lcbt = make_attack().lcbt
    open_steps: dict[tuple, list[tuple]] = {}
    applied = 0
    previous = None
    for index, batch in enumerate(batches):
        generation = 0 if generations is None else generations[index]
        if generation != previous:
            open_steps.clear()
            previous = generation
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
        for row in range(rows.shape[0]):
            for t in range(time):
                key = (columns["worker"][row][t], traj[row][t])
                open_steps.setdefault(key, []).append(
                    tuple(columns[name][row][t] for name in ("cell", "node", "attacked", "step"))
                    + (reward[row][t],)
                )
                if done[row][t]:
                    ends.append((t, row, key))
        for _, _, key in sorted(ends):
            cells, nodes, attacked, steps, rewards = zip(*open_steps.pop(key))
            assert list(steps) == list(range(len(steps))), f"broken episode {key}: {steps}"
            lcbt.update_episode(
                torch.tensor(cells),
                torch.tensor(nodes),
                torch.tensor(rewards),
                torch.tensor(attacked),
            )
            applied += 1
    return lcbt, applied


def same_state(one: LCBT, two: LCBT) -> bool:
    left, right = one.state_dict(), two.state_dict()
    return left.keys() == right.keys() and all(torch.equal(left[k], right[k]) for k in left)


def done_count(batches) -> int:
    return sum(int(batch["next", "done"].sum()) for batch in batches)
