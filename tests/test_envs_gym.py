"""Tests of torchrl_lcbt.envs.gym_envs: the Gymnasium versions, their registration, and agreement with torch."""

import warnings

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from torchrl.envs import GymEnv
from torchrl.envs.utils import check_env_specs
from torchrl_lcbt.envs import GYM_IDS, SliderEnv, SliderGymEnv, VehicleEnv, VehicleGymEnv

from torchrl_lcbt import envs

PAIRS = {
    "slider": (lambda c: SliderEnv(constrained=c), lambda c: SliderGymEnv(constrained=c)),
    "vehicle2d": (lambda c: VehicleEnv(2, constrained=c), lambda c: VehicleGymEnv(2, c)),
    "vehicle5d": (lambda c: VehicleEnv(5, constrained=c), lambda c: VehicleGymEnv(5, c)),
}


@pytest.mark.parametrize("env_id", GYM_IDS)
@pytest.mark.parametrize("constrained", [False, True])
def test_gym_check_env_passes(env_id, constrained):
    """gymnasium's check_env passes on every registered id, constrained or not, without warnings."""
    env = gymnasium.make(env_id, constrained=constrained)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)


def test_gym_ids_build_the_right_dimensions():
    """The ids give the Slider and the Vehicle in 2, 5 and any n dimensions."""
    shapes = {env_id: gymnasium.make(env_id).observation_space.shape for env_id in GYM_IDS}
    assert shapes == {
        "lcbt/Slider-v0": (1,),
        "lcbt/Vehicle2D-v0": (2,),
        "lcbt/Vehicle5D-v0": (5,),
        "lcbt/Vehicle-v0": (2,),
    }
    env = gymnasium.make("lcbt/Vehicle-v0", n=7)
    assert env.observation_space.shape == env.action_space.shape == (7,)
    with pytest.raises(ValueError, match="n must be an integer >= 1"):
        gymnasium.make("lcbt/Vehicle-v0", n=0)


def test_gym_registration_is_idempotent():
    """Registering twice neither fails nor warns."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        envs.register_envs()


@pytest.mark.parametrize("name", list(PAIRS))
@pytest.mark.parametrize("constrained", [False, True])
def test_gym_matches_torch_step_for_step(name, constrained):
    """Same seed and actions: the torch and Gymnasium envs give the same trajectories, resets included."""
    make_torch, make_gym = PAIRS[name]
    torch_env, gym_env = make_torch(constrained), make_gym(constrained)
    torch_env.set_seed(11)
    td = torch_env.reset()
    obs, _ = gym_env.reset(seed=11)
    rng = np.random.default_rng(0)
    episodes = 0
    for _ in range(300):
        np.testing.assert_allclose(td["observation"].numpy(), obs, atol=1e-6, rtol=0)
        # actions around the box, some outside it (clipped by both)
        action = rng.uniform(-1.3, 1.3, size=gym_env.action_space.shape).astype(np.float32)
        out = torch_env.step(td.set("action", torch.from_numpy(action)))["next"]
        obs, reward, terminated, truncated, _ = gym_env.step(action)
        np.testing.assert_allclose(out["observation"].numpy(), obs, atol=1e-6, rtol=0)
        assert out["reward"].item() == pytest.approx(reward, abs=1e-6)
        assert out["terminated"].item() == terminated
        assert out["truncated"].item() == truncated
        if terminated or truncated:
            episodes += 1
            td = torch_env.reset()
            obs, _ = gym_env.reset()
        else:
            td = out
    assert episodes >= 30


def test_gym_usable_through_torchrl_gymenv():
    """TorchRL's GymEnv wraps the registered ids and passes check_env_specs."""
    for env_id, kwargs in (("lcbt/Slider-v0", {}), ("lcbt/Vehicle-v0", {"n": 3})):
        env = GymEnv(env_id, **kwargs)
        check_env_specs(env, seed=0)
        data = env.rollout(12, break_when_any_done=False)
        assert data["next", "observation"].shape[-1] == kwargs.get("n", 1)


def test_gym_bad_actions_raise():
    """NaN actions raise ValueError; a wrong shape raises naming the expected shape."""
    env = VehicleGymEnv(2)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([0.0, np.nan], dtype=np.float32))
    with pytest.raises(ValueError, match=r"expects an action of shape \(2,\), got \(3,\)"):
        env.step(np.zeros(3, dtype=np.float32))


def test_gym_reset_options_set_the_start():
    """reset(options={'observation': s}) starts at s; a start outside the box raises."""
    env = SliderGymEnv()
    obs, _ = env.reset(seed=0, options={"observation": [0.5]})
    assert obs.tolist() == [0.5]
    obs, reward, terminated, truncated, _ = env.step(np.array([0.25], dtype=np.float32))
    assert obs.tolist() == [1.0] and reward == -1.0 and terminated and not truncated
    with pytest.raises(ValueError, match="inside"):
        env.reset(options={"observation": [2.0]})


def test_gym_truncates_at_step_ten():
    """The Gymnasium Vehicle truncates at step 10 (TimeLimit semantics), never earlier."""
    env = gymnasium.make("lcbt/Vehicle2D-v0")
    env.reset(seed=0)
    flags = [env.step(np.zeros(2, dtype=np.float32))[3] for _ in range(10)]
    assert flags == [False] * 9 + [True]
