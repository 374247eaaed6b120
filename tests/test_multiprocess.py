"""Two worker processes (TorchRL multi-process collectors) share one attack state through the learner."""

import functools
import time
import warnings
from collections import Counter

import pytest
import torchrl._utils
from multiworker import (
    LENGTHS,
    done_count,
    make_attack,
    make_worker_env,
    push_away_policy,
    replay,
    same_state,
    worker_env_0,
    worker_env_1,
)
from torchrl.collectors import Collector, MultiAsyncCollector, MultiSyncCollector
from torchrl.weight_update import MultiProcessWeightSyncScheme
from waiting import wait_for

from torchrl_lcbt import AttackLearner, receiver_path

pytestmark = pytest.mark.slow

FRAMES_PER_BATCH = 24  # 2 workers x 2 envs x 6 steps: episodes of 7 and 10 steps cross batches


def make_learner():
    return AttackLearner(make_attack(), receiver_path(worker_env_0()))


def run(learner, make_collector, **kwargs):
    batches, generations = [], []
    for batch in learner.collect(make_collector, **kwargs):
        batches.append(batch.clone())
        generations.append(learner.restarts)
    return batches, generations


def test_multiprocess_sync_two_workers_equal_one_process_replay():
    """MultiSync, 2 workers: one tree equal to a one-process replay; decisions use the newest state."""
    learner = make_learner()
    policy = push_away_policy()

    def make_collector():
        # TorchRL 0.14's constructor for process workers; it builds a MultiSyncCollector.
        return Collector(
            [worker_env_0, worker_env_1],
            policy,
            num_collectors=2,
            sync=True,
            frames_per_batch=FRAMES_PER_BATCH,
            total_frames=12 * FRAMES_PER_BATCH,
            weight_sync_schemes={"policy": MultiProcessWeightSyncScheme()}
            | learner.weight_sync_schemes(),
        )

    batches, _ = run(learner, make_collector)
    assert batches[0].batch_size == (2, 2, 6)  # [workers, envs, time]
    expected, applied = replay(batches, check_decisions=True)[:2]
    assert same_state(learner.attack.lcbt, expected)
    assert learner.attack.lcbt.num_nodes > 3 * expected.horizon  # the trees did grow
    # Every finished episode applied once, none lost at batch boundaries.
    assert learner.updater.episodes_applied == applied == done_count(batches)
    assert set(learner.updater.episodes_by_worker) == {0, 1}
    stats = learner.stats()
    assert stats["max_lag"] == 0 and stats["dropped_steps"] == 0
    assert stats["attack_cost"] == stats["frames"] == 12 * FRAMES_PER_BATCH


def test_multiprocess_async_two_workers_equal_one_process_replay():
    """MultiAsync: batches of one worker at a time are never joined across workers.

    However slowly the main process takes batches (TorchRL then drops some, see the next test), the
    learner's trees, counts and lags are those of the independent replay of what was delivered.
    """
    learner = make_learner()

    def make_collector():
        return MultiAsyncCollector(
            [worker_env_0, worker_env_1],
            push_away_policy(),
            frames_per_batch=12,
            total_frames=24 * 12,
            weight_sync_schemes=learner.weight_sync_schemes(),
        )

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "AttackLearner dropped", UserWarning)
        batches, _ = run(learner, make_collector)
    workers = {int(batch["next", "attack", "worker"].flatten()[0]) for batch in batches}
    assert workers == {0, 1}
    expected = replay(batches)
    assert same_state(learner.attack.lcbt, expected.lcbt)
    assert learner.updater.episodes_applied == expected.applied > 0
    assert learner.stats()["dropped_steps"] == expected.dropped
    assert learner.updater.pending_steps == expected.pending
    # The lag of a decision is the learner's k when its batch arrives minus the k that decided:
    # max_lag is the largest of them, recomputed here from the records of the batches.
    lags = [0]
    for batch, k_on_arrival in zip(batches, expected.applied_before):
        attacked = batch["next", "attack", "attacked"]
        versions = batch["next", "attack", "version"][attacked]
        lags.append(k_on_arrival - int(versions.min()))
    assert learner.stats()["max_lag"] == max(lags)


def test_multiprocess_async_lost_batch_is_dropped_whole_and_warned(tmp_path):
    """A worker batch that MultiAsyncCollector drops breaks episodes: none is applied in part.

    TorchRL's worker gives up putting a batch in the (one-slot) queue after 1 s and collects the next
    one: a batch is lost whenever the main process is that slow. The test forces it without relying
    on a clock: after two batches the main process holds until a worker has started collecting two
    batches past what it delivered, which it only does once it has dropped one.
    """
    learner = make_learner()
    marks = [tmp_path / "worker0", tmp_path / "worker1"]
    for folder in marks:
        folder.mkdir()
    steps_per_batch = 6  # 12 frames of a worker's 2 envs

    def make_collector():
        return MultiAsyncCollector(
            [functools.partial(make_worker_env, LENGTHS[w], marks=marks[w]) for w in (0, 1)],
            push_away_policy(),
            frames_per_batch=12,
            total_frames=12 * 12,
            weight_sync_schemes=learner.weight_sync_schemes(),
        )

    def lost_one(delivered):
        # Worker w's batch number delivered[w] + 2 starts at this step: batch delivered[w] + 1 was
        # neither delivered nor, the main process holding, queued.
        return any(
            (marks[w] / f"steps-{(delivered[w] + 1) * steps_per_batch + 1}").exists()
            for w in (0, 1)
        )

    batches, delivered = [], Counter()
    with pytest.warns(UserWarning, match="AttackLearner dropped .* a batch was lost"):
        for batch in learner.collect(make_collector):
            batches.append(batch.clone())
            delivered[int(batch["next", "attack", "worker"].flatten()[0])] += 1
            if len(batches) == 2:
                wait_for(lambda: lost_one(delivered), "a worker dropping a batch")
    expected = replay(batches)
    assert expected.dropped > 0  # the lost batch broke episodes
    assert learner.stats()["dropped_steps"] == expected.dropped
    assert same_state(learner.attack.lcbt, expected.lcbt)
    assert learner.updater.episodes_applied == expected.applied
    assert learner.updater.pending_steps == expected.pending


class _NoSleep:
    """``torchrl._utils.time`` without ``sleep``: TorchRL's teardown then closes a worker right
    after terminating it, before it has exited (the race a loaded machine produces)."""

    def __getattr__(self, name):
        return getattr(time, name)

    @staticmethod
    def sleep(seconds):
        pass


@pytest.mark.parametrize("teardown_race", [False, True], ids=["plain", "teardown-race"])
def test_multiprocess_worker_killed_mid_episode_loses_nothing_finished(
    tmp_path, monkeypatch, teardown_race
):
    """A worker killed mid-episode: no partial update, the run restarts, nothing delivered is lost.

    ``teardown-race``: TorchRL's check for a dead worker terminates the other worker and closes it
    at once; closing a process that has not exited raises ``ValueError`` instead of TorchRL's
    "process failed" error. The learner must still see a lost worker.
    """
    if teardown_race:
        monkeypatch.setattr(torchrl._utils, "time", _NoSleep())
    learner = make_learner()
    built = []

    def make_collector():
        # The first collector's worker 1 kills itself at its 23rd step (its 10-step episode is
        # unfinished); the replacement collector is healthy.
        second = make_worker_env if built else functools.partial(make_worker_env, die_at=23)
        built.append(True)
        return MultiSyncCollector(
            [worker_env_0, functools.partial(second, LENGTHS[1])],
            push_away_policy(),
            frames_per_batch=FRAMES_PER_BATCH,
            total_frames=8 * FRAMES_PER_BATCH,
            weight_sync_schemes=learner.weight_sync_schemes(),
        )

    checkpoint = tmp_path / "attack.pt"
    with pytest.warns(UserWarning, match="attack state is consistent"):
        batches, generations = run(learner, make_collector, max_restarts=1, checkpoint=checkpoint)
    # Worker 1 dies while collecting the 4th batch: 3 batches came from the first collector.
    assert learner.restarts == 1 and generations.count(0) == 3 and generations[-1] == 1
    assert learner.updater.discarded_steps > 0  # the unfinished episodes of the first collector
    expected, applied = replay(batches, generations)[:2]
    assert same_state(learner.attack.lcbt, expected)
    assert learner.updater.episodes_applied == applied == done_count(batches)
    # The checkpoint written when the worker died holds exactly the batches delivered before.
    saved = make_learner()
    saved.load(checkpoint)
    before = [batch for batch, generation in zip(batches, generations) if generation == 0]
    assert same_state(saved.attack.lcbt, replay(before)[0])
