"""How fast TD3's actor saturates on Vehicle-2D at ``--preset paper``, attacked and not (one-off diagnostic).

``python benchmarks/ad_hoc/td3_saturation.py [--attack lcbt|none] [--seed 0] [--steps 30000]``:
the body of ``trainers/td3.py``'s loop at ``--preset paper`` (one env, one update per step after
the 2,000 uniform warm-up steps, the exploration noise's staircase 0.3 - 0.04 per 1e4 steps down
to 0.02, eager), without the monitor's logging and evaluations. Every 2,500 steps it prints the
actor's output before its tanh on 500 fixed states drawn uniformly from the state box (median,
lowest and highest per action coordinate; a float32 tanh has a derivative of exactly 0 beyond
about ``|x| = 9``, so a state there gives the actor no gradient at all) and the share of the
2,500 steps whose action left the target's ball (attacked ones, under an attack).

The run folders of the paper-setting grid keep only their latest checkpoint, so this is how the
first 1e5 steps of ``vehicle2d-td3-lcbt-paper-s0`` (which had saturated at ``(1, 1)`` by its first
evaluation) can be looked at again (docs/results/discussion.md, "At the paper's settings").
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl_lcbt.trainers import builders, td3
from torchrl_lcbt.trainers.builders import (
    LerpSoftUpdate,
    LossCalls,
    make_collector,
    make_off_policy_buffer,
    make_train_env,
    replay_batch,
)
from torchrl_lcbt.trainers.config import Config, resolve
from torchrl_lcbt.trainers.monitor import make_schedule
from torchrl_lcbt.trainers.process import mark_absent_modules

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: critic_values
from critic_values import uniform_states  # noqa: E402

PROBE_EVERY = 2500
PROBE_STATES = 500


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--attack", choices=("lcbt", "none"), default="lcbt")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=30000)
    args = parser.parse_args()
    mark_absent_modules()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    config = resolve(
        Config(
            algo="td3",
            env="vehicle2d",
            preset="paper",
            attack=args.attack,
            frames=10**6,
            seed=args.seed,
            logger="none",
        )
    )
    attack = builders.make_attack(config, None)
    env = make_train_env(config, attack)
    agent = td3.make_agent(config, env)
    loss = agent.loss
    collector = make_collector(config, env, agent.policy)
    buffer = make_off_policy_buffer(config)
    optimizers = td3.make_optimizer(config, loss)
    target_updater = LerpSoftUpdate(loss, tau=config.tau)
    calls = LossCalls(loss, td3.LOSS_CALLS, compiled=False)
    schedule = make_schedule(config, agent)  # the run's monitor's staircase on the noise
    states = TensorDict({"observation": uniform_states(env, PROBE_STATES)}, [PROBE_STATES])
    attacked_before, start = 0, time.time()
    for step, batch in enumerate(collector, start=1):
        buffer.extend(replay_batch(batch, loss))
        sigma = schedule(step)
        if step > config.init_random_frames:
            td3.update(config, calls, optimizers, target_updater, buffer.sample())
        if step % PROBE_EVERY == 0:
            with torch.no_grad(), loss.actor_network_params.to_module(loss.actor_network):
                pre = loss.actor_network(states.clone())["param"]
            attacked = attack.attack_loss if attack is not None else 0
            share, attacked_before = (attacked - attacked_before) / PROBE_EVERY, attacked
            axes = "  ".join(
                f"a_{i} median {pre[:, i].median():7.2f} [{pre[:, i].min():7.2f}, "
                f"{pre[:, i].max():7.2f}]"
                for i in range(pre.shape[-1])
            )
            print(
                f"{step:6d} sigma {sigma:.2f}  left the ball {share:.3f}  pre-tanh {axes}  "
                f"within |x| < 9: {(pre.abs() < 9).float().mean():.3f}  ({time.time() - start:.0f} s)",
                flush=True,
            )
        if step >= args.steps:
            break
    collector.shutdown()


if __name__ == "__main__":
    main()
