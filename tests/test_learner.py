"""AttackLearner: single writer of the trees, state pusher, fault handling and checkpoints."""

import pytest
from multiworker import (
    done_count,
    make_attack,
    make_worker_env,
    push_away_policy,
    replay,
    same_state,
)
from torchrl.collectors import Collector

from torchrl_lcbt import AttackLearner, WorkerLostError, receiver_path


def make_learner():
    return AttackLearner(make_attack(), receiver_path(make_worker_env()))


def one_process_collector(frames=72):
    return Collector(
        make_worker_env(),
        push_away_policy(),
        frames_per_batch=8,
        total_frames=frames,
        auto_register_policy_transforms=False,
    )


class FailingCollector:
    """A one-process collector whose iteration fails like a TorchRL collector that lost a worker."""

    def __init__(self, batches_before_failure, error):
        self.inner = one_process_collector()
        self.env = self.inner.env
        self.batches_before_failure = batches_before_failure
        self.error = error

    def __iter__(self):
        for index, batch in enumerate(self.inner):
            if index == self.batches_before_failure:
                raise self.error
            yield batch

    def shutdown(self):
        self.inner.shutdown()


def test_learner_one_process_equals_replay_and_decides_with_the_newest_state():
    """With one collector, every batch is decided by the trees holding all earlier batches."""
    learner = make_learner()
    batches = [batch.clone() for batch in learner.collect(one_process_collector)]
    expected, applied = replay(batches, check_decisions=True)[:2]
    assert same_state(learner.attack.lcbt, expected)
    assert learner.updater.episodes_applied == applied == done_count(batches)
    stats = learner.stats()
    assert stats["frames"] == 72 and stats["max_lag"] == 0 and stats["pushes"] == len(batches) + 1
    assert stats["attack_cost"] == stats["attack_loss"] == stats["attacked"] == 72


def test_learner_lost_worker_stops_with_clear_message_and_checkpoint(tmp_path):
    """A lost worker raises WorkerLostError; the state holds only delivered batches and is saved."""
    learner = make_learner()
    error = RuntimeError("At least one process failed: worker 1 (exit code -9).")
    batches = []
    checkpoint = tmp_path / "attack.pt"
    with pytest.raises(WorkerLostError, match=r"consistent: it holds k=\d+ whole episodes") as info:
        for batch in learner.collect(lambda: FailingCollector(3, error), checkpoint=checkpoint):
            batches.append(batch.clone())
    assert "worker 1 (exit code -9)" in str(info.value) and str(checkpoint) in str(info.value)
    assert len(batches) == 3
    assert same_state(learner.attack.lcbt, replay(batches)[0])
    restored = make_learner()
    restored.load(checkpoint)
    assert same_state(restored.attack.lcbt, learner.attack.lcbt)
    assert restored.stats()["frames"] == learner.stats()["frames"] == 24


def test_learner_other_errors_propagate_unchanged():
    """An error that is not a lost worker (a bug in the env, say) is not turned into a restart."""
    learner = make_learner()
    with pytest.raises(ValueError, match="boom"):
        for _ in learner.collect(lambda: FailingCollector(1, ValueError("boom")), max_restarts=3):
            pass
    assert learner.restarts == 0


def test_learner_restarts_after_a_lost_worker_and_goes_on():
    """With max_restarts the run goes on with a new collector until the frame budget is spent."""
    learner = make_learner()
    error = RuntimeError("At least one process failed: worker 0 (exit code -9).")
    built = []

    def make():
        built.append(True)
        return FailingCollector(2, error) if len(built) == 1 else one_process_collector()

    batches, generations = [], []
    with pytest.warns(UserWarning, match="Restarting the collector"):
        for batch in learner.collect(make, max_restarts=1, total_frames=56):
            batches.append(batch.clone())
            generations.append(learner.restarts)
    assert learner.restarts == 1 and learner.stats()["frames"] == 56
    assert same_state(learner.attack.lcbt, replay(batches, generations)[0])


def test_learner_rejects_bad_arguments():
    """An auto-mode attack or a path that is not a collector path is refused."""
    auto = make_attack()
    auto.update = "auto"
    with pytest.raises(ValueError, match="update='external'"):
        AttackLearner(auto, "env.transform[1]")
    with pytest.raises(ValueError, match="attribute path"):
        AttackLearner(make_attack(), "transform[1]")
    with pytest.raises(TypeError, match="must be an LCBTAttack"):
        AttackLearner(object(), "env.transform[1]")


def test_learner_push_every_trades_pushes_for_lag():
    """push_every=3 pushes a third as often; decisions then lag, and the trees are unchanged."""
    learner = make_learner()
    batches = [batch.clone() for batch in learner.collect(one_process_collector, push_every=3)]
    assert learner.stats()["pushes"] == 1 + len(batches) // 3
    assert learner.stats()["max_lag"] > 0
    assert same_state(learner.attack.lcbt, replay(batches)[0])
    with pytest.raises(ValueError, match="push_every"):
        next(learner.collect(one_process_collector, push_every=0))
