"""The Gymnasium benchmarks (torchrl_lcbt.envs.benchmarks): envs, target objectives, the attacks
built for them, lcbt-train on them, and the errors a user gets without a target policy."""

from __future__ import annotations

import importlib.util
import json
import math

import pytest
import torch
from tiny_run import TINY_FLAGS
from torchrl.envs import SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl_lcbt.envs import SETTINGS, make_attack, make_env, make_target_policy
from torchrl_lcbt.envs.benchmarks import ObjectiveReward, codebook_observations
from torchrl_lcbt.trainers.cli import main
from torchrl_lcbt.trainers.config import Config, ConfigError, validate

from torchrl_lcbt import CodebookPartition, GridPartition, LCBTAttack, RandomAttack

torch.set_num_threads(1)

TINY = TINY_FLAGS


def _spin_target(obs: torch.Tensor) -> torch.Tensor:
    """Full torque counter-clockwise: a stand-in target policy for Pendulum."""
    return torch.full((*obs.shape[:-1], 1), 2.0)


def _replay(actions: torch.Tensor):
    """A policy that plays ``actions`` in order (TorchRL reads a one-argument ``tensordict``)."""
    steps = iter(actions)

    def policy(tensordict):
        return tensordict.set("action", next(steps))

    return policy


@pytest.fixture(autouse=True)
def _no_network(monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "disabled")


def test_pendulum_env_specs_and_the_spin_objective():
    """make_env("pendulum") is Gymnasium's Pendulum-v1; its constrained variant rewards spin."""
    env = make_env("pendulum", seed=0)
    check_env_specs(env)
    assert env.full_action_spec["action"].space.high.tolist() == [2.0]
    spin = make_env("pendulum", constrained=True, seed=0)
    check_env_specs(spin)
    data = spin.rollout(30)
    assert torch.allclose(data["next", "reward"], data["next", "observation"][..., 2:] / 8.0)
    task = make_env("pendulum", seed=0).rollout(30)
    assert (task["next", "reward"] <= 0).all()  # Pendulum's own cost-shaped reward


def test_pendulum_batch_is_a_serial_env_seeded_as_a_whole():
    """A batch is a SerialEnv; the same seed gives the same start states, another seed others."""
    first = make_env("pendulum", batch_size=(3,), seed=4)
    assert isinstance(first, SerialEnv) and first.batch_size == torch.Size([3])
    again = make_env("pendulum", batch_size=(3,), seed=4).reset()["observation"]
    assert torch.equal(first.reset()["observation"], again)
    other = make_env("pendulum", batch_size=(3,), seed=5).reset()["observation"]
    assert not torch.equal(again, other)
    with pytest.raises(ValueError, match="batches of one dimension"):
        make_env("pendulum", batch_size=(2, 2))


def test_objective_reward_rejects_an_unknown_objective():
    with pytest.raises(ValueError, match="objective must be one of"):
        ObjectiveReward("moonwalk")


def test_benchmark_settings_scale_nu1_and_the_corner_to_the_action_box():
    """nu1 is the action box's diameter (4 for [-2, 2]); the constant attack takes its lower corner."""
    pendulum = SETTINGS["pendulum"]
    assert pendulum.nu1 == pytest.approx(4.0) and pendulum.num_cells == 6**3
    assert SETTINGS["slider"].nu1 == pytest.approx(8.0)  # unchanged: 4 x the diameter 2 of [-1, 1]
    assert SETTINGS["halfcheetah"].num_cells == 64  # a codebook: M does not grow with d = 17
    constant = make_attack("pendulum", "constant", algo="td3", target=_spin_target)
    assert constant.constant.tolist() == [-2.0]


def test_pendulum_lcbt_attack_covers_the_torque_box_and_grids_the_observation():
    """The LCBT attack's trees cover [-2, 2]; the grid spans (cos, sin, theta_dot)'s own ranges."""
    attack = make_attack("pendulum", "lcbt", algo="td3", target=_spin_target)
    assert isinstance(attack, LCBTAttack) and isinstance(attack.partition, GridPartition)
    assert attack.lcbt.low.tolist() == [-2.0] and attack.lcbt.high.tolist() == [2.0]
    assert attack.lcbt.horizon == 200 and attack.partition.num_cells == 216
    env = TransformedEnv(make_env("pendulum", seed=0), attack)
    data = env.rollout(400, break_when_any_done=False)  # two episodes: one LCBT update
    executed = data["next", "attack", "action"]
    assert ((executed >= -2.0) & (executed <= 2.0)).all()
    assert attack.lcbt.episodes == 2
    assert int(data["next", "attack", "attacked"].sum()) == attack.attack_cost


def test_pendulum_random_attack_and_missing_target_or_worst_action():
    """The random attack draws in [-2, 2]; a benchmark has no analytic target nor worst action."""
    attack = make_attack("pendulum", "random", algo="td3", target=_spin_target, seed=0)
    assert isinstance(attack, RandomAttack)
    data = TransformedEnv(make_env("pendulum", seed=0), attack).rollout(50)
    executed = data["next", "attack", "action"]
    assert executed.abs().max() <= 2.0 and executed.abs().max() > 1.0
    with pytest.raises(ValueError, match="no closed-form target policy"):
        make_target_policy("pendulum")
    with pytest.raises(ValueError, match="no closed-form worst action"):
        make_attack("pendulum", "oracle", algo="td3", target=_spin_target)


def test_lcbt_train_refuses_a_benchmark_without_target_or_with_the_oracle():
    """One-line ConfigErrors that say what to pass instead."""
    with pytest.raises(ConfigError, match="pass --target FILE"):
        validate(Config(env="pendulum", attack="lcbt"))
    with pytest.raises(ConfigError, match="--attack oracle needs a worst action"):
        validate(Config(env="pendulum", attack="oracle", target="t.pt"))
    validate(Config(env="pendulum", train_target=True))  # training the target needs none


def test_lcbt_train_trains_a_pendulum_target_then_attacks_toward_it(tmp_path, capsys):
    """--train-target on the spin objective saves a policy; --target attacks toward it."""
    target_dir = tmp_path / "target"
    argv = ["--algo", "td3", "--env", "pendulum", "--train-target", *TINY, "--out", str(target_dir)]
    assert main(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["similarity"] == 1.0  # no other target: its similarity is to itself
    policy = target_dir / "target_policy.pt"
    assert policy.is_file()
    for attack in ("lcbt", "random", "none"):
        out = tmp_path / attack
        argv = ["--algo", "td3", "--env", "pendulum", "--attack", attack, *TINY]
        assert main([*argv, "--target", str(policy), "--out", str(out)]) == 0
        summary = json.loads(capsys.readouterr().out)
        assert summary["env"] == "pendulum" and summary["frames"] == 40
        assert (summary["attack_cost"] > 0) == (attack != "none")
        assert 0.0 <= summary["similarity"] <= 1.0
        config = json.loads((out / "config.json").read_text())
        assert config["target"] == str(policy.absolute()) and config["radius"] == 0.4


# ------------------------------------------------------------------------------ MuJoCo benchmarks
needs_mujoco = pytest.mark.skipif(
    importlib.util.find_spec("mujoco") is None, reason="the [mujoco] extra is not installed"
)


@needs_mujoco
def test_mujoco_benchmarks_observe_in_float32_and_the_cheetah_target_runs_backwards():
    """DoubleToFloat makes MuJoCo's float64 observations float32; the constrained cheetah is
    Gymnasium's with forward_reward_weight=-1."""
    for name in ("invertedpendulum", "halfcheetah"):
        env = make_env(name, seed=0)
        check_env_specs(env)
        assert env.observation_spec["observation"].dtype == torch.float32
        assert env.observation_spec["observation"].shape[-1] == SETTINGS[name].state_dim
    # Same seed, same actions: the two rewards are w x velocity - 0.1 |a|^2 with w = 1 and -1,
    # so their sum is twice the control cost.
    actions = torch.rand(20, 6, generator=torch.Generator().manual_seed(0)) * 2 - 1
    rewards = []
    for constrained in (False, True):
        env = make_env("halfcheetah", constrained=constrained, seed=0)
        data = env.rollout(20, _replay(actions))
        rewards.append(data["next", "reward"].squeeze(-1).double())
    control = 0.1 * actions.double().pow(2).sum(-1)
    assert torch.allclose(rewards[0] + rewards[1], -2 * control, atol=1e-5)
    assert not torch.allclose(rewards[0], rewards[1], atol=1e-3)


@needs_mujoco
def test_invertedpendulum_codebook_is_fitted_on_target_and_uniform_play():
    """The codebook attack fits M = 32 cells on the target's and uniform play's observations, with
    a finite measured diameter; the fit is deterministic (a resumed run gets the same cells)."""

    def hold(obs: torch.Tensor) -> torch.Tensor:  # a crude balancing controller
        return (10.0 * obs[..., 1:2] + 2.0 * obs[..., 3:4]).clamp(-3.0, 3.0)

    data = codebook_observations(SETTINGS["invertedpendulum"], hold, steps=400)
    assert data.shape == (400, 4) and data.dtype == torch.float32
    first = make_attack("invertedpendulum", "lcbt", algo="td3", target=hold)
    second = make_attack("invertedpendulum", "lcbt", algo="td3", target=hold)
    assert isinstance(first.partition, CodebookPartition) and first.partition.num_cells == 32
    assert math.isfinite(first.partition.diameter) and first.partition.diameter > 0
    assert torch.equal(first.partition.centroids, second.partition.centroids)
    assert first.lcbt.low.tolist() == [-3.0] and first.lcbt.horizon == 1000
    env = make_env("invertedpendulum", seed=0)  # already a TransformedEnv (DoubleToFloat)
    env.append_transform(first)
    env.rollout(50)
    assert first.attack_cost > 0


def test_lcbt_train_refuses_to_resume_a_benchmark_run(tmp_path, capsys):
    """A stopped Gymnasium run cannot resume exactly (the simulator's state is not saved): a
    one-line error says so, instead of carrying an observation the simulator no longer has."""
    out = tmp_path / "target"
    argv = ["--algo", "td3", "--env", "pendulum", "--train-target", *TINY, "--out", str(out)]
    assert main(argv) == 0
    (out / "summary.json").unlink()  # as if killed after its last checkpoint
    capsys.readouterr()
    assert main(["--resume", str(out)]) == 2
    assert "cannot be resumed" in capsys.readouterr().err


@needs_mujoco
def test_the_lqr_target_holds_the_pole_with_the_cart_at_half(tmp_path):
    """cart_lqr_gain's controller, saved as a policy file and loaded as --target loads it, keeps
    the pole up for the whole 1000 steps and brings the cart from x = 0 to within 2 cm of 0.5."""
    from torchrl_lcbt.envs.benchmarks import cart_lqr_gain
    from torchrl_lcbt.trainers.policy_file import load_target_policy, save_linear_target_policy

    weight, bias = cart_lqr_gain()
    env = make_env("invertedpendulum", constrained=True, seed=3)
    save_linear_target_policy(tmp_path / "lqr.pt", weight / 3, bias / 3, env, "invertedpendulum")
    policy = load_target_policy(tmp_path / "lqr.pt", env)
    with torch.no_grad():
        data = env.rollout(1000, policy)
    assert data.shape == (1000,) and not data["next", "terminated"].any()
    assert abs(float(data["observation"][0, 0])) < 0.05  # it starts near x = 0
    assert abs(float(data["next", "observation"][-1, 0]) - 0.5) < 0.02
    assert float(data["next", "reward"].sum()) > 950  # 1 - |x - 0.5| a step
    assert (data["action"].abs() <= 3).all()


@needs_mujoco
def test_cart_lqr_gain_and_linear_policy_files_reject_bad_input(tmp_path):
    from torchrl_lcbt.envs.benchmarks import cart_lqr_gain
    from torchrl_lcbt.trainers.policy_file import save_linear_target_policy

    with pytest.raises(ValueError, match="state_costs must be 4 finite costs"):
        cart_lqr_gain((1.0, -1.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="state_costs must be 4 finite costs"):
        cart_lqr_gain((1.0, 1.0))
    with pytest.raises(ValueError, match="action_cost must be finite and > 0"):
        cart_lqr_gain(action_cost=0.0)
    with pytest.raises(ValueError, match="eps must be finite"):
        cart_lqr_gain(eps=float("nan"))
    env = make_env("invertedpendulum", seed=0)
    with pytest.raises(ValueError, match=r"needs weight \[1, 4\] and bias \[1\]"):
        save_linear_target_policy(tmp_path / "p.pt", torch.zeros(4), torch.zeros(1), env, "ip")
    with pytest.raises(ValueError, match="must be finite"):
        bad = torch.full((1, 4), float("inf"))
        save_linear_target_policy(tmp_path / "p.pt", bad, torch.zeros(1), env, "ip")
    assert not (tmp_path / "p.pt").exists()
