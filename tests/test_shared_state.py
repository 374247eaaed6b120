"""The attack state as data, and the receiver transform that installs it in a worker's attack."""

import pickle
import warnings

import pytest
import torch
from drift_env import DriftEnv
from multiworker import make_attack, make_worker_env, push_away_policy, same_state
from tensordict import TensorDict
from torchrl.envs import Compose, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl.weight_update.weight_sync_schemes import WeightStrategy

from torchrl_lcbt import (
    AttackStateReceiver,
    LCBTStateScheme,
    attach_receiver,
    lcbt_state,
    load_lcbt_state,
    receiver_path,
)


def trained_lcbt(episodes=6):
    """An LCBT with a few hand-made episodes applied (expanded trees, several cells)."""
    lcbt = make_attack().lcbt
    for index in range(episodes):
        cells = torch.tensor([index % 4, (index + 1) % 4, 2])
        lcbt.update_episode(cells, torch.tensor([1, 2, 1]), torch.rand(3), torch.tensor([True] * 3))
    return lcbt


def test_shared_state_round_trip_is_exact():
    """lcbt_state then load_lcbt_state reproduces the trees and statistics bit for bit."""
    source = trained_lcbt()
    state = lcbt_state(source)
    assert isinstance(state, TensorDict) and state.batch_size == torch.Size([])
    copy = make_attack().lcbt
    load_lcbt_state(copy, state)
    assert same_state(source, copy) and copy.episodes == source.episodes == 6
    # The state survives pickling (the queues and Ray's object store pickle it).
    load_lcbt_state(copy, pickle.loads(pickle.dumps(state)))
    assert same_state(source, copy)


def test_shared_state_is_a_copy_and_leaves_the_generator_out():
    """The state does not alias the learner's tensors; the RNG stays with each worker by default."""
    source = make_attack().lcbt
    source.generator = torch.Generator().manual_seed(0)
    state = lcbt_state(source)
    assert "generator_state" not in state.keys()
    assert "generator_state" in lcbt_state(source, include_generator=True).keys()
    sizes = source.state_dict()["tree_sizes"]
    state["tree_sizes"].zero_()
    assert torch.equal(source.state_dict()["tree_sizes"], sizes)


def test_shared_state_load_rejects_other_data():
    """Loading something that is not an LCBT state fails and names what is missing."""
    with pytest.raises(ValueError, match="'episodes': missing: this is not an LCBT state"):
        load_lcbt_state(make_attack().lcbt, {"weights": torch.zeros(3)})


def test_shared_state_receiver_installs_state_before_the_next_decision():
    """A received state is used from the next step on; the record says which k decided."""
    env = make_worker_env(worker=2)
    receiver = env.transform[-1]
    learner = trained_lcbt()
    receiver.receive(lcbt_state(make_attack().lcbt))  # an older state, superseded below
    receiver.receive(lcbt_state(learner))
    assert receiver.attack.lcbt.episodes == 0  # staged, not installed yet
    data = env.rollout(3, push_away_policy())
    assert receiver.received == 1  # only the newest state was installed
    assert same_state(receiver.attack.lcbt, learner)
    assert data["next", "attack", "worker"].unique().tolist() == [2]
    assert data["next", "attack", "version"].unique().tolist() == [6]
    expected, _ = learner.select(
        data["next", "attack", "step"][:, 0], data["next", "attack", "cell"][:, 0]
    )
    assert torch.equal(data["next", "attack", "node"][:, 0], expected)


def test_shared_state_receiver_takes_states_through_torchrl_weight_strategy():
    """The weight-sync path: WeightStrategy.apply_weights hands the extra state to the receiver."""
    env = make_worker_env(worker=0)
    receiver = env.transform[-1]
    learner = trained_lcbt()
    weights = TensorDict({"__extra_state__": lcbt_state(learner)}, batch_size=[])
    WeightStrategy("tensordict").apply_weights(receiver, weights)
    env.rollout(1, push_away_policy())
    assert same_state(receiver.attack.lcbt, learner)


def test_shared_state_receiver_single_trans_env_check():
    """check_env_specs passes with the worker and version entries declared."""
    check_env_specs(make_worker_env(worker=0))
    env = TransformedEnv(DriftEnv([3, 5]), Compose(StepCounter(10), make_attack()))
    check_env_specs(attach_receiver(env, worker=1))


def test_shared_state_env_state_dict_round_trip():
    """The worker env's state_dict loads back strictly (the receiver keeps its own extra state)."""
    env = make_worker_env(worker=0)
    env.rollout(2, push_away_policy())
    other = make_worker_env(worker=0)
    other.load_state_dict(env.state_dict())
    assert other.transform[-1].received == env.transform[-1].received


def test_shared_state_receiver_rejects_bad_placement_and_auto_mode():
    """Before its attack, or with an update='auto' attack, the receiver fails with a clear message."""
    attack = make_attack()
    env = TransformedEnv(DriftEnv([3]), Compose(AttackStateReceiver(attack), attack))
    with pytest.raises(ValueError, match="must come after its LCBTAttack"):
        env.observation_spec  # noqa: B018
    auto = make_attack()
    auto.update = "auto"
    with pytest.raises(ValueError, match="update='external'"):
        AttackStateReceiver(auto)
    with pytest.raises(TypeError, match="must be an LCBTAttack"):
        AttackStateReceiver(object())
    with pytest.raises(ValueError, match="non-negative int"):
        AttackStateReceiver(make_attack()).bind(-1)


def test_shared_state_receiver_path_finds_the_receiver():
    """receiver_path names the attribute path TorchRL resolves from a worker's collector."""
    assert receiver_path(make_worker_env()) == "env.transform[1]"
    attack = make_attack()
    # TorchRL flattens nested TransformedEnvs; it warns about it once per process only, so
    # whether this line warns depends on the tests that ran before it in the same worker.
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "Nested TransformedEnvs", UserWarning)
        nested = TransformedEnv(TransformedEnv(DriftEnv([3]), attack), AttackStateReceiver(attack))
    assert type(nested.base_env) is DriftEnv  # flattened: one TransformedEnv around the base
    assert receiver_path(nested) == "env.transform[1]"
    counted = TransformedEnv(DriftEnv([3]), Compose(make_attack(), StepCounter(10)))
    assert receiver_path(attach_receiver(counted)) == "env.transform[2]"
    with pytest.raises(ValueError, match="no AttackStateReceiver"):
        receiver_path(TransformedEnv(DriftEnv([3]), make_attack()))
    with pytest.raises(ValueError, match="exactly one LCBTAttack"):
        attach_receiver(TransformedEnv(DriftEnv([3]), StepCounter(10)))


def test_shared_state_scheme_pickles_for_workers_and_needs_explicit_weights():
    """The scheme travels to workers by pickle; it only sends the state it is given."""
    scheme = pickle.loads(pickle.dumps(LCBTStateScheme(timeout=5.0)))
    assert scheme.timeout == 5.0
    with pytest.raises(ValueError, match="sends the state it is given"):
        scheme.prepare_weights(None, "env.transform[1]", scheme._strategy)


class _Process:
    def __init__(self, alive: bool) -> None:
        self.alive, self.exitcode = alive, None if alive else -9

    def is_alive(self) -> bool:
        return self.alive


class _SlowAcks:
    """An ack queue that is empty for ``empty`` waits, then holds the acknowledgement."""

    def __init__(self, empty: int) -> None:
        self.empty, self.waits = empty, 0

    def get(self, timeout=None):
        import queue

        self.waits += 1
        if self.waits <= self.empty:
            raise queue.Empty
        return "ack"


def test_shared_state_scheme_waits_for_a_slow_live_worker_and_reports_a_dead_one():
    """The ack wait ends on the ack or on the worker's death, never on a clock by default."""
    scheme = LCBTStateScheme()
    slow = _SlowAcks(empty=50)  # 50 empty waits: longer than any fixed timeout would allow
    scheme._ack_queues, scheme._processes = {0: slow}, [_Process(alive=True)]
    scheme._wait_for_ack()
    assert slow.waits == 51
    scheme._ack_queues, scheme._processes = {0: _SlowAcks(empty=10**9)}, [_Process(alive=False)]
    with pytest.raises(TimeoutError, match="worker 0 exited \\(code -9\\) before acknowledging"):
        scheme._wait_for_ack()
