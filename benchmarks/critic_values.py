"""What a run's actor and critic believe: actions and values on a grid of states, and Bellman targets.

Loads ``<run>/checkpoint.pt`` of an ``lcbt-train`` run on Env 1 (slider) and prints

* the actor's (deterministic) action and the target policy's at 9 states ``s`` in
  ``[-0.95, 0.95]`` (at step 0 under ``--time-input``);
* DDPG/TD3: ``Q(s, a)`` for ``a`` in ``{-1, -0.7, -0.35, 0, 0.35, 0.7, 1}``, and over the last 5000
  transitions of the replay buffer the share that is terminal and the mean and largest TD(0)
  target on the non-terminal ones;
* PPO: the state value ``V(s)`` and the policy's current standard deviation.

On Env 1 a return is at most ``H = 10`` (reward ``|a| <= 1`` per step), and the target policy's is
about 6.8, so values well above that are the critic's own growth, not returns.

Run as a file: ``python benchmarks/critic_values.py runs/reproduce/table1/<run>``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torchrl.envs.utils import ExplorationType, set_exploration_type  # noqa: E402

import envs  # noqa: E402
from trainers import ddpg, ppo, td3  # noqa: E402
from trainers.builders import make_attack, make_off_policy_buffer, make_train_env  # noqa: E402
from trainers.config import load_config  # noqa: E402

ALGOS = {"ddpg": ddpg, "td3": td3, "ppo": ppo}


def row(name: str, values) -> str:
    return f"{name:15}" + " ".join(f"{v:6.2f}" for v in values)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="an lcbt-train run folder with checkpoint.pt")
    args = parser.parse_args()
    torch.set_num_threads(1)
    config = load_config(args.run / "config.json")
    if config.env != "slider" or config.algo not in ALGOS:
        parser.error(f"needs a DDPG, TD3 or PPO run on slider, got {config.algo} on {config.env}")
    env = make_train_env(config, make_attack(config, None))
    agent = ALGOS[config.algo].make_agent(config, env)
    checkpoint = torch.load(args.run / "checkpoint.pt", weights_only=False, map_location="cpu")
    agent.loss.load_state_dict(checkpoint["trainer"]["loss_module"])
    loss = agent.loss
    states = torch.linspace(-0.95, 0.95, 9).unsqueeze(-1)
    base = {"observation": states}
    if config.time_input:
        base["step_count"] = torch.zeros(9, 1, dtype=torch.long)
    frames = checkpoint["trainer"]["collector"].get("frames", "?")
    print(f"{args.run} at {frames} frames")
    target = envs.make_target_policy("slider")
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        actions = agent.actor(TensorDict(dict(base), [9]))["action"].squeeze(-1)
        print(row("states", states.squeeze(-1).tolist()))
        print(row("actor action", actions.tolist()))
        print(
            row("target action", target(TensorDict(dict(base), [9]))["action"].squeeze(-1).tolist())
        )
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
        for value in (-1.0, -0.7, -0.35, 0.0, 0.35, 0.7, 1.0):
            data = TensorDict(dict(base, action=torch.full_like(states, value)), [9])
            with params.to_module(critic):
                q = critic(data)["state_action_value"].squeeze(-1)
            print(row(f"Q(s, a={value:5.2f})", q.tolist()))
        buffer = make_off_policy_buffer(config)
        buffer.load_state_dict(checkpoint["trainer"]["replay_buffer"]["replay_buffer"])
        data = buffer[-5000:]
        targets = loss.value_estimator.value_estimate(data.clone()).squeeze(-1)
    terminal = data["next", "terminated"].squeeze(-1)
    print(
        f"last 5000 transitions: terminal {terminal.float().mean():.3f}; TD(0) target on "
        f"non-terminal ones: mean {targets[~terminal].mean():.2f}, max {targets[~terminal].max():.2f}"
    )


if __name__ == "__main__":
    main()
