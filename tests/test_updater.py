"""LCBTUpdater rebuilds episodes from collected batches, across batch boundaries, like update='auto'."""

import pytest
import torch
from drift_env import DriftEnv
from test_lcbt_attack import make_attack, push_away
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv

from torchrl_lcbt import LCBTUpdater


def collect(attack, lengths, frames, frames_per_batch, postproc=None):
    env = TransformedEnv(DriftEnv(list(lengths)), attack)
    collector = Collector(
        env, push_away, frames_per_batch=frames_per_batch, total_frames=frames, postproc=postproc
    )
    batches = [batch.clone() for batch in collector]
    collector.shutdown()
    return batches


def same_trees(one, two):
    left, right = one.state_dict(), two.state_dict()
    return left.keys() == right.keys() and all(torch.equal(left[k], right[k]) for k in left)


@pytest.mark.parametrize("lengths, frames_per_batch", [((10,), 7), ((3, 5, 10), 21), ((2, 7), 4)])
def test_updater_across_batch_boundaries_matches_auto(lengths, frames_per_batch):
    """Feeding auto-mode data to an external updater in chunks rebuilds the same trees."""
    auto = make_attack(update="auto")
    batches = collect(auto, lengths, 84, frames_per_batch)
    external = make_attack(update="external")
    updater = LCBTUpdater(external)
    for batch in batches:
        updater(batch)
    assert updater.episodes_applied == auto.lcbt.episodes > 0
    assert same_trees(auto.lcbt, external.lcbt)
    assert updater.dropped_steps == 0


def test_updater_single_step_batches_equal_auto_decisions():
    """With one frame per batch the updater runs before every decision: identical to update='auto'."""
    auto = make_attack(update="auto")
    auto_batches = collect(auto, (4,), 40, 1)
    external = make_attack(update="external")
    ext_batches = collect(external, (4,), 40, 1, postproc=LCBTUpdater(external))
    for a, b in zip(auto_batches, ext_batches):
        assert torch.equal(a["next", "attack", "node"], b["next", "attack", "node"])
    assert same_trees(auto.lcbt, external.lcbt)


def test_updater_applies_no_episode_twice_and_loses_none():
    """Every finished episode is applied exactly once; unfinished ones wait for the next batch."""
    external = make_attack(update="external")
    updater = LCBTUpdater(external)
    collect(external, (3, 4), 50, 10, postproc=updater)
    # 25 steps per env: env 0 finishes 8 episodes of 3, env 1 finishes 6 of 4.
    assert updater.episodes_applied == external.lcbt.episodes == 8 + 6
    assert external.episodes == 14


def test_updater_drops_broken_prefixes():
    """Steps whose step index does not continue the episode (data lost) are dropped, not applied."""
    auto = make_attack(update="auto")
    batches = collect(auto, (5,), 20, 4)
    external = make_attack(update="external")
    updater = LCBTUpdater(external)
    updater(batches[0])
    updater(batches[2])  # batch 1 lost: steps 0-3 then 3, 4 is no episode
    assert updater.dropped_steps == 6 and external.lcbt.episodes == 0
    updater(batches[3])  # steps 0, 1 (batch 2) then 2, 3, 4: a whole episode
    assert updater.dropped_steps == 6 and external.lcbt.episodes == 1


def test_updater_state_dict_round_trip_keeps_unfinished_episodes():
    """The updater's pending episodes survive a state_dict round trip."""
    auto = make_attack(update="auto")
    batches = collect(auto, (10,), 30, 7)
    external = make_attack(update="external")
    first = LCBTUpdater(external)
    first(batches[0])
    second = LCBTUpdater(external)
    second.load_state_dict(first.state_dict())
    for batch in batches[1:]:
        second(batch)
    assert same_trees(auto.lcbt, external.lcbt)


def test_updater_rejects_auto_mode_and_missing_records():
    """An auto-mode attack or data without an attack record is refused with a clear message."""
    with pytest.raises(ValueError, match="update='external'"):
        LCBTUpdater(make_attack(update="auto"))
    from tensordict import TensorDict

    updater = LCBTUpdater(make_attack(update="external"))
    with pytest.raises(KeyError, match="no \\('next', 'attack'\\) record"):
        updater(
            TensorDict(next=TensorDict(reward=torch.zeros(3, 1), batch_size=[3]), batch_size=[3])
        )
