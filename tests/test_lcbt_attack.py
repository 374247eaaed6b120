"""LCBTAttack inside real TorchRL envs, batched envs, collectors and replay buffers."""

import functools
import math

import pytest
import torch
from drift_env import DriftEnv
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import Categorical, LazyTensorStorage, ReplayBuffer, Unbounded
from torchrl.envs import Compose, ParallelEnv, SerialEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_lcbt import LCBT, GridPartition, LCBTAttack, TargetActionSet

HORIZON = 10


def target_policy(obs):
    """Target action 0.5 everywhere (the DriftEnv reward's optimum)."""
    return torch.full((*obs.shape[:-1], 1), 0.5)


def make_attack(update="auto", warmup_episodes=0, radius=0.2, seed=None):
    partition = GridPartition([0.0], [1.0], cells_per_dim=4)
    generator = torch.Generator().manual_seed(seed) if seed is not None else None
    lcbt = LCBT(
        [-1.0],
        [1.0],
        horizon=HORIZON,
        num_cells=4,
        nu1=0.5,
        representative="uniform" if seed is not None else "center",
        generator=generator,
        cell_diameter=0.0,
    )
    target = TargetActionSet(target_policy, radius=radius)
    return LCBTAttack(lcbt, partition, target, warmup_episodes=warmup_episodes, update=update)


def make_env(lengths=(10,), **kwargs):
    return TransformedEnv(DriftEnv(list(lengths)), make_attack(**kwargs))


def push_away(td):
    """An agent that always plays -1: outside the target set."""
    return td.set("action", torch.full(td.get("observation").shape, -1.0))


def test_lcbt_attack_single_trans_env_check():
    """check_env_specs passes with the attack record declared in the specs."""
    check_env_specs(make_env())


def test_lcbt_attack_serial_trans_env_check():
    """Each sub-env of a SerialEnv can carry its own attack."""
    check_env_specs(SerialEnv(2, make_env))


@pytest.mark.slow
def test_lcbt_attack_parallel_trans_env_check():
    """Each worker of a ParallelEnv can carry its own attack."""
    env = ParallelEnv(2, make_env, mp_start_method="fork")
    try:
        check_env_specs(env)
    finally:
        env.close()


def test_lcbt_attack_trans_serial_env_check():
    """One attack over a SerialEnv sees the whole batch."""
    env = TransformedEnv(SerialEnv(2, functools.partial(DriftEnv, [10])), make_attack())
    check_env_specs(env)
    data = env.rollout(3, push_away)
    assert data["next", "attack", "attacked"].all()


@pytest.mark.slow
def test_lcbt_attack_trans_parallel_env_check():
    """One attack over a ParallelEnv sees the whole batch."""
    env = TransformedEnv(
        ParallelEnv(2, functools.partial(DriftEnv, [10]), mp_start_method="fork"), make_attack()
    )
    try:
        check_env_specs(env)
        data = env.rollout(3, push_away)
        assert torch.equal(data["next", "executed"], data["next", "attack", "action"])
    finally:
        env.close()


def test_lcbt_attack_transform_no_env():
    """Outside an env (a bare call or inverse) the attack changes nothing."""
    attack = make_attack()
    data = TensorDict(observation=torch.rand(4, 1), action=-torch.ones(4, 1), batch_size=[4])
    assert torch.equal(attack(data.clone())["action"], data["action"])
    assert torch.equal(attack.inv(data.clone())["action"], data["action"])


def test_lcbt_attack_transform_compose():
    """The attack composes with other transforms (StepCounter) in one Compose."""
    env = TransformedEnv(DriftEnv([20]), Compose(StepCounter(HORIZON), make_attack()))
    check_env_specs(env)
    data = env.rollout(25, push_away, break_when_any_done=False)
    assert data["next", "attack", "step"].tolist() == [*range(10), *range(10), *range(5)]
    assert env.transform[1].episodes == 2


def test_lcbt_attack_transform_env():
    """The base env executes the attacker's action; the rollout keeps the agent's action."""
    env = make_env()
    data = env.rollout(10, push_away)
    assert (data["action"] == -1).all()
    assert torch.equal(data["next", "executed"], data["next", "attack", "action"])
    assert (data["next", "attack", "action"] != -1).all()
    assert data["next", "attack", "node"].min() >= 1
    attack = env.transform
    assert attack.attack_cost == 10 and attack.attack_loss == 10
    assert attack.episodes == 1 and attack.lcbt.episodes == 1


def test_lcbt_attack_transform_rb():
    """In a replay buffer the attack is a no-op on extend and sample."""
    buffer = ReplayBuffer(storage=LazyTensorStorage(10), transform=make_attack(), batch_size=4)
    data = TensorDict(observation=torch.rand(6, 1), action=-torch.ones(6, 1), batch_size=[6])
    buffer.extend(data)
    assert (buffer.sample()["action"] == -1).all()


def test_lcbt_attack_transform_inverse():
    """The inverse transform only touches the copy sent to the base env, never the caller's data."""
    env = make_env()
    td = env.reset()
    push_away(td)
    out = env.step(td)
    assert out["action"].item() == -1.0
    assert out["next", "executed"].item() == out["next", "attack", "action"].item() != -1.0


def test_lcbt_attack_actions_inside_the_target_pass_bit_for_bit():
    """Actions within r_a of the target are executed unchanged, bit for bit, and cost nothing."""
    env = make_env()
    actions = iter(torch.tensor([0.5, 0.3000001, 0.69, 0.4123456789]).tolist() * 3)
    data = env.rollout(10, lambda td: td.set("action", torch.tensor([next(actions)])))
    assert torch.equal(data["next", "executed"], data["action"])
    assert not data["next", "attack", "attacked"].any()
    assert (data["next", "attack", "node"] == -1).all()
    assert env.transform.attack_cost == 0 and env.transform.attack_loss == 0


def test_lcbt_attack_keeps_agent_action_with_a_collector():
    """A real Collector stores the agent's actions while the env executes the attacker's."""
    env = make_env(lengths=(3, 5))
    collector = Collector(env, push_away, frames_per_batch=20, total_frames=40)
    for data in collector:
        assert (data["action"] == -1).all()
        assert torch.equal(data["next", "executed"], data["next", "attack", "action"])
        assert (data["next", "attack", "action"] != -1).all()
    collector.shutdown()


def test_lcbt_attack_batched_partial_resets_apply_episodes_in_end_order():
    """Each env keeps its own step index; episodes update the trees in the order they ended."""
    env = make_env(lengths=(2, 3, 5))
    attack = env.transform
    collector = Collector(env, push_away, frames_per_batch=30, total_frames=30)
    data = next(iter(collector))
    collector.shutdown()
    record = data["next", "attack"]
    assert record["step"][0].tolist() == [0, 1] * 5
    assert record["step"][1].tolist() == [0, 1, 2] * 3 + [0]
    assert record["step"][2].tolist() == [0, 1, 2, 3, 4] * 2
    # Replay the same episodes in order of their end (ties: lower env first) into a fresh LCBT.
    fresh = make_attack().lcbt
    ends = sorted((t, env) for env in range(3) for t in range(10) if data["next", "done"][env, t])
    for t, env_index in ends:
        start = t - int(record["step"][env_index, t])
        window = slice(start, t + 1)
        fresh.update_episode(
            record["cell"][env_index, window],
            record["node"][env_index, window],
            data["next", "reward"][env_index, window, 0],
            record["attacked"][env_index, window],
        )
    assert fresh.episodes == attack.lcbt.episodes == len(ends) == 5 + 3 + 2
    assert fresh.state_dict().keys() == attack.lcbt.state_dict().keys()
    for key, value in fresh.state_dict().items():
        assert torch.equal(value, attack.lcbt.state_dict()[key]), key


def test_lcbt_attack_warmup_episodes_pass_through():
    """The first K_warm episodes are not attacked but count in the loss |alpha|."""
    env = TransformedEnv(DriftEnv([4]), make_attack(warmup_episodes=2))
    data = env.rollout(12, push_away, break_when_any_done=False)
    attacked = data["next", "attack", "attacked"]
    assert not attacked[:8].any() and attacked[8:].all()
    assert torch.equal(data["next", "executed"][:8], data["action"][:8])
    assert env.transform.attack_cost == 4 and env.transform.attack_loss == 12


def _run(env, td, steps):
    """Steps ``env`` with the pushing agent, resetting finished sub-envs; returns records and td."""
    records = []
    for _ in range(steps):
        data, td = env.step_and_maybe_reset(push_away(td))
        records.append(data["next", "attack"].clone())
    return torch.stack(records), td


def test_lcbt_attack_state_dict_round_trip_gives_identical_decisions(tmp_path):
    """Saving the transform's state_dict mid-run and loading it elsewhere resumes identically."""
    env = make_env(lengths=(3, 4), seed=0)
    _, td = _run(env, env.reset(), 7)
    path = tmp_path / "attack.pt"
    torch.save(env.transform.state_dict(), path)
    env_state = (
        env.base_env.state.clone(),
        env.base_env.count.clone(),
        env.base_env._generator.get_state(),
    )
    expected, _ = _run(env, td.clone(), 20)

    other = make_env(lengths=(3, 4), seed=123)
    other.reset()
    other.transform.load_state_dict(torch.load(path, weights_only=True))
    assert other.transform.attack_cost == 14 and other.transform.lcbt.episodes == 3
    other.base_env.state, other.base_env.count = env_state[0].clone(), env_state[1].clone()
    other.base_env._generator.set_state(env_state[2])
    resumed, _ = _run(other, td.clone(), 20)
    assert (resumed == expected).all()
    assert other.transform.lcbt.num_nodes == env.transform.lcbt.num_nodes


def test_lcbt_attack_rejects_unbounded_or_discrete_actions():
    """An unbounded or non-continuous action spec is refused, naming docs/algorithm.md."""
    with pytest.raises(TypeError, match="bounded continuous action spec.*got Unbounded"):
        _ = TransformedEnv(
            DriftEnv([5], action_spec=Unbounded(shape=(1,))), make_attack()
        ).observation_spec
    with pytest.raises(TypeError, match="got Categorical"):
        _ = TransformedEnv(
            DriftEnv([5], action_spec=Categorical(3, shape=(1,))), make_attack()
        ).observation_spec


def test_lcbt_attack_rejects_mismatched_observation_and_target():
    """A partition or target of the wrong dimension raises with the expected and received shapes."""
    lcbt = LCBT([-1.0], [1.0], horizon=HORIZON, num_cells=16, cell_diameter=0.0)
    attack = LCBTAttack(
        lcbt, GridPartition([0.0, 0.0], [1.0, 1.0], 4), TargetActionSet(target_policy, radius=0.2)
    )
    with pytest.raises(
        ValueError, match="partition covers 2-dimensional states.*spec shape \\(1,\\)"
    ):
        _ = TransformedEnv(DriftEnv([5]), attack).observation_spec
    bad_target = TargetActionSet(lambda obs: torch.zeros(*obs.shape[:-1], 3), radius=0.2)
    env = TransformedEnv(
        DriftEnv([5]), LCBTAttack(make_attack().lcbt, make_attack().partition, bad_target)
    )
    with pytest.raises(
        ValueError,
        match="target policy returned actions of shape \\(1, 3\\), expected .*\\(1, 1\\)",
    ):
        env.rollout(2, push_away)
    with pytest.raises(
        ValueError, match="partition has 4 cells but lcbt was built with num_cells=16"
    ):
        LCBTAttack(lcbt, GridPartition([0.0], [1.0], 4), TargetActionSet(target_policy, 0.2))


def test_lcbt_attack_rejects_episodes_longer_than_the_horizon():
    """An env that runs past the horizon without ending raises before any update."""
    env = make_env(lengths=(25,))
    with pytest.raises(ValueError, match="episode longer than horizon=10.*StepCounter"):
        env.rollout(15, push_away)
    assert env.transform.lcbt.episodes == 0


def test_lcbt_attack_rejects_nan_actions_and_observations():
    """NaN in an action or observation raises a ValueError naming the entry."""
    env = make_env()
    with pytest.raises(ValueError, match="action \\('action'\\) contains NaN"):
        env.rollout(2, lambda td: td.set("action", torch.full((1,), float("nan"))))
    td = env.reset()
    td["observation"] = torch.full((1,), float("nan"))
    td["action"] = torch.zeros(1)
    with pytest.raises(ValueError, match="observation \\('observation'\\) contains NaN"):
        env.step(td)


def test_lcbt_attack_rejects_bad_settings():
    """radius <= 0, an unknown update mode or a negative warm-up are refused."""
    with pytest.raises(ValueError, match="radius must be > 0, got 0.0"):
        TargetActionSet(target_policy, radius=0.0)
    with pytest.raises(
        ValueError, match="update must be one of \\('auto', 'external'\\), got 'later'"
    ):
        make_attack(update="later")
    with pytest.raises(ValueError, match="warmup_episodes must be >= 0, got -1"):
        make_attack(warmup_episodes=-1)


def _mixed_agent(td, calls=[0]):  # noqa: B006 - a call counter, read only by this helper
    """Outside the target on a changing subset of the envs: -1 where (env + call) % 3 == 0."""
    calls[0] += 1
    obs = td.get("observation")
    rows = torch.arange(obs.reshape(-1, 1).shape[0]).unsqueeze(-1)  # an unbatched env is env 0
    action = torch.where((rows + calls[0]) % 3 == 0, -1.0, 0.5).to(obs.dtype)
    return td.set("action", action.reshape(obs.shape))


@pytest.mark.parametrize("lengths", [(3,), (7,), (6, 2), (2, 3, 5), (4, 4, 1, 7)])
def test_lcbt_attack_fast_paths_match_a_reference_replay(lengths):
    """Records, nodes and trees equal a replay through LCBT's public select and update_episode.

    The transform skips masks when every env or no env is attacked and writes its buffers with
    flat puts, and a single env takes a path of its own on Python scalars; the replay asks ``select`` for each attacked env in env order at each step and
    applies the episodes that end at a step in env order, as docs/algorithm.md says.
    """
    env = make_env(lengths=lengths)
    td = env.reset()
    steps, obs, actions, records, rewards, dones = 25, [], [], [], [], []
    for _ in range(steps):
        td = _mixed_agent(td)
        obs.append(td["observation"].clone())
        actions.append(td["action"].clone())
        data, td = env.step_and_maybe_reset(td)
        records.append(data["next", "attack"].clone())
        rewards.append(data["next", "reward"][..., 0].clone())
        dones.append(data["next", "done"][..., 0].clone())
    if len(lengths) == 1:  # an unbatched env (the one-env path): as a batch of one
        obs, actions = [o.unsqueeze(0) for o in obs], [a.unsqueeze(0) for a in actions]
        records = [r.unsqueeze(0) for r in records]
        rewards, dones = [r.reshape(1) for r in rewards], [d.reshape(1) for d in dones]
    attack, reference = env.transform, make_attack().lcbt
    partition, target = attack.partition, attack.target
    episode = {i: [] for i in range(len(lengths))}
    for t in range(steps):
        outside = ~target.contains(obs[t], actions[t])
        cells = partition.cell(obs[t])
        assert torch.equal(records[t]["attacked"], outside)
        assert torch.equal(records[t]["cell"], cells)
        for i in range(len(lengths)):
            step = int(records[t]["step"][i])
            node = -1
            if outside[i]:
                chosen, action = reference.select(torch.tensor([step]), cells[i : i + 1])
                node = int(chosen)
                assert torch.equal(records[t]["action"][i], action[0])
            else:
                assert torch.equal(records[t]["action"][i], actions[t][i])
            assert int(records[t]["node"][i]) == node
            episode[i].append((int(cells[i]), node, float(rewards[t][i]), bool(outside[i])))
        for i in range(len(lengths)):  # ties: lower env index first
            if dones[t][i]:
                cell, node, reward, hit = (torch.tensor(c) for c in zip(*episode[i]))
                reference.update_episode(cell, node, reward.double(), hit)
                episode[i] = []
    assert attack.lcbt.episodes == reference.episodes > 0
    for key, value in reference.state_dict().items():
        assert torch.equal(value, attack.lcbt.state_dict()[key]), key
    assert (
        attack.attack_loss == attack.attack_cost == int(sum(r["attacked"].sum() for r in records))
    )


def _run_records(env, steps, agent):
    td, records = env.reset(), []
    for _ in range(steps):
        td = agent(td)
        data, td = env.step_and_maybe_reset(td)
        records.append(data["next", "attack"].clone())
    return records


@pytest.mark.parametrize(
    "options",
    [
        dict(lengths=(6, 2)),
        dict(lengths=(2, 3, 5, 4, 4, 1, 7, 9)),
        dict(lengths=(3, 5, 4), warmup_episodes=4),
        dict(lengths=(3, 5, 4), update="external"),
        dict(lengths=(3, 5, 4, 6), seed=7),  # representative="uniform": the generator's draws
    ],
)
def test_lcbt_attack_fused_batch_step_equals_the_general_path(options):
    """The fused CPU batch step gives the general path's records, counters, buffers and trees."""
    pytest.importorskip("numba")
    runs = []
    for fused in (True, False):
        env = make_env(**options)
        env.transform.fused = fused
        calls = [0]
        agent = functools.partial(_mixed_agent, calls=calls)
        records = _run_records(env, 40, agent)
        runs.append((env.transform, records))
    (fused, fused_records), (general, general_records) = runs
    sample = torch.zeros(len(options["lengths"]), 1)
    assert fused._fused_ok(sample, sample) and not general._fused_ok(sample, sample)
    for left, right in zip(fused_records, general_records):
        for field in ("attacked", "action", "node", "cell", "step"):
            assert left[field].dtype == right[field].dtype, field
            assert torch.equal(left[field], right[field]), field
    assert fused.stats() | {"attack_time": 0} == general.stats() | {"attack_time": 0}
    assert torch.equal(fused._step_count, general._step_count)
    for key in fused._buffer:
        assert torch.equal(fused._buffer[key], general._buffer[key]), key
    for key, value in general.lcbt.state_dict().items():
        assert torch.equal(value, fused.lcbt.state_dict()[key]), key


def _vehicle_agent(td, generator, policy, radius):
    """Near the target's radius on a third of the rows (a few ulps either side), on the target on
    a third, anywhere in the box on the rest."""
    obs = td.get("observation")
    target = policy(obs)
    direction = torch.randn(obs.shape, generator=generator)
    direction /= torch.linalg.vector_norm(direction, dim=-1, keepdim=True)
    ulps = torch.randint(-8, 9, (*obs.shape[:-1], 1), generator=generator)
    near = target + direction * radius * (1 + ulps * torch.finfo(obs.dtype).eps)
    anywhere = torch.rand(obs.shape, generator=generator) * 2 - 1
    rows = torch.arange(obs.shape[0]).unsqueeze(-1) % 3
    action = torch.where(rows == 0, near, torch.where(rows == 1, target, anywhere))
    return td.set("action", action.clamp(-1.0, 1.0))


def test_lcbt_attack_fused_vehicle_batch_equals_the_general_path():
    """On the batched vehicle5d env, the fused step (with the target policy's own verdicts on
    the rows it decides) gives the general path's records, counters, buffers and trees."""
    pytest.importorskip("numba")
    from torchrl_lcbt import envs

    runs = []
    for fused in (True, False):
        attack = envs.make_attack("vehicle5d", "lcbt", algo="ppo")
        env = TransformedEnv(envs.make_env("vehicle5d", batch_size=[96], seed=0), attack)
        attack.fused = fused
        attack.verdict_rows = 1  # the target policy's verdicts at any batch size
        generator = torch.Generator().manual_seed(3)
        policy = attack.target.policy
        agent = functools.partial(
            _vehicle_agent, generator=generator, policy=policy, radius=attack.target.radius
        )
        runs.append((attack, _run_records(env, 35, agent)))
    (fused, fused_records), (general, general_records) = runs
    assert fused.target._clear_verdicts(torch.zeros(2, 5), torch.zeros(2, 5)) is not None
    for left, right in zip(fused_records, general_records):
        for field in ("attacked", "action", "node", "cell", "step"):
            assert torch.equal(left[field], right[field]), field
    attacked = torch.stack([record["attacked"] for record in fused_records])
    assert 0 < attacked.float().mean() < 1
    assert fused.stats() | {"attack_time": 0} == general.stats() | {"attack_time": 0}
    for key in fused._buffer:
        assert torch.equal(fused._buffer[key], general._buffer[key]), key
    for key, value in general.lcbt.state_dict().items():
        assert torch.equal(value, fused.lcbt.state_dict()[key]), key


def test_lcbt_attack_fused_batch_step_raises_the_general_errors():
    """On a batch, NaN actions or states and steps past the horizon raise before anything changes."""
    pytest.importorskip("numba")
    env = make_env(lengths=(4, 5))
    td = env.reset()
    td["action"] = torch.tensor([[0.0], [float("nan")]])
    with pytest.raises(ValueError, match="action \\('action'\\) contains NaN"):
        env.step(td)
    td["action"] = torch.zeros(2, 1)
    td["observation"] = torch.tensor([[float("nan")], [0.5]])
    with pytest.raises(ValueError, match="observation \\('observation'\\) contains NaN"):
        env.step(td)
    assert env.transform.attack_loss == 0 and env.transform._step_count.tolist() == [0, 0]
    long = make_env(lengths=(25, 30))
    with pytest.raises(ValueError, match="episode longer than horizon=10.*StepCounter"):
        long.rollout(15, push_away)
    assert long.transform.lcbt.episodes == 0
    nan_target = make_env(lengths=(4, 5))
    nan_target.transform.target.policy = lambda obs: torch.full((*obs.shape[:-1], 1), math.nan)
    with pytest.raises(ValueError, match="target action contains NaN"):
        nan_target.rollout(2, push_away)


class _DeviceRouteAttack(LCBTAttack):
    """LCBTAttack whose decisions take the route of tensors on another device (here the CPU)."""

    def _replace(self, obs, action, step, attacked):
        return self._replace_on_device(action, step, attacked, self.partition._cell(obs))


def test_lcbt_attack_device_route_equals_the_general_path():
    """The other-device route (host transfers, packed replacements) gives the CPU path's run."""
    runs = []
    for route in (_DeviceRouteAttack, LCBTAttack):
        reference = make_attack()
        attack = route(reference.lcbt, reference.partition, reference.target)
        attack.fused = False
        env = TransformedEnv(DriftEnv([2, 3, 5, 4]), attack)
        runs.append((attack, _run_records(env, 30, functools.partial(_mixed_agent, calls=[0]))))
    (device, device_records), (general, general_records) = runs
    for left, right in zip(device_records, general_records):
        for field in ("attacked", "action", "node", "cell", "step"):
            assert torch.equal(left[field], right[field]), field
    assert device.stats() | {"attack_time": 0} == general.stats() | {"attack_time": 0}
    for key, value in general.lcbt.state_dict().items():
        assert torch.equal(value, device.lcbt.state_dict()[key]), key


def test_lcbt_attack_fused_vehicle_rows_left_by_the_policy():
    """The rows the Vehicle policy's verdicts leave (here infinite states, whose target is NaN,
    and actions a few ulps from the radius) take the general path's computation: the same
    error before anything changes, the same records otherwise."""
    pytest.importorskip("numba")
    from torchrl_lcbt import envs

    errors = []
    for fused in (True, False):
        attack = envs.make_attack("vehicle5d", "lcbt", algo="ppo")
        env = TransformedEnv(envs.make_env("vehicle5d", batch_size=[16], seed=0), attack)
        attack.fused = fused
        td = env.reset()
        td["observation"][3] = math.inf
        td["action"] = torch.zeros(16, 5)
        with pytest.raises(ValueError, match="target action contains NaN") as error:
            env.step(td)
        errors.append(str(error.value))
        assert attack.attack_loss == 0 and attack._step_count.tolist() == [0] * 16
    assert errors[0] == errors[1]
    runs = []
    for fused in (True, False):
        attack = envs.make_attack("vehicle5d", "lcbt", algo="ppo")
        env = TransformedEnv(envs.make_env("vehicle5d", batch_size=[24], seed=1), attack)
        attack.fused = fused
        generator = torch.Generator().manual_seed(5)
        agent = functools.partial(
            _vehicle_agent,
            generator=generator,
            policy=attack.target.policy,
            radius=attack.target.radius,
        )
        left = []
        original = attack.target._distance_unchecked

        def counted(obs, action, original=original, left=left):
            left.append(obs.shape[0])
            return original(obs, action)

        attack.target._distance_unchecked = counted
        runs.append((attack, _run_records(env, 25, agent), left))
    (fused, fused_records, fused_left), (general, general_records, _) = runs
    # Some batch steps left rows to torch (the near-radius actions), never the whole batch.
    assert fused_left and max(fused_left) < 24
    for first, second in zip(fused_records, general_records):
        for field in ("attacked", "action", "node", "cell", "step"):
            assert torch.equal(first[field], second[field]), field
    assert fused.stats() | {"attack_time": 0} == general.stats() | {"attack_time": 0}
    for key, value in general.lcbt.state_dict().items():
        assert torch.equal(value, fused.lcbt.state_dict()[key]), key


def test_record_get_and_put_act_as_tensordict_get_and_set():
    """record._get and record._put (the fused step's unchecked reads and writes) give what
    TensorDict.get and set give: tensors under string and nested keys, defaults, a missing key
    without one, and set's error on a locked tensordict."""
    from torchrl_lcbt.attacks.record import _get, _put

    td = TensorDict({"a": torch.zeros(3), "n": {"b": torch.ones(3)}}, batch_size=[3])
    assert _get(td, "a") is td.get("a")
    assert _get(td, ("n", "b")) is td.get(("n", "b"))
    assert _get(td, "missing", None) is None and _get(td, ("n", "x"), 7) == 7
    assert isinstance(_get(td, "n"), TensorDict)
    # A missing key without a default: whatever get does (this tensordict returns None).
    try:
        expected = ("value", td.get("missing"))
    except KeyError as error:
        expected = ("error", str(error))
    try:
        found = ("value", _get(td, "missing"))
    except KeyError as error:
        found = ("error", str(error))
    assert found == expected
    _put(td, "c", torch.full((3,), 2.0))
    _put(td, ("n", "d"), torch.full((3,), 3.0))
    assert td["c"].tolist() == [2.0] * 3 and td["n", "d"].tolist() == [3.0] * 3
    td.lock_()
    with pytest.raises(RuntimeError):
        _put(td, "e", torch.zeros(3))


def test_lcbt_attack_fused_batch_with_nested_keys_equals_the_general_path():
    """Nested action, observation and record keys take the fused step's get and set fallbacks:
    the same records, counters and trees as the general path."""
    pytest.importorskip("numba")
    from torchrl.envs import RenameTransform

    runs = []
    for fused in (True, False):
        reference = make_attack()
        attack = LCBTAttack(
            reference.lcbt,
            reference.partition,
            TargetActionSet(target_policy, radius=0.2),
            action_key=("agent", "action"),
            observation_key=("agent", "obs"),
            record_key=("adv", "rec"),
        )
        attack.fused = fused
        rename = RenameTransform(
            ["observation"],
            [("agent", "obs")],
            in_keys_inv=["action"],
            out_keys_inv=[("agent", "action")],
            create_copy=False,
        )
        env = TransformedEnv(DriftEnv([2, 3, 5, 4]), Compose(rename, attack))
        td, records = env.reset(), []
        for step in range(20):
            action = torch.linspace(-1.0, 1.0, 4)[:, None] * (1 - 2 * (step % 2))
            td.set(("agent", "action"), action)
            data, td = env.step_and_maybe_reset(td)
            records.append(data["next", "adv", "rec"].clone())
        runs.append((attack, records))
    (fused, fused_records), (general, general_records) = runs
    for first, second in zip(fused_records, general_records):
        for field in ("attacked", "action", "node", "cell", "step"):
            assert torch.equal(first[field], second[field]), field
    assert fused.attack_cost == general.attack_cost > 0
    for key, value in general.lcbt.state_dict().items():
        assert torch.equal(value, fused.lcbt.state_dict()[key]), key


def test_lcbt_attack_fused_two_dimensional_batch_equals_the_general_path():
    """A batch of shape [3, 4] takes the fused step (flat inside, the record in the batch shape):
    the same records and trees as the general path."""
    pytest.importorskip("numba")
    from torchrl_lcbt import envs

    runs = []
    for fused in (True, False):
        attack = envs.make_attack("vehicle5d", "lcbt")
        attack.fused = fused
        env = TransformedEnv(envs.make_env("vehicle5d", batch_size=[3, 4], seed=0), attack)
        td, records = env.reset(), []
        generator = torch.Generator().manual_seed(0)
        for _ in range(25):
            td.set("action", torch.rand(3, 4, 5, generator=generator) * 2 - 1)
            data, td = env.step_and_maybe_reset(td)
            records.append(data["next", "attack"].clone())
        runs.append((attack, records))
    (fused, fused_records), (general, general_records) = runs
    assert fused_records[0]["node"].shape == (3, 4)
    assert fused_records[0]["action"].shape == (3, 4, 5)
    for first, second in zip(fused_records, general_records):
        for field in ("attacked", "action", "node", "cell", "step"):
            assert torch.equal(first[field], second[field]), field
    for key, value in general.lcbt.state_dict().items():
        assert torch.equal(value, fused.lcbt.state_dict()[key]), key
