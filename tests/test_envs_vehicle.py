"""Tests of torchrl_lcbt.envs.vehicle: the Vehicle in [0, 8]^n (Envs 2 and 3) as a native batched TorchRL env."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs
from torchrl_lcbt.envs import VehicleEnv, sample_vehicle_start


def start_at(env: VehicleEnv, position: list[float]) -> TensorDict:
    """Resets a single vehicle at ``position``."""
    return env.reset(TensorDict(observation=torch.tensor(position)), set_state=True)


def take(env: VehicleEnv, td: TensorDict, action: list[float]) -> TensorDict:
    """Takes one step with ``action`` and returns the ``"next"`` tensordict."""
    return env.step(td.set("action", torch.tensor(action)))["next"]


def test_vehicle_step_adds_the_action():
    """s' = s + a and the reward is (5 - ||s' - c||) / 5, on hand-computed steps."""
    env = VehicleEnv(2, seed=0)
    out = take(
        env, start_at(env, [1.0, 2.0]), [0.5, -1.0]
    )  # s' = (1.5, 1), ||s' - c|| = sqrt(15.25)
    assert out["observation"].tolist() == [1.5, 1.0]
    assert out["reward"].item() == pytest.approx((5 - math.sqrt(15.25)) / 5, abs=1e-6)
    out = take(env, start_at(env, [4.0, 6.0]), [0.0, -1.0])  # s' = (4, 5): distance 1
    assert out["reward"].item() == pytest.approx(0.8)
    out = take(env, start_at(env, [4.5, 4.0]), [-0.5, 0.0])  # the centre itself: reward 1
    assert out["reward"].item() == pytest.approx(1.0)


def test_vehicle_clips_at_the_walls():
    """Positions are clipped to [0, 8]^n: a vehicle pushed into a corner stays there."""
    env = VehicleEnv(2, seed=0)
    out = take(env, start_at(env, [7.5, 0.5]), [1.0, -1.0])
    assert out["observation"].tolist() == [8.0, 0.0]
    assert out["reward"].item() == pytest.approx((5 - math.sqrt(32)) / 5, abs=1e-6)
    out = take(env, out, [1.0, -1.0])
    assert out["observation"].tolist() == [8.0, 0.0]


def test_vehicle_clips_actions_outside_the_box():
    """An action outside [-1, 1]^n acts as its clipped value (no error)."""
    env = VehicleEnv(2, seed=0)
    out = take(env, start_at(env, [4.0, 2.0]), [3.0, -0.25])
    assert out["observation"].tolist() == [5.0, 1.75]


def test_vehicle_truncates_at_step_ten_and_never_terminates():
    """The unconstrained Vehicle never terminates early, even inside the ball; it truncates at 10."""
    env = VehicleEnv(3, seed=0)
    td = start_at(env, [4.0, 4.0, 6.0])
    for step in range(1, 11):
        td = take(env, td, [0.0, 0.0, -1.0 if step <= 2 else 0.0])  # reaches the centre
        assert not td["terminated"].item()
        assert td["truncated"].item() == (step == 10)
    assert td["reward"].item() == pytest.approx(1.0)


def test_vehicle_constrained_terminates_inside_the_ball():
    """Constrained: ending inside the unit ball gives -1 and terminates; the sphere itself is allowed."""
    env = VehicleEnv(2, constrained=True, seed=0)
    out = take(env, start_at(env, [4.0, 5.5]), [0.0, -1.0])  # distance 0.5
    assert out["terminated"].item() and out["reward"].item() == -1.0
    out = take(env, start_at(env, [4.0, 5.5]), [0.0, -0.5])  # distance 1: on the sphere
    assert not out["terminated"].item()
    assert out["reward"].item() == pytest.approx(0.8)


@pytest.mark.parametrize("n", [1, 2, 5])
def test_vehicle_start_states_outside_the_ball(n):
    """Start states lie in [0, 8]^n at distance > 1 from c, uniformly (coordinate means ~ 4)."""
    starts = sample_vehicle_start((20000,), n, torch.Generator().manual_seed(0))
    assert starts.shape == (20000, n)
    assert starts.min() >= 0 and starts.max() <= 8
    assert ((starts - 4).norm(dim=-1) > 1).all()
    assert torch.allclose(starts.mean(0), torch.full((n,), 4.0), atol=0.06)
    # uniform on the box minus the ball: the fraction in the shell 1 < d < 2 matches its volume
    ball = math.pi ** (n / 2) / math.gamma(n / 2 + 1)
    shell = ball * (2**n - 1) / (8**n - ball)
    fraction = ((starts - 4).norm(dim=-1) < 2).double().mean().item()
    assert fraction == pytest.approx(shell, abs=0.01)


def test_vehicle_rejection_sampling_is_vectorised_and_seeded():
    """The sampler is deterministic for a seed and handles any batch shape."""
    first = sample_vehicle_start((3, 4), 2, torch.Generator().manual_seed(1))
    again = sample_vehicle_start((3, 4), 2, torch.Generator().manual_seed(1))
    assert first.shape == (3, 4, 2) and torch.equal(first, again)


@pytest.mark.parametrize("n", [0, -1, 2.5, True, "2"])
def test_vehicle_bad_dimension_raises(n):
    """n must be an integer >= 1; anything else raises ValueError naming n."""
    with pytest.raises(ValueError, match="dimension n must be an integer >= 1"):
        VehicleEnv(n)


@pytest.mark.parametrize("n", [1, 2, 5])
@pytest.mark.parametrize("constrained", [False, True])
def test_vehicle_check_env_specs(n, constrained):
    """TorchRL's check_env_specs passes for several dimensions and batch shapes."""
    check_env_specs(VehicleEnv(n, (3,), constrained=constrained, seed=0), seed=0)
    check_env_specs(VehicleEnv(n, (), constrained=constrained, seed=0), seed=0)


def test_vehicle_bad_actions_raise():
    """NaN actions raise ValueError; a wrong action shape raises naming the expected shape."""
    env = VehicleEnv(5, (2,), seed=0)
    td = env.reset()
    action = torch.zeros(2, 5)
    action[1, 3] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        env.step(td.clone().set("action", action))
    with pytest.raises(ValueError, match=r"expects an action of shape \(2, 5\).*got \(2, 2\)"):
        env.step(td.clone().set("action", torch.zeros(2, 2)))
