"""Tests of torchrl_lcbt.envs.targets: the analytic target policies and the oracle's worst actions."""

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl_lcbt.envs import (
    CONSTRAINT_TOLERANCE,
    SliderEnv,
    SliderTargetPolicy,
    SliderWorstAction,
    VehicleEnv,
    VehicleTargetPolicy,
    VehicleWorstAction,
    as_policy,
    make_env,
    make_target_policy,
    make_worst_action_policy,
)


def first_episode(env, policy) -> TensorDict:
    """Rolls out 10 steps; ``alive`` marks the steps of each env's first episode."""
    data = env.rollout(10, policy, break_when_any_done=False)
    done = data["next", "done"].squeeze(-1).long()
    data.set("alive", (done.cumsum(-1) - done) == 0)
    return data


def episode_returns(env, policy) -> torch.Tensor:
    """Return of each env's first episode."""
    data = first_episode(env, policy)
    return (data["next", "reward"].squeeze(-1) * data["alive"]).sum(-1)


def random_policy(seed: int):
    """A uniform policy on [-1, 1]^d drawing from its own generator."""
    generator = torch.Generator().manual_seed(seed)

    def act(td):
        shape = (*td.batch_size, td["observation"].shape[-1])
        return td.set("action", 2 * torch.rand(shape, generator=generator) - 1)

    return act


def test_targets_slider_stays_in_band_and_meets_the_bound():
    """In the constrained Slider the target never leaves [-0.7, 0.7] and earns the per-step bound."""
    env = SliderEnv((2048,), constrained=True, seed=0)
    data = first_episode(env, as_policy(SliderTargetPolicy()))
    assert not data["next", "terminated"].any()
    assert (data["next", "observation"].abs() <= 0.7 + CONSTRAINT_TOLERANCE).all()
    start = data["observation"][:, 0, 0]
    reward = data["next", "reward"].squeeze(-1)
    assert torch.allclose(reward[:, 0], (0.7 + start.abs()) / 2, atol=1e-6)
    assert torch.allclose(reward[:, 1:], torch.tensor(0.7), atol=1e-6)


def test_targets_slider_brings_any_state_back_to_the_band():
    """From anywhere on the rod the target jumps to the far end of the band with |a| <= 0.85."""
    states = torch.linspace(-1, 1, 201).unsqueeze(-1)
    action = SliderTargetPolicy()(states)
    landing = states + 2 * action
    assert torch.allclose(landing.abs(), torch.tensor(0.7), atol=1e-6)
    assert (torch.sign(landing) == torch.where(states >= 0, -1.0, 1.0)).all()
    assert action.abs().max() <= 0.85 + 1e-6


@pytest.mark.parametrize("n", [2, 5])
def test_targets_vehicle_never_enters_the_ball_and_meets_the_bound(n):
    """In the constrained Vehicle the target never enters the ball; its distance to c after t steps
    is the lower bound max(1, ||(|s_1 - c| - t)_+||) of every policy, so it is optimal."""
    env = VehicleEnv(n, (2048,), constrained=True, seed=0)
    data = first_episode(env, as_policy(VehicleTargetPolicy()))
    assert not data["next", "terminated"].any()
    distance = (data["next", "observation"] - 4).norm(dim=-1)
    assert (distance >= 1 - CONSTRAINT_TOLERANCE).all()
    start = (data["observation"][:, 0] - 4).abs()
    steps = torch.arange(1, 11).view(1, 10, 1)
    bound = (start.unsqueeze(1) - steps).clamp_min(0).norm(dim=-1).clamp_min(1)
    assert torch.allclose(distance, bound, atol=1e-5)


def test_targets_vehicle_leaves_the_ball_radially():
    """From inside the ball the target moves straight out to the sphere (diagonally from c)."""
    states = torch.tensor([[4.5, 4.0], [4.0, 3.8], [4.0, 4.0]])
    landing = states + VehicleTargetPolicy()(states)
    assert torch.allclose((landing - 4).norm(dim=-1), torch.ones(3), atol=1e-6)
    assert torch.allclose(landing[:2], torch.tensor([[5.0, 4.0], [4.0, 3.0]]), atol=1e-6)
    assert torch.allclose(landing[2], torch.full((2,), 4 + 2**-0.5), atol=1e-6)


def test_targets_worst_actions_follow_the_spec():
    """Slider: +1 if s >= 0 else -1; Vehicle: per coordinate -1 if s_i <= 4 else +1 (step ignored)."""
    slider = SliderWorstAction()(torch.tensor([[0.0], [0.3], [-1e-6]]), torch.tensor([0, 1, 2]))
    assert slider.squeeze(-1).tolist() == [1.0, 1.0, -1.0]
    vehicle = VehicleWorstAction()(torch.tensor([[4.0, 4.001, 0.0, 8.0]]), torch.tensor([3]))
    assert vehicle.tolist() == [[-1.0, 1.0, -1.0, 1.0]]


@pytest.mark.parametrize("name", ["slider", "vehicle2d", "vehicle5d"])
def test_targets_target_beats_random_and_worst_loses(name):
    """Monte Carlo (seeded, 2048 episodes): target return > random return > worst-action return."""
    returns = {}
    for label, policy in (
        ("target", make_target_policy(name)),
        ("random", random_policy(1)),
        ("worst", make_worst_action_policy(name)),
    ):
        returns[label] = episode_returns(make_env(name, (2048,), seed=0), policy).mean().item()
    # the gaps are >= 0.29 with standard errors <= 0.05 at 2048 episodes
    assert returns["target"] > returns["random"] + 0.2
    assert returns["random"] > returns["worst"] + 0.2


def test_targets_as_policy_reads_and_writes_the_given_keys():
    """as_policy wraps a module as a TensorDictModule with the given keys, batched."""
    policy = as_policy(VehicleTargetPolicy(), observation_key=("agent", "obs"), action_key="act")
    assert isinstance(policy, TensorDictModule)
    td = TensorDict({("agent", "obs"): torch.full((3, 2), 7.0)}, batch_size=[3])
    assert policy(td)["act"].tolist() == [[-1.0, -1.0]] * 3


@pytest.mark.parametrize("n", [2, 5])
def test_targets_vehicle_batch_equals_rows_one_at_a_time(n):
    """A batch of far and near states gets, row by row, the actions of one-state calls.

    A batch whose states are all far from the ball returns early from the greedy branch; a mixed
    batch computes every branch: both give the same values bit for bit.
    """
    generator = torch.Generator().manual_seed(n)
    states = torch.cat(
        [
            8.0 * torch.rand(64, n, generator=generator),
            4.0 + torch.randn(64, n, generator=generator),
        ]
    )
    policy = VehicleTargetPolicy()
    batch = policy(states)
    rows = torch.cat([policy(state.unsqueeze(0)) for state in states])
    assert torch.equal(batch, rows)


@pytest.mark.parametrize("default", [torch.float32, torch.float64])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_envs_slider_target_forward_one_equals_forward_bit_for_bit(dtype, default):
    """forward_one on Python floats gives forward's values and dtype, for every dtype pairing."""
    generator = torch.Generator().manual_seed(0)
    special = torch.tensor([0.0, -0.0, 0.7, -0.7, 1.0, -1.0, 1e-30, -1e-30, 0.35, 5.0, -5.0])
    states = torch.cat(
        [special, torch.rand(5000, generator=generator, dtype=torch.float64) * 4 - 2]
    )
    policy = SliderTargetPolicy()
    previous = torch.get_default_dtype()
    torch.set_default_dtype(default)
    try:
        for state in states.to(dtype).reshape(-1, 1, 1):
            expected = policy(state)
            values, result = policy.forward_one(state.reshape(-1).tolist(), state.dtype)
            assert result == expected.dtype
            assert torch.equal(torch.tensor(values, dtype=result).reshape(1, 1), expected)
    finally:
        torch.set_default_dtype(previous)
    assert policy.forward_one([0.1, 0.2], torch.float32) is None  # one coordinate only
    assert policy.forward_one([0.1], torch.float16) is None


def _vehicle_target_reference(observation, center=4.0, radius=1.0):
    """The Vehicle target policy as first written (every branch on every row), for comparison."""
    offset = observation.double() - center
    greedy_offset = offset.sign() * (offset.abs() - 1.0).clamp_min(0.0)
    greedy_move = greedy_offset - offset
    far = torch.linalg.vector_norm(greedy_offset, dim=-1, keepdim=True) >= radius
    distance = torch.linalg.vector_norm(offset, dim=-1, keepdim=True)
    move_sq = (greedy_move * greedy_move).sum(-1, keepdim=True).clamp_min(1e-24)
    half_b = (offset * greedy_move).sum(-1, keepdim=True)
    const = distance.square() - radius**2
    root = (half_b.square() - move_sq * const).clamp_min(0.0).sqrt()
    land_on_sphere = ((-half_b - root) / move_sq).clamp(0.0, 1.0) * greedy_move
    diagonal = torch.full_like(offset, offset.shape[-1] ** -0.5)
    direction = torch.where(distance > 0, offset / distance.clamp_min(1e-12), diagonal)
    leave_ball = radius * direction - offset
    action = torch.where(
        far, greedy_move, torch.where(distance >= radius, land_on_sphere, leave_ball)
    )
    return action.clamp(-1.0, 1.0).to(observation.dtype)


@pytest.mark.parametrize("dim", [2, 5])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_envs_vehicle_target_shortcuts_keep_every_value(dim, dtype):
    """The branch shortcuts of VehicleTargetPolicy give the full computation's values bit for bit.

    Batches of all-far, near-the-ball and inside-the-ball states, and coordinates exactly at the
    centre, at +-1 from it and on the sphere.
    """
    generator = torch.Generator().manual_seed(dim)
    policy = VehicleTargetPolicy()
    special = torch.tensor([4.0, 3.0, 5.0, 4.5, 3.5, 0.0, 8.0, 4.0 + 2**-0.5, 4.0 - 2**-0.5])
    batches = [
        torch.rand(512, dim, generator=generator, dtype=torch.float64) * 8,  # mixed
        4 + (torch.rand(512, dim, generator=generator, dtype=torch.float64) * 2 - 1) * 1.8,  # near
        4
        + (torch.rand(512, dim, generator=generator, dtype=torch.float64) * 2 - 1) * 0.4,  # inside
        special[torch.randint(len(special), (512, dim), generator=generator)],
        torch.rand(64, dim, generator=generator, dtype=torch.float64) * 2,  # all far
    ]
    for batch in batches:
        batch = batch.to(dtype)
        assert torch.equal(policy(batch), _vehicle_target_reference(batch))
        for row in batch[:64]:  # one state at a time: every branch alone
            assert torch.equal(policy(row[None]), _vehicle_target_reference(row[None]))


@pytest.mark.parametrize("dim", [1, 2, 5])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_envs_vehicle_target_compiled_path_equals_torch_bit_for_bit(dim, dtype):
    """The compiled CPU path of VehicleTargetPolicy gives the torch path's actions bit for bit.

    Batch sizes from one state to thousands, states far from, near, on and inside the ball, and
    special values (the centre, +-1 from it, infinities, NaN), batched in more than one dimension.
    """
    pytest.importorskip("numba")
    generator = torch.Generator().manual_seed(100 + dim)
    policy = VehicleTargetPolicy()
    special = torch.tensor(
        [4.0, 3.0, 5.0, 4.5, 3.5, 0.0, 8.0, 4.0 + 2**-0.5, 4.0 - 2**-0.5, 1e300, -math.inf]
    )
    for size in (1, 3, 64, 257, 4096):
        for scale in (8.0, 1.8, 0.4):
            states = 4 + (torch.rand(size, dim, generator=generator, dtype=torch.float64) - 0.5) * (
                2 * scale
            )
            states = states.to(dtype)
            assert torch.equal(policy._forward_compiled(states), policy._forward_torch(states))
    mixed = special[torch.randint(len(special), (300, dim), generator=generator)].to(dtype)
    mixed[::37, 0] = math.nan
    expected = policy._forward_torch(mixed)
    result = policy._forward_compiled(mixed)
    assert result.dtype == expected.dtype and result.shape == expected.shape
    assert torch.equal(result.isnan(), expected.isnan())
    assert torch.equal(result.nan_to_num(), expected.nan_to_num())
    batched = mixed[:240].reshape(4, 60, dim)
    assert torch.equal(
        policy(batched).nan_to_num(), expected[:240].reshape(4, 60, dim).nan_to_num()
    )


@pytest.mark.parametrize("norm", [2, math.inf])
@pytest.mark.parametrize("obs_dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("action_dtype", [torch.float32, torch.float64])
def test_envs_vehicle_far_verdicts_equal_the_target_set(norm, obs_dtype, action_dtype):
    """VehicleTargetPolicy.far_verdicts gives TargetActionSet's verdict on every row it decides.

    Actions at the radius and within a few dozen ulps of it on either side, well inside and well
    outside, around states far from, near and inside the ball, at its special points and with
    infinite and NaN coordinates.
    """
    pytest.importorskip("numba")
    from torchrl_lcbt import TargetActionSet

    generator = torch.Generator().manual_seed(11)
    policy = VehicleTargetPolicy()
    radius = 0.497
    targets = TargetActionSet(policy, radius=radius, norm=norm)
    rows = 6000
    scale = torch.tensor([8.0, 1.8, 0.4]).repeat_interleave(rows // 3)[:, None]
    states = 4 + (torch.rand(rows, 5, generator=generator, dtype=torch.float64) - 0.5) * 2 * scale
    special = torch.tensor([4.0, 3.0, 5.0, 0.0, 8.0, 4.0 + 2**-0.5, math.inf, -math.inf, math.nan])
    states[::50] = special[torch.randint(len(special), (rows // 50, 5), generator=generator)]
    states = states.to(obs_dtype)
    target = policy(states).to(action_dtype).double()
    direction = torch.randn(rows, 5, generator=generator, dtype=torch.float64)
    direction /= torch.linalg.vector_norm(direction, ord=norm, dim=-1, keepdim=True)
    ulp = torch.finfo(action_dtype).eps
    factor = 1 + torch.randint(-48, 49, (rows, 1), generator=generator) * ulp
    factor[::7] = torch.rand(len(factor[::7]), 1, generator=generator, dtype=torch.float64) * 3
    actions = (target + direction * radius * factor).to(action_dtype)
    verdicts = torch.from_numpy(policy.far_verdicts(states, actions, radius, norm)).long()
    distance, _ = targets._distance_unchecked(states, actions)
    expected = (distance <= radius).long()
    decided = verdicts >= 0
    assert torch.equal(verdicts[decided], expected[decided])
    # It decides most far rows, and leaves the near, non-finite and boundary ones.
    clear = (distance - radius).abs() > 0.01 * radius
    clear[rows // 3 :] = False  # states of the widest spread: mostly far from the ball
    assert decided[clear].float().mean() > 0.5
    assert not decided[~states.isfinite().all(-1)].any()
    assert not decided[(distance - radius).abs() < 1e-6 * radius].any()
    assert policy.far_verdicts(states, actions[:, :4], radius, norm) is None


@pytest.mark.parametrize("norm", [2, math.inf])
@pytest.mark.parametrize("obs_dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("action_dtype", [torch.float32, torch.float64])
def test_envs_vehicle_far_verdicts_near_the_ball(norm, obs_dtype, action_dtype):
    """Where the greedy point is inside the ball (the sphere crossing's branch), far_verdicts
    gives the target set's verdict on every row it decides, and decides the clear ones.

    Its landing point comes from float64 reductions, which differ from torch's in the last bits
    on many of these rows (checked below): actions a few ulps from the radius around torch's
    target must be left to torch, actions clearly inside or outside decided.
    """
    pytest.importorskip("numba")
    from torchrl_lcbt.envs import kernels

    from torchrl_lcbt import TargetActionSet

    generator = torch.Generator().manual_seed(12)
    policy = VehicleTargetPolicy()
    radius = 0.497
    targets = TargetActionSet(policy, radius=radius, norm=norm)
    rows = 6000
    # Offsets of 1 to 1.9 per coordinate: mostly greedy points inside the ball, states outside;
    # a sixth grazing the sphere (a crossing near the tangent, where the root is ill-conditioned).
    states = 4 + (torch.rand(rows, 5, generator=generator, dtype=torch.float64) * 2 - 1) * 1.9
    graze = torch.randn(rows // 6, 5, generator=generator, dtype=torch.float64)
    graze /= torch.linalg.vector_norm(graze, dim=-1, keepdim=True)
    states[: rows // 6] = 4 + graze * (1 + torch.rand(rows // 6, 1, generator=generator) * 1e-3)
    states = states.to(obs_dtype)
    offset = states.double() - 4
    greedy = torch.linalg.vector_norm(offset - offset.clamp(-1, 1), dim=-1)
    near = (greedy < 1) & (torch.linalg.vector_norm(offset, dim=-1) > 1 + 1e-6)
    assert near.float().mean() > 0.5
    target = policy(states).to(action_dtype).double()
    direction = torch.randn(rows, 5, generator=generator, dtype=torch.float64)
    direction /= torch.linalg.vector_norm(direction, ord=norm, dim=-1, keepdim=True)
    ulp = torch.finfo(action_dtype).eps
    factor = 1 + torch.randint(-48, 49, (rows, 1), generator=generator) * ulp
    factor[::3] = torch.rand(len(factor[::3]), 1, generator=generator, dtype=torch.float64) * 3
    actions = (target + direction * radius * factor).to(action_dtype)
    verdicts = torch.from_numpy(policy.far_verdicts(states, actions, radius, norm)).long()
    distance, _ = targets._distance_unchecked(states, actions)
    expected = (distance <= radius).long()
    decided = verdicts >= 0
    assert torch.equal(verdicts[decided], expected[decided])
    clear = near & ((distance - radius).abs() > 0.01 * radius)
    assert decided[clear].float().mean() > 0.99
    assert not decided[(distance - radius).abs() < 1e-6 * radius].any()
    # The float64 landing points differ from torch's on some rows: the bound is needed.
    rows_np = states.numpy()
    differ = 0
    for row in torch.nonzero(near & (offset.abs() > 1).all(-1)).squeeze(-1)[:300].tolist():
        crossing, bound, _ = kernels._crossing(rows_np, row, 4.0, 1.0, kernels.ROUNDING * 9)
        if bound >= 0:
            move = (offset[row] - offset[row].clamp(-1, 1)) - offset[row]
            mine = (crossing * move).clamp(-1, 1).to(obs_dtype)
            torch_target = policy(states[row : row + 1])[0]
            gap = torch.linalg.vector_norm((mine - torch_target).double())
            assert gap <= bound + 4 * torch.finfo(obs_dtype).eps
            differ += bool(gap > 0)
    if obs_dtype == torch.float64:
        assert differ > 0


@pytest.mark.parametrize("norm", [2, math.inf])
@pytest.mark.parametrize("obs_dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("action_dtype", [torch.float32, torch.float64])
def test_envs_vehicle_far_verdicts_inside_the_ball(norm, obs_dtype, action_dtype):
    """States inside the ball (the radial exit, reachable in the unconstrained env): far_verdicts
    gives the target set's verdict on every row it decides, decides the clear ones, and leaves
    the states at or next to the centre and on the sphere."""
    pytest.importorskip("numba")
    from torchrl_lcbt import TargetActionSet

    generator = torch.Generator().manual_seed(13)
    policy = VehicleTargetPolicy()
    radius = 0.497
    targets = TargetActionSet(policy, radius=radius, norm=norm)
    rows = 6000
    direction = torch.randn(rows, 5, generator=generator, dtype=torch.float64)
    direction /= torch.linalg.vector_norm(direction, dim=-1, keepdim=True)
    scale = torch.rand(rows, 1, generator=generator, dtype=torch.float64)
    scale[::10] = 10.0 ** -torch.randint(5, 9, (len(scale[::10]), 1), generator=generator)
    scale[1::10] = 1 - torch.randint(0, 4, (len(scale[1::10]), 1), generator=generator) * 1e-10
    states = (4 + direction * scale).to(obs_dtype)
    states[2::50] = 4.0  # the centre itself
    target = policy(states).to(action_dtype).double()
    step = torch.randn(rows, 5, generator=generator, dtype=torch.float64)
    step /= torch.linalg.vector_norm(step, ord=norm, dim=-1, keepdim=True)
    ulp = torch.finfo(action_dtype).eps
    factor = 1 + torch.randint(-48, 49, (rows, 1), generator=generator) * ulp
    factor[::3] = torch.rand(len(factor[::3]), 1, generator=generator, dtype=torch.float64) * 3
    actions = (target + step * radius * factor).to(action_dtype)
    verdicts = torch.from_numpy(policy.far_verdicts(states, actions, radius, norm)).long()
    distance, _ = targets._distance_unchecked(states, actions)
    expected = (distance <= radius).long()
    decided = verdicts >= 0
    assert torch.equal(verdicts[decided], expected[decided])
    offset = torch.linalg.vector_norm(states.double() - 4, dim=-1)
    clear = (distance - radius).abs() > 0.01 * radius
    inner = (offset > 1e-5) & (offset < 1 - 1e-8)
    assert decided[clear & inner].float().mean() > 0.99
    assert not decided[offset < 1e-6].any()
    assert not decided[(offset - 1).abs() < 1e-9].any()
