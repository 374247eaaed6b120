"""The attacks under TorchRL's partial-step pattern: a ``"_step"`` mask, as ``ConditionalSkip`` makes."""

from __future__ import annotations

import functools

import pytest
import torch
from drift_env import DriftEnv
from torchrl.collectors import Collector
from torchrl.data import Composite
from torchrl.envs import Compose, ConditionalSkip, SerialEnv, TransformedEnv

from torchrl_lcbt import (
    LCBT,
    ConstantAttack,
    GridPartition,
    LCBTAttack,
    LCBTUpdater,
    OracleAttack,
    RandomAttack,
    TargetActionSet,
)

HORIZON = 5


def target_set() -> TargetActionSet:
    return TargetActionSet(lambda obs: torch.full((*obs.shape[:-1], 1), 0.5), radius=0.2)


def lcbt_attack(update: str = "auto") -> LCBTAttack:
    partition = GridPartition([0.0], [1.0], cells_per_dim=4)
    lcbt = LCBT(
        [-1.0], [1.0], horizon=HORIZON, num_cells=4, nu1=0.5, engine="python", cell_diameter=0.0
    )
    return LCBTAttack(lcbt, partition, target_set(), update=update)


def oracle_attack() -> OracleAttack:
    return OracleAttack(lambda obs, step: torch.full((*obs.shape[:-1], 1), 1.0), target_set())


def random_attack() -> RandomAttack:
    return RandomAttack(target_set(), seed=0)


def constant_attack() -> ConstantAttack:
    return ConstantAttack([1.0], target_set())


ATTACKS = pytest.mark.parametrize(
    "make_attack",
    [lcbt_attack, oracle_attack, random_attack, constant_attack],
    ids=["lcbt", "oracle", "random", "constant"],
)


def skip_env1_on_odd_calls() -> ConditionalSkip:
    """Env 1 of the pair skips every other call (a per-row mask that changes between calls)."""
    calls = {"n": 0}

    def cond(td):
        calls["n"] += 1
        return torch.tensor([False, calls["n"] % 2 == 1]).reshape(td.batch_size)

    return ConditionalSkip(cond)


def make_env(attack) -> TransformedEnv:
    # Compose applies inverses last to first: the skip writes "_step" before the attack reads it.
    base = SerialEnv(2, functools.partial(DriftEnv, [HORIZON]))
    return TransformedEnv(base, Compose(attack, skip_env1_on_odd_calls()))


def push_away(td):
    """Always -1: outside the target set, so every step that runs is attacked."""
    return td.set("action", torch.full((*td.batch_size, 1), -1.0))


@ATTACKS
def test_attack_partial_step_rows_that_skip_keep_record_and_step(make_attack):
    """A row that does not step keeps its record and step index; only executed steps are counted."""
    attack = make_attack()
    env = make_env(attack)
    data = env.rollout(8, push_away, break_when_any_done=False)
    record = data["next", "attack"]
    skipped = torch.arange(8) % 2 == 0  # env 1 skips calls 1, 3, 5, 7 (0-based rows 0, 2, 4, 6)
    # Env 0 steps every time: 0..4 then a new episode.
    assert record["step"][0].tolist() == [0, 1, 2, 3, 4, 0, 1, 2]
    steps_1 = record["step"][1].tolist()
    assert steps_1 == [-1, 0, 0, 1, 1, 2, 2, 3]  # repeats where it skipped (-1: the reset record)
    # A skipped row's record is the one before it, field by field.
    for field in ("attacked", "action", "node", "cell", "step"):
        rows = record[field][1]
        previous = data["attack", field][1]
        assert torch.equal(rows[skipped], previous[skipped]), field
    executed = 8 + int((~skipped).sum())
    assert attack.attack_loss == attack.attack_cost == executed
    assert attack._step_count.tolist() == [3, 4]


def test_attack_partial_step_updater_and_auto_agree():
    """LCBTUpdater, fed the data of an update="auto" run, rebuilds the trees that run built."""
    auto = lcbt_attack("auto")
    collector = Collector(make_env(auto), push_away, frames_per_batch=6, total_frames=60)
    batches = [batch.clone() for batch in collector]
    collector.shutdown()
    replayed = lcbt_attack("external")
    updater = LCBTUpdater(replayed)
    for batch in batches:
        updater(batch)
    assert updater.episodes_applied == replayed.lcbt.episodes == auto.lcbt.episodes == 9
    assert updater.dropped_steps == 0
    state, other = auto.lcbt.state_dict(), replayed.lcbt.state_dict()
    assert state.keys() == other.keys()
    assert all(torch.equal(state[key], other[key]) for key in state)


@ATTACKS
def test_attack_inverse_outside_a_step_changes_no_counter(make_attack):
    """env.transform.inv(td) outside a step rewrites the action but counts nothing."""
    attack = make_attack()
    env = TransformedEnv(DriftEnv([HORIZON]), attack)
    td = env.reset()
    push_away(td)
    out = env.transform.inv(td.clone())
    assert not torch.equal(out["action"], td["action"])  # the attacker's action
    assert (attack.attack_cost, attack.attack_loss, attack.episodes) == (0, 0, 0)
    env.rollout(3, push_away)
    assert (attack.attack_cost, attack.attack_loss) == (3, 3)


def test_attack_spec_without_parent_env_says_what_to_do():
    """Asking an attack outside any env for a spec raises a message naming TransformedEnv."""
    with pytest.raises(RuntimeError, match="put it in a TransformedEnv"):
        lcbt_attack().transform_observation_spec(Composite())


def test_attack_declares_the_action_as_its_inverse_key():
    """TorchRL's key machinery sees which entry the attack rewrites."""
    attack = lcbt_attack()
    assert attack.in_keys_inv == ["action"] and attack.out_keys_inv == ["action"]
