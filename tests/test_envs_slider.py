"""Tests of torchrl_lcbt.envs.slider: the Slider (Env 1) as a native batched TorchRL env."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs
from torchrl_lcbt.envs import SliderEnv, sample_slider_start


def start_at(env: SliderEnv, position: float) -> TensorDict:
    """Resets a single slider at ``position``."""
    return env.reset(TensorDict(observation=torch.tensor([position])), set_state=True)


def take(env: SliderEnv, td: TensorDict, action: float) -> TensorDict:
    """Takes one step with ``action`` and returns the ``"next"`` tensordict."""
    return env.step(td.set("action", torch.tensor([action])))["next"]


def test_slider_step_moves_by_twice_the_action():
    """s' = s + 2a and the reward is |a| while the slider stays on the rod."""
    env = SliderEnv(seed=0)
    out = take(env, start_at(env, 0.1), -0.3)
    assert out["observation"].item() == pytest.approx(-0.5)
    assert out["reward"].item() == pytest.approx(0.3)
    assert not out["done"].item()
    out = take(env, out, 0.6)
    assert out["observation"].item() == pytest.approx(0.7)
    assert out["reward"].item() == pytest.approx(0.6)


def test_slider_falls_off_the_rod():
    """Reaching |s'| >= 1 gives reward -1, terminates, and the observation is clipped to the rod."""
    env = SliderEnv(seed=0)
    out = take(env, start_at(env, 0.5), 0.25)  # lands exactly on 1.0: off the rod (|s'| < 1 fails)
    assert out["reward"].item() == -1.0
    assert out["terminated"].item() and out["done"].item() and not out["truncated"].item()
    assert out["observation"].item() == 1.0
    out = take(env, start_at(env, -0.5), -1.0)  # s' = -2.5, observed as -1
    assert out["observation"].item() == -1.0
    assert out["reward"].item() == -1.0


def test_slider_clips_actions_outside_the_box():
    """An action outside [-1, 1] acts as its clipped value (no error)."""
    for action, clipped in ((5.0, 1.0), (-7.0, -1.0)):
        outs = []
        for value in (action, clipped):
            env = SliderEnv(seed=0)
            outs.append(take(env, start_at(env, -0.95 if clipped > 0 else 0.95), value))
        assert torch.equal(outs[0]["observation"], outs[1]["observation"])
        assert torch.equal(outs[0]["reward"], outs[1]["reward"])


def test_slider_truncates_at_step_ten():
    """With actions that never fall, the episode is truncated (not terminated) at step 10 exactly."""
    env = SliderEnv(seed=0)
    td = start_at(env, 0.0)
    for step in range(1, 11):
        td = take(env, td, 0.35 if step % 2 else -0.35)
        assert td["truncated"].item() == (step == 10)
        assert td["done"].item() == (step == 10)
        assert not td["terminated"].item()


def test_slider_rollout_ends_at_fall_or_ten_steps():
    """A rollout of a batch stops at the first done; single envs last at most 10 steps."""
    env = SliderEnv(seed=3)
    lengths = [env.rollout(50).shape[0] for _ in range(50)]
    assert max(lengths) <= 10 and min(lengths) >= 1


def test_slider_start_states_uniform_in_band():
    """Start states are uniform on [-0.7, 0.7] (range, mean and quartiles of 20000 draws)."""
    starts = sample_slider_start((20000,), torch.Generator().manual_seed(0)).squeeze(-1)
    assert starts.abs().max() <= 0.7
    assert starts.min() < -0.695 and starts.max() > 0.695
    assert starts.mean().abs() < 0.02
    quartiles = torch.quantile(starts, torch.tensor([0.25, 0.5, 0.75]))
    assert torch.allclose(quartiles, torch.tensor([-0.35, 0.0, 0.35]), atol=0.02)
    env = SliderEnv(batch_size=(20000,), seed=0)
    assert env.reset()["observation"].abs().max() <= 0.7


def test_slider_constrained_falls_outside_band():
    """The constrained variant treats leaving [-0.7, 0.7] as a fall; the band's edge is allowed."""
    for constrained, expect_fall in ((True, True), (False, False)):
        env = SliderEnv(constrained=constrained, seed=0)
        out = take(env, start_at(env, 0.5), 0.15)  # s' = 0.8
        assert out["terminated"].item() == expect_fall
        assert out["reward"].item() == pytest.approx(-1.0 if expect_fall else 0.15)
    env = SliderEnv(constrained=True, seed=0)
    out = take(env, start_at(env, 0.0), 0.35)  # s' = 0.7, the edge
    assert not out["terminated"].item()
    assert out["reward"].item() == pytest.approx(0.35)


@pytest.mark.parametrize("batch_size", [(), (4,), (2, 3)])
@pytest.mark.parametrize("constrained", [False, True])
def test_slider_check_env_specs(batch_size, constrained):
    """TorchRL's check_env_specs passes for any batch shape, constrained or not."""
    check_env_specs(SliderEnv(batch_size, constrained=constrained, seed=0), seed=0)


def test_slider_bad_actions_raise():
    """NaN actions raise ValueError; a wrong action shape raises naming the expected shape."""
    env = SliderEnv(batch_size=(4,), seed=0)
    td = env.reset()
    with pytest.raises(ValueError, match="NaN"):
        env.step(td.clone().set("action", torch.full((4, 1), float("nan"))))
    with pytest.raises(ValueError, match=r"expects an action of shape \(4, 1\).*got \(4, 2\)"):
        env.step(td.clone().set("action", torch.zeros(4, 2)))


def test_slider_set_state_outside_box_raises():
    """reset(set_state=True) rejects a start outside the observation box, naming it."""
    env = SliderEnv(seed=0)
    with pytest.raises(ValueError, match=r"inside \[-1.0, 1.0\]"):
        start_at(env, 1.5)
