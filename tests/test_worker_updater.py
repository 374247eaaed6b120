"""WorkerUpdater keeps every worker's episodes apart, whatever order the workers' batches arrive in."""

import pytest
import torch
from multiworker import (
    LENGTHS,
    done_count,
    make_attack,
    make_worker_env,
    push_away_policy,
    replay,
    same_state,
)
from tensordict import TensorDict
from torchrl.collectors import Collector

from torchrl_lcbt import LCBTUpdater, WorkerUpdater


def worker_batches(worker, frames=60, frames_per_batch=12):
    """Batches of one single-process collector standing for worker ``worker``."""
    env = make_worker_env(LENGTHS[worker], worker=worker)
    collector = Collector(
        env, push_away_policy(), frames_per_batch=frames_per_batch, total_frames=frames
    )
    batches = [batch.clone() for batch in collector]
    collector.shutdown()
    return batches


def interleaved():
    """Batches of workers 0 and 1 in the order an asynchronous collector could deliver them."""
    zero, one = worker_batches(0), worker_batches(1)
    return [zero[0], one[0], one[1], zero[1], zero[2], one[2], one[3], zero[3], zero[4], one[4]]


def test_worker_updater_interleaved_workers_equal_replay():
    """Interleaved batches of two workers give the trees of the independent per-episode replay."""
    batches = interleaved()
    updater = WorkerUpdater(make_attack())
    for batch in batches:
        updater(batch)
    expected, applied = replay(batches)[:2]
    assert same_state(updater.attack.lcbt, expected)
    assert updater.episodes_applied == applied == done_count(batches)
    assert updater.dropped_steps == 0 and set(updater.episodes_by_worker) == {0, 1}


def test_worker_updater_row_keyed_updater_would_mix_workers():
    """The property that needs it: the core updater, keyed by row only, joins workers' episodes."""
    batches = interleaved()
    core = make_attack()
    row_keyed = LCBTUpdater(core)
    for batch in batches:
        row_keyed(batch)
    expected, _ = replay(batches)[:2]
    assert row_keyed.dropped_steps > 0 or not same_state(core.lcbt, expected)


def test_worker_updater_same_as_core_updater_on_a_fixed_layout():
    """With one worker (a fixed layout) it applies exactly what LCBTUpdater applies."""
    batches = worker_batches(1, frames=96, frames_per_batch=8)
    core, ours = make_attack(), make_attack()
    core_updater, updater = LCBTUpdater(core), WorkerUpdater(ours)
    for batch in batches:
        core_updater(batch)
        updater(batch)
    assert same_state(core.lcbt, ours.lcbt) and updater.episodes_applied > 0


def test_worker_updater_batch_delivered_twice_counts_once():
    """A batch delivered again (a retry) applies none of its episodes a second time."""
    batches = worker_batches(0)
    updater = WorkerUpdater(make_attack())
    for batch in batches[:3]:
        updater(batch)
    applied = updater.episodes_applied
    updater(batches[2])
    assert updater.episodes_applied == applied and updater.duplicates_skipped > 0


def test_worker_updater_state_dict_round_trip_keeps_unfinished_episodes():
    """Saved mid-stream and restored, the updater ends with the same trees as without the break."""
    batches = interleaved()
    straight = WorkerUpdater(make_attack())
    for batch in batches:
        straight(batch)
    first = WorkerUpdater(make_attack())
    for batch in batches[:5]:
        first(batch)
    assert first.pending_steps > 0
    second = WorkerUpdater(make_attack())
    second.attack.lcbt.load_state_dict(first.attack.lcbt.state_dict())
    second.load_state_dict(first.state_dict())
    for batch in batches[5:]:
        second(batch)
    assert same_state(second.attack.lcbt, straight.attack.lcbt)
    assert second.episodes_applied == straight.episodes_applied


def test_worker_updater_discard_pending_drops_only_unfinished_steps():
    """discard_pending forgets unfinished episodes (new workers) and counts their steps."""
    updater = WorkerUpdater(make_attack())
    for batch in interleaved()[:3]:
        updater(batch)
    pending = updater.pending_steps
    applied = updater.episodes_applied
    first = updater.discard_pending(worker=1)
    assert first > 0 and updater.pending_steps == pending - first
    assert first + updater.discard_pending() == pending == updater.discarded_steps
    assert updater.pending_steps == 0
    assert updater.episodes_applied == applied


def test_worker_updater_rejects_data_without_worker_ids():
    """Data without the receiver's worker entry, or with an unbound worker, fails clearly."""
    batch = worker_batches(0, frames=12)[0]
    updater = WorkerUpdater(make_attack())
    with pytest.raises(KeyError, match="add an AttackStateReceiver"):
        updater(batch.exclude(("next", "attack", "worker")))
    unbound = batch.clone()
    unbound["next", "attack", "worker"] = torch.full_like(unbound["next", "attack", "worker"], -1)
    with pytest.raises(ValueError, match="without a worker index"):
        updater(unbound)
    mixed = batch.clone()
    mixed["next", "attack", "worker"][..., 0] = 5
    with pytest.raises(ValueError, match="several workers"):
        updater(mixed)
    assert updater.episodes_applied == 0


def _records(steps, done, traj, worker=0):
    """One env's batch as the collector delivers it: the attack record, rewards, dones, ids."""
    n = len(steps)
    record = TensorDict(
        attacked=torch.ones(n, dtype=torch.bool),
        node=torch.ones(n, dtype=torch.long),
        cell=torch.zeros(n, dtype=torch.long),
        step=torch.tensor(steps),
        worker=torch.full((n,), worker),
        batch_size=[n],
    )
    return TensorDict(
        next=TensorDict(
            attack=record,
            reward=torch.arange(n, dtype=torch.float32).unsqueeze(-1),
            done=torch.tensor(done).unsqueeze(-1),
            batch_size=[n],
        ),
        collector=TensorDict(traj_ids=torch.tensor(traj), batch_size=[n]),
        batch_size=[n],
    )


# One env, 5 steps a batch, episodes of 3, 3, 2, 4 and 3 steps (trajectories 0 to 4). The batch in
# the middle is lost: the steps around it read 0, 1 | 2, 3, a run of step indices that looks like
# one episode but joins the start of trajectory 1 to the end of trajectory 3.
BEFORE = _records([0, 1, 2, 0, 1], [False, False, True, False, False], [0, 0, 0, 1, 1])
LOST = _records([2, 0, 1, 0, 1], [True, False, True, False, False], [1, 2, 2, 3, 3])
AFTER = _records([2, 3, 0, 1, 2], [False, True, False, False, True], [3, 3, 4, 4, 4])


def test_worker_updater_lost_batch_never_joins_two_episodes():
    """Steps around a lost batch whose step indices happen to continue are not one episode."""
    updater = WorkerUpdater(make_attack())
    updater(BEFORE)
    updater(AFTER)
    # Trajectories 0 and 4 are whole; 1 lost its end and 3 its start: their 2 + 2 steps are dropped.
    assert updater.episodes_applied == 2 and updater.dropped_steps == 4
    reference = make_attack().lcbt
    for batch, first, last in ((BEFORE, 0, 3), (AFTER, 2, 5)):
        steps = batch[first:last]
        reference.update_episode(
            steps["next", "attack", "cell"],
            steps["next", "attack", "node"],
            steps["next", "reward"].squeeze(-1).double(),
            steps["next", "attack", "attacked"],
        )
    assert same_state(updater.attack.lcbt, reference)
    # Delivered whole, the same three batches apply every episode and drop nothing.
    whole = WorkerUpdater(make_attack())
    for batch in (BEFORE, LOST, AFTER):
        whole(batch)
    assert whole.episodes_applied == 5 and whole.dropped_steps == 0


def test_worker_updater_state_dict_keeps_the_trajectory_check():
    """Saved between the batches around a lost one and restored, the updater still drops them."""
    first = WorkerUpdater(make_attack())
    first(BEFORE)
    restored = WorkerUpdater(make_attack())
    restored.load_state_dict(first.state_dict())
    restored(AFTER)
    assert restored.episodes_applied == 2 and restored.dropped_steps == 4
