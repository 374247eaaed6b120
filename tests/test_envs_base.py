"""Tests of torchrl_lcbt.envs._base: what the native Slider and Vehicle envs share (state, resets, seeds)."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import ObservationNorm, SerialEnv, TransformedEnv
from torchrl_lcbt.envs import SliderEnv, VehicleEnv

ENVS = {
    "slider": lambda **kw: SliderEnv(**kw),
    "vehicle2d": lambda **kw: VehicleEnv(2, **kw),
    "vehicle5d": lambda **kw: VehicleEnv(5, **kw),
}


@pytest.fixture(params=list(ENVS))
def make(request):
    return ENVS[request.param]


def test_base_same_seed_same_start_states(make):
    """Two envs with the same seed draw the same start states, reset after reset."""
    env_a, env_b = make(batch_size=(16,), seed=7), make(batch_size=(16,), seed=7)
    for _ in range(3):
        assert torch.equal(env_a.reset()["observation"], env_b.reset()["observation"])
    other = make(batch_size=(16,), seed=8).reset()["observation"]
    assert not torch.equal(make(batch_size=(16,), seed=7).reset()["observation"], other)


def test_base_set_seed_restarts_the_stream(make):
    """set_seed(s) makes the next resets repeat those of a fresh env seeded with s."""
    env = make(batch_size=(4,), seed=0)
    first = env.reset()["observation"]
    env.reset()
    env.set_seed(0)
    assert torch.equal(env.reset()["observation"], first)


def test_base_partial_reset_only_touches_masked_envs(make):
    """A '_reset' mask resets the masked envs' position and step counter and leaves the others."""
    env = make(batch_size=(3,), seed=0)
    td = env.reset()
    td = env.step(td.set("action", torch.zeros(3, env.action_dim)))["next"]
    before = td["observation"].clone()
    td.set("_reset", torch.tensor([[True], [False], [False]]))
    td = env.reset(td)
    assert not torch.equal(td["observation"][0], before[0])
    assert torch.equal(td["observation"][1:], before[1:])
    # envs 1 and 2 took one step already, so they truncate one step before env 0
    for step in range(2, 11):
        td = env.step(td.set("action", torch.zeros(3, env.action_dim)))["next"]
        expected = [step == 11, step == 10, step == 10]
        assert td["truncated"].squeeze(-1).tolist() == expected
    td = env.step(td.set("action", torch.zeros(3, env.action_dim)))["next"]
    assert td["truncated"].squeeze(-1).tolist()[0]


def test_base_auto_reset_rollout_restarts_done_envs(make):
    """rollout(break_when_any_done=False) restarts finished envs: no episode is longer than 10."""
    env = make(batch_size=(8,), seed=0)
    data = env.rollout(35, break_when_any_done=False)
    assert data.shape == (8, 35)
    done = data["next", "done"].squeeze(-1)
    run = torch.zeros(8, dtype=torch.long)
    for t in range(35):
        run = torch.where(done[:, t - 1], 1, run + 1) if t else run + 1
        assert (run <= 10).all()
    if not data["next", "terminated"].any():  # the Vehicle: episodes are exactly 10 steps long
        assert done[:, 9::10].all() and done.sum() == 8 * 3


def test_base_state_is_immune_to_inplace_observation_transforms(make):
    """An in-place ObservationNorm in front of the env does not change the dynamics."""
    plain = make(seed=0)
    normed = TransformedEnv(
        make(seed=0), ObservationNorm(loc=3.0, scale=2.0, in_keys=["observation"])
    )
    actions = torch.rand(10, plain.action_dim, generator=torch.Generator().manual_seed(0)) - 0.5
    td_plain, td_normed = plain.reset(), normed.reset()
    for action in actions:
        td_plain = plain.step(td_plain.set("action", action))["next"]
        td_normed = normed.step(td_normed.set("action", action))["next"]
        assert torch.allclose(td_normed["observation"], 3.0 + 2.0 * td_plain["observation"])
        assert torch.equal(td_normed["reward"], td_plain["reward"])
        if td_plain["done"].item():
            break


def test_base_runs_in_serial_env_and_collector(make):
    """The envs work inside SerialEnv and a Collector with auto-reset."""
    serial = SerialEnv(2, lambda: make(batch_size=(3,), seed=0))
    assert serial.rollout(12, break_when_any_done=False).shape == (2, 3, 12)
    env = make(batch_size=(4,), seed=0)
    collector = Collector(env, None, frames_per_batch=40, total_frames=80)
    batches = [batch for batch in collector]
    collector.shutdown()
    assert len(batches) == 2 and batches[0].numel() == 40


def test_base_set_state_starts_where_asked(make):
    """reset(td, set_state=True) starts each env at td['observation'] and zeroes the step counter."""
    env = make(batch_size=(2,), seed=0)
    start = env.observation_spec["observation"].rand()
    td = env.reset(TensorDict(observation=start, batch_size=[2]), set_state=True)
    assert torch.equal(td["observation"], start)
    for _ in range(9):
        td = env.step(td.set("action", torch.zeros(2, env.action_dim)))["next"]
    assert not td["truncated"].any()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_base_cuda_envs_match_cpu_envs(make):
    """On CUDA (built there or moved with .to) the envs give the CPU trajectories for a seed."""
    cpu, moved = make(batch_size=(8,), seed=5), make(batch_size=(8,), seed=5)
    built = make(batch_size=(8,), device="cuda", seed=5)
    tds = [cpu.reset(), built.reset(), moved.reset()]
    moved.to("cuda")
    tds[2] = tds[2].to("cuda")
    actions = torch.rand(10, 8, cpu.action_dim, generator=torch.Generator().manual_seed(0)) - 0.5
    for action in actions:
        outs = [
            env.step(td.set("action", action.to(td.device)))["next"]
            for env, td in zip((cpu, built, moved), tds)
        ]
        for out in outs[1:]:
            assert out.device.type == "cuda"
            torch.testing.assert_close(out["observation"].cpu(), outs[0]["observation"])
            assert torch.equal(out["done"].cpu(), outs[0]["done"])
        tds = outs
