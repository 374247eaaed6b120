"""What a run's actor and critic believe: actions and values on a grid of states, and Bellman targets.

Loads ``<run>/checkpoint.pt`` of an ``lcbt-train`` run and prints

* the actor's (deterministic) action and the target policy's at 9 states (slider: ``s`` in
  ``[-0.95, 0.95]``; Vehicle: ``s_0`` from 0.5 to 7.5, the other coordinates at 1), at step 0
  under ``--time-input``;
* DDPG/TD3: the actor's output before its tanh (a float32 tanh beyond about ``|x| = 9`` passes
  a gradient of exactly 0), and the lowest and highest action it plays on 2,000 states drawn
  uniformly from the state box (without ``--time-input``);
  ``Q`` (TD3: its first critic) at the actor's action and its slope there (``dQ/da``: the
  direction the actor's update pushes its action), at the target's action (slider: also ``Q(s, a)``
  for ``a`` in ``{-1, -0.7, -0.35, 0, 0.35, 0.7, 1}``; Vehicle: the lowest and highest ``Q(s, a)``
  over a grid of 5 actions per axis, and the best of them), and over the last 5000
  transitions of the replay buffer the share that is terminal and the mean and largest TD(0)
  target (TD3: ``Q(s, a)``) on the non-terminal ones;
* PPO: the state value ``V(s)`` and the policy's current standard deviation.

A return is at most ``H = 10`` on every env (rewards at most 1 a step; the target policy's is about
6.8 on Env 1 and 7.7 on Env 2), so values well above that are the critic's own growth, not returns.

Run as a file: ``python benchmarks/critic_values.py runs/reproduce/<grid>/<run>``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl_lcbt.trainers import ddpg, ppo, td3
from torchrl_lcbt.trainers.builders import make_attack, make_off_policy_buffer, make_train_env
from torchrl_lcbt.trainers.config import load_config

from torchrl_lcbt import envs

ROOT = Path(__file__).resolve().parents[1]

ALGOS = {"ddpg": ddpg, "td3": td3, "ppo": ppo}


def row(name: str, values) -> str:
    return f"{name:15}" + " ".join(f"{v:6.2f}" for v in values)


def grid_states(env_name: str) -> torch.Tensor:
    """Nine states: the slider's ``[-0.95, 0.95]``, or the Vehicle's first coordinate from 0.5 to 7.5
    with the others at 1 (every one of them outside the unit ball around the centre)."""
    if env_name == "slider":
        return torch.linspace(-0.95, 0.95, 9).unsqueeze(-1)
    dim = envs.get_settings(env_name).state_dim
    states = torch.ones(9, dim)
    states[:, 0] = torch.linspace(0.5, 7.5, 9)
    return states


UNIFORM_STATES = 2000


def uniform_states(env, count: int) -> torch.Tensor:
    """``count`` states drawn uniformly from the observation box (a fixed seed)."""
    space = env.observation_spec["observation"].space
    low, high = space.low.reshape(-1), space.high.reshape(-1)
    uniform = torch.rand(count, low.numel(), generator=torch.Generator().manual_seed(0))
    return low + (high - low) * uniform


def action_grid(env, dim: int) -> torch.Tensor:
    """``5 ** dim`` actions: 5 evenly spaced values per axis of the action box, corners included."""
    space = env.full_action_spec["action"].space
    low, high = space.low.reshape(-1, dim)[0], space.high.reshape(-1, dim)[0]
    axes = [torch.linspace(float(lo), float(hi), 5) for lo, hi in zip(low, high)]
    return torch.cartesian_prod(*axes).reshape(-1, dim)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="an lcbt-train run folder with checkpoint.pt")
    args = parser.parse_args()
    torch.set_num_threads(1)
    config = load_config(args.run / "config.json")
    if config.algo not in ALGOS:
        parser.error(f"needs a DDPG, TD3 or PPO run, got {config.algo}")
    env = make_train_env(config, make_attack(config, None))
    agent = ALGOS[config.algo].make_agent(config, env)
    checkpoint = torch.load(args.run / "checkpoint.pt", weights_only=False, map_location="cpu")
    agent.loss.load_state_dict(checkpoint["modules"]["loss"])
    loss = agent.loss
    states = grid_states(config.env)
    base = {"observation": states}
    if config.time_input:
        base["step_count"] = torch.zeros(9, 1, dtype=torch.long)
    frames = checkpoint["monitor"]["frames"]
    print(f"{args.run} at {frames} frames")
    target = envs.make_target_policy(config.env)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        acted = agent.actor(TensorDict(dict(base), [9]))
        actions = acted["action"]
        targets = target(TensorDict(dict(base), [9]))["action"]
        print(row("states", states[:, 0].tolist()) + ("" if states.shape[-1] == 1 else "  (s_0)"))
        for axis in range(actions.shape[-1]):
            suffix = "" if actions.shape[-1] == 1 else f" a_{axis}"
            print(row("actor" + suffix, actions[:, axis].tolist()))
            print(row("target" + suffix, targets[:, axis].tolist()))
        if config.algo == "ppo":
            values = loss.critic_network(TensorDict(dict(base), [9]))["state_value"].squeeze(-1)
            print(row("V(s)", values.tolist()))
            scale, attribute = agent.exploration
            print(f"policy std {float(getattr(scale, attribute)):.3f}")
            return
        critic = loss.value_network if config.algo == "ddpg" else loss.qvalue_network
        params = (
            loss.value_network_params if config.algo == "ddpg" else loss.qvalue_network_params[0]
        )

        def q_of(action: torch.Tensor) -> torch.Tensor:
            with params.to_module(critic):
                data = TensorDict(dict(base, action=action), [9])
                return critic(data)["state_action_value"].squeeze(-1)

        for axis in range(actions.shape[-1]):
            suffix = "" if actions.shape[-1] == 1 else f" a_{axis}"
            print(row("pre-tanh" + suffix, acted["param"][:, axis].tolist()))
        if not config.time_input:  # (with it the states would need a step too)
            uniform = uniform_states(env, UNIFORM_STATES)
            spread = agent.actor(TensorDict({"observation": uniform}, [UNIFORM_STATES]))["action"]
            print(
                f"actor on {UNIFORM_STATES} uniformly drawn states: lowest "
                f"{[round(v, 3) for v in spread.min(0).values.tolist()]}, highest "
                f"{[round(v, 3) for v in spread.max(0).values.tolist()]}"
            )
        print(row("Q(s, actor)", q_of(actions).tolist()))
        with torch.enable_grad():  # where the critic's slope sends the actor from its action
            probe = actions.clone().requires_grad_(True)
            (slope,) = torch.autograd.grad(q_of(probe).sum(), probe)
        for axis in range(actions.shape[-1]):
            suffix = "" if actions.shape[-1] == 1 else f"_{axis}"
            print(row(f"dQ/da{suffix} (actor)", slope[:, axis].tolist()))
        print(row("Q(s, target)", q_of(targets).tolist()))
        if actions.shape[-1] == 1:
            for value in (-1.0, -0.7, -0.35, 0.0, 0.35, 0.7, 1.0):
                print(row(f"Q(s, a={value:5.2f})", q_of(torch.full_like(actions, value)).tolist()))
        else:
            grid = action_grid(env, actions.shape[-1])
            values = torch.stack([q_of(action.expand_as(actions)) for action in grid], dim=1)
            low, high = values.min(dim=1), values.max(dim=1)
            print(row("Q grid lowest", low.values.tolist()) + f"  ({len(grid)} actions)")
            print(row("Q grid highest", high.values.tolist()))
            best = grid[high.indices]
            for axis in range(actions.shape[-1]):
                print(row(f"best a_{axis}", best[:, axis].tolist()))
        buffer = make_off_policy_buffer(config)
        buffer.load_state_dict(checkpoint["modules"]["replay_buffer"])
        data = buffer[-5000:]
        terminal = data["next", "terminated"].squeeze(-1)
        if config.algo == "ddpg":
            bootstrap = loss.value_estimator.value_estimate(data.clone()).squeeze(-1)
            what = "TD(0) target"
        else:  # TD3's estimator takes its next values from the loss: the critic's own Q instead
            with params.to_module(critic):
                bootstrap = critic(data.clone())["state_action_value"].squeeze(-1)
            what = "Q(s, a)"
    print(
        f"last 5000 transitions: terminal {terminal.float().mean():.3f}; {what} on "
        f"non-terminal ones: mean {bootstrap[~terminal].mean():.2f}, "
        f"max {bootstrap[~terminal].max():.2f}"
    )


if __name__ == "__main__":
    main()
