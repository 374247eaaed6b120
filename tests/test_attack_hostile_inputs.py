"""Hostile inputs to the attacks: each is refused with a clear error, and nothing moves when it is."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from drift_env import DriftEnv
from tensordict import TensorDict
from test_lcbt_attack import make_attack, push_away, target_policy
from torchrl.envs import TransformedEnv

from torchrl_lcbt import LCBT, GridPartition, LCBTAttack, OracleAttack, TargetActionSet
from torchrl_lcbt.algorithm import numba_available

ENGINES = [
    "python",
    pytest.param(
        "compiled",
        marks=pytest.mark.skipif(not numba_available(), reason="the compiled engine needs numba"),
    ),
]


def engine_attack(engine: str, **kwargs) -> LCBTAttack:
    attack = make_attack(**kwargs)
    lcbt = attack.lcbt
    attack.lcbt = LCBT(
        lcbt.low,
        lcbt.high,
        lcbt.horizon,
        lcbt.num_cells,
        nu1=lcbt.nu1,
        cell_diameter=lcbt.cell_diameter,
        engine=engine,
    )
    return attack


def state_of(attack) -> dict:
    """The attack's state_dict without its measured time (the one entry that is not a decision)."""
    state = attack.state_dict()
    extra = state["_extra_state"]
    extra["counters"] = extra["counters"][:3]
    return state


def same(first, second) -> bool:
    if isinstance(first, dict):
        return first.keys() == second.keys() and all(same(first[k], second[k]) for k in first)
    if isinstance(first, torch.Tensor):
        return torch.equal(first, second)
    return first == second


def counters(attack) -> tuple:
    return attack.attack_cost, attack.attack_loss, attack.episodes


# ---------------------------------------------------------------------------- clone and deepcopy
@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("how", ["clone", "deepcopy"])
def test_attack_clone_is_independent_of_the_original(engine, how):
    """clone() and deepcopy give their own trees, statistics, counters, buffers, steps and RNG."""
    env = TransformedEnv(DriftEnv([10]), engine_attack(engine))
    env.rollout(7, push_away)  # mid-episode: a step index and a buffer in use
    attack = env.transform
    twin = attack.clone() if how == "clone" else copy.deepcopy(attack)
    assert twin.parent is None
    assert twin.lcbt is not attack.lcbt and twin._buffer["cell"] is not attack._buffer["cell"]
    before = state_of(attack)
    assert same(state_of(twin), before)
    other = TransformedEnv(DriftEnv([10]), twin)  # a reused transform would raise here
    other.rollout(25, push_away, break_when_any_done=False)
    assert same(state_of(attack), before)  # the original did not move
    assert counters(attack) == (7, 7, 0) and counters(twin) == (32, 32, 2)
    # The original goes on as if the clone never ran: as a run that was never cloned.
    reference = TransformedEnv(DriftEnv([10]), engine_attack(engine))
    reference.rollout(7, push_away)
    for run in (env, reference):
        run.rollout(17, push_away, break_when_any_done=False)
    assert same(state_of(attack), state_of(reference.transform))


def test_attack_clone_copies_the_random_generator_state():
    """With uniform representatives, a clone draws its own stream, equal to the original's."""
    attack = make_attack(seed=3)
    twin = attack.clone()
    assert twin.lcbt.generator is not attack.lcbt.generator
    first = TransformedEnv(DriftEnv([10]), attack).rollout(5, push_away)
    second = TransformedEnv(DriftEnv([10]), twin).rollout(5, push_away)
    assert torch.equal(first["next", "attack", "action"], second["next", "attack", "action"])


def test_attack_clone_shares_only_configuration():
    """The target set and partition are shared by clone() (they hold no attack state)."""
    attack = make_attack()
    twin = attack.clone()
    assert twin.target is attack.target and twin.partition is attack.partition
    assert copy.deepcopy(attack).target is not attack.target


# ---------------------------------------------------------------------------- rewards
@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize(
    ("reward", "message"),
    [
        (math.inf, "reward contains inf"),
        (-math.inf, "reward contains inf"),
        (math.nan, "reward contains NaN"),
        (1e308, "sum to more than float64 holds"),
    ],
)
def test_lcbt_infinite_rewards_are_refused_and_change_nothing(engine, reward, message):
    """inf, -inf, NaN and overflowing rewards raise before any statistic moves (no NaN stored)."""
    lcbt = LCBT([-1.0], [1.0], horizon=3, num_cells=2, cell_diameter=0.0, engine=engine)
    lcbt.update_episode(
        torch.tensor([0, 1]), torch.tensor([1, 2]), torch.tensor([0.5, 1.0]), torch.ones(2).bool()
    )
    before = lcbt.state_dict()
    rewards = torch.tensor([1e308, reward, 1.0], dtype=torch.float64)
    with pytest.raises(ValueError, match=message):
        lcbt.update_episode(
            torch.tensor([0, 1, 1]), torch.tensor([1, 1, 1]), rewards, torch.ones(3).bool()
        )
    assert same(lcbt.state_dict(), before)
    assert bool(torch.isfinite(lcbt.state_dict()["stats_mean"]).all())


# ---------------------------------------------------------------------------- observations
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_partition_extreme_observations_fall_in_the_nearest_edge_cell_on_every_path(dtype):
    """1e30, inf and -inf give the nearest edge cell: batched, one-env and GridPartition.cell agree."""
    grid = GridPartition([0.0, 0.0], [1.0, 1.0], cells_per_dim=3)
    values = [1e30, -1e30, math.inf, -math.inf, 0.5, 1e18, -1e18]
    obs = torch.tensor([[a, b] for a in values for b in values], dtype=dtype)
    expected = []
    for a, b in obs.tolist():
        coord = [0 if x < 1 / 3 else 2 if x >= 2 / 3 else 1 for x in (a, b)]
        expected.append(coord[0] * 3 + coord[1])
    assert grid.cell(obs).tolist() == expected
    assert grid._cell(obs).tolist() == expected
    one = [grid._cell_one(row, dtype) for row in obs.tolist()]
    one = [
        cell if cell is not None else int(grid._cell(obs[i : i + 1])[0])
        for i, cell in enumerate(one)
    ]
    assert one == expected


def test_attack_extreme_observation_cells_agree_between_one_env_and_batched_paths():
    """The attack's record holds the same edge cell for a huge state on one env and in a batch."""
    attack = make_attack()
    attack.partition = GridPartition([0.0], [1.0], cells_per_dim=4)
    env = TransformedEnv(DriftEnv([10]), attack)
    for value, cell in ((1e30, 3), (math.inf, 3), (-math.inf, 0), (-1e30, 0)):
        td = env.reset().set("observation", torch.tensor([value]))
        one = env.step(push_away(td))["next", "attack", "cell"].item()
        batched = attack.partition.cell(torch.tensor([[value], [value]])).tolist()
        assert one == cell and batched == [cell, cell]


# ---------------------------------------------------------------------------- actions
@pytest.mark.parametrize("lengths", [(10,), (10, 10)], ids=["one-env", "batched"])
@pytest.mark.parametrize(
    ("action", "error", "message"),
    [
        (lambda shape: torch.ones(shape, dtype=torch.long), TypeError, "must be a floating-point"),
        (lambda shape: torch.ones(shape, dtype=torch.bool), TypeError, "must be a floating-point"),
        (lambda shape: torch.ones(*shape, 2), ValueError, "action spec's last dimension 1"),
        (lambda shape: torch.ones(shape[:-1]), ValueError, "action spec's last dimension 1"),
    ],
    ids=["int", "bool", "wide", "flat"],
)
def test_attack_bad_action_dtype_or_shape_names_the_action_spec(lengths, action, error, message):
    """Integer, boolean and misshapen actions raise an error about the action spec, not the target."""
    env = TransformedEnv(DriftEnv(list(lengths)), make_attack())
    td = env.reset()
    shape = (*env.batch_size, 1)
    with pytest.raises(error, match=message):
        env.step(td.set("action", action(shape)))
    assert counters(env.transform) == (0, 0, 0)


@pytest.mark.parametrize("lengths", [(10,), (10, 10)], ids=["one-env", "batched"])
@pytest.mark.parametrize(
    ("worst", "error", "message"),
    [
        (lambda obs: torch.full(obs.shape, math.nan), ValueError, "worst_action contains NaN"),
        (lambda obs: torch.ones(obs.shape, dtype=torch.long), TypeError, "floating-point"),
        (lambda obs: torch.ones(obs.shape[0], 3), ValueError, "must return actions of shape"),
        (lambda obs: torch.full(obs.shape, 1.5), ValueError, "outside the action spec's box"),
        (lambda obs: [1.0], TypeError, "must return a tensor"),
    ],
    ids=["nan", "int", "shape", "outside", "list"],
)
def test_oracle_attack_worst_action_is_checked_like_the_agents(lengths, worst, error, message):
    """A NaN, integer, misshapen or out-of-box worst action raises before any counter moves."""
    attack = OracleAttack(lambda obs, step: worst(obs), TargetActionSet(target_policy, 0.2))
    env = TransformedEnv(DriftEnv(list(lengths)), attack)
    with pytest.raises(error, match=message):
        env.rollout(3, push_away)
    assert counters(attack) == (0, 0, 0)


class _Failing(DriftEnv):
    def _step(self, tensordict):
        raise RuntimeError("the simulator broke")


@pytest.mark.parametrize("lengths", [(10,), (10, 10)], ids=["one-env", "batched"])
def test_attack_base_env_that_raises_changes_no_counter(lengths):
    """When the base env raises, attack_cost, attack_loss, episodes and step indices stay put."""
    attack = make_attack()
    env = TransformedEnv(_Failing(list(lengths)), attack)
    with pytest.raises(RuntimeError, match="the simulator broke"):
        env.rollout(3, push_away)
    assert counters(attack) == (0, 0, 0)
    assert attack._step_count.tolist() == [0] * len(lengths)


# ---------------------------------------------------------------------------- the transform's state
def saved_attack(engine="python"):
    env = TransformedEnv(DriftEnv([10, 10]), engine_attack(engine))
    env.rollout(14, push_away, break_when_any_done=False)
    return env.transform


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize(
    ("corrupt", "message"),
    [
        (lambda s: s.pop("counters"), "no 'counters' entry"),
        (
            lambda s: s.update(counters=torch.tensor([1.0, -1.0, 0.0, 0.0], dtype=torch.float64)),
            "non-negative",
        ),
        (
            lambda s: s.update(counters=torch.tensor([math.nan, 0, 0, 0], dtype=torch.float64)),
            "non-negative",
        ),
        (lambda s: s.update(step_count=torch.tensor([0, 10])), r"step indices in \[0, 10\)"),
        (lambda s: s.update(step_count=torch.tensor([0.0, 1.0])), "'step_count': expected dtype"),
        (
            lambda s: s["buffer"].update(cell=torch.zeros(2, 3, dtype=torch.long)),
            r"expected shape \(2, 10\)",
        ),
        (lambda s: s["buffer"]["node"].fill_(10**6), "a node of that step's tree"),
        (lambda s: s["buffer"]["reward"].fill_(math.inf), "a finite reward"),
        (lambda s: s["lcbt"]["tree_left"].fill_(0), "'tree_left'"),
        (lambda s: s["lcbt"].pop("stats_mean"), "'stats_mean': missing"),
    ],
    ids=[
        "no-counters",
        "negative",
        "nan",
        "step",
        "step-dtype",
        "buffer-shape",
        "buffer-node",
        "buffer-reward",
        "cycle",
        "lcbt-key",
    ],  # fmt: skip
)
def test_attack_set_extra_state_refuses_damaged_states_whole(engine, corrupt, message):
    """A damaged extra state raises ValueError naming the entry; the attack is exactly as it was."""
    attack = saved_attack(engine)
    state = copy.deepcopy(attack.get_extra_state())
    corrupt(state)
    before = state_of(attack)
    with pytest.raises(ValueError, match=message):
        attack.set_extra_state(state)
    assert same(state_of(attack), before)


# ---------------------------------------------------------------------------- updaters
def boundary_batches():
    """Two collected batches of one env with an episode spanning their boundary."""
    from test_updater import collect

    return collect(make_attack(update="auto"), (5,), 14, 7)


def test_updater_refused_batch_keeps_the_carry_over():
    """After a refused batch, feeding the corrected one gives the trees of an undisturbed updater."""
    from torchrl_lcbt import LCBTUpdater

    first, second = boundary_batches()
    reference = make_attack(update="external")
    expected = LCBTUpdater(reference)
    expected(first)
    expected(second)
    attack = make_attack(update="external")
    updater = LCBTUpdater(attack)
    updater(first)
    broken = second.clone()
    broken["next", "reward"][0] = math.nan  # step 7: the episode started in the first batch
    with pytest.raises(ValueError, match="reward contains NaN"):
        updater(broken)
    assert attack.lcbt.episodes == 1 and updater.episodes_applied == 1
    updater(second)
    assert updater.episodes_applied == expected.episodes_applied == 2
    assert updater.dropped_steps == expected.dropped_steps == 0
    assert same(attack.lcbt.state_dict(), reference.lcbt.state_dict())


def test_worker_updater_refused_batch_keeps_the_carry_over():
    """WorkerUpdater too: nothing applied, carry-over and trajectory ids kept on a refused batch."""
    from multiworker import make_attack as worker_attack
    from test_worker_updater import worker_batches

    from torchrl_lcbt import WorkerUpdater

    batches = worker_batches(0, frames=24, frames_per_batch=12)
    expected = WorkerUpdater(worker_attack())
    for batch in batches:
        expected(batch)
    updater = WorkerUpdater(worker_attack())
    updater(batches[0])
    applied, pending = updater.episodes_applied, updater.pending_steps
    broken = batches[1].clone()
    broken["next", "reward"][..., 0, :] = math.inf
    with pytest.raises(ValueError, match="reward contains inf"):
        updater(broken)
    assert (updater.episodes_applied, updater.pending_steps) == (applied, pending)
    updater(batches[1])
    assert updater.episodes_applied == expected.episodes_applied > applied
    assert updater.duplicates_skipped == 0
    assert same(updater.attack.lcbt.state_dict(), expected.attack.lcbt.state_dict())


# ---------------------------------------------------------------------------- receivers and learner
def test_receiver_refuses_a_damaged_pushed_state_and_keeps_deciding():
    """A damaged pushed state raises ValueError at delivery; the worker keeps its state."""
    from multiworker import make_attack as worker_attack
    from multiworker import make_worker_env

    from torchrl_lcbt import lcbt_state

    env = make_worker_env(worker=0)
    receiver = env.transform[-1]
    before = receiver.attack.lcbt.state_dict()
    state = lcbt_state(worker_attack().lcbt)
    state["tree_left"][0] = 0
    with pytest.raises(ValueError, match="'tree_left'"):
        receiver.receive(state)
    with pytest.raises(ValueError, match="'tree_left'"):
        receiver.set_extra_state(state.to_dict())
    partial = {
        "episodes": torch.tensor(3)
    }  # a push missing most of the state: refused, not ignored
    with pytest.raises(ValueError, match="missing"):
        receiver.set_extra_state(partial)
    assert not receiver.apply_received()
    assert same(receiver.attack.lcbt.state_dict(), before)


def test_lcbt_state_over_another_box_is_refused_by_every_way_in():
    """load_state_dict, load_lcbt_state and set_extra_state refuse a state over another action box."""
    from torchrl_lcbt import load_lcbt_state

    small = LCBT([-1.0], [1.0], horizon=10, num_cells=4, cell_diameter=0.0)
    attack = make_attack()
    attack.lcbt = LCBT([-2.0], [2.0], horizon=10, num_cells=4, cell_diameter=0.0)
    before = attack.lcbt.state_dict()
    with pytest.raises(ValueError, match="another action box"):
        attack.lcbt.load_state_dict(small.state_dict())
    with pytest.raises(ValueError, match="another action box"):
        load_lcbt_state(attack.lcbt, TensorDict(small.state_dict(), batch_size=[]))
    extra = attack.get_extra_state()
    extra["lcbt"] = small.state_dict()
    with pytest.raises(ValueError, match="another action box"):
        attack.set_extra_state(extra)
    assert same(attack.lcbt.state_dict(), before)
