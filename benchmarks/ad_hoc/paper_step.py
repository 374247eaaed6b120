"""Where one step of an off-policy loop at ``--preset paper`` goes (one-off diagnostic).

``python benchmarks/ad_hoc/paper_step.py [--algo td3] [--env vehicle2d] [--attack lcbt]
[--steps 2000] [--compile]``: the body of ``trainers/<algo>.py``'s loop at ``--preset paper`` (one
env, a batch of one step, one update per step), after ``--warm-up`` uniform steps, with the
monitor's per-batch bookkeeping (:class:`~torchrl_lcbt.trainers.recording.EpisodeTracker` and
:class:`~torchrl_lcbt.trainers.recording.StepRates`) run on each batch. It prints the CPU time
of this process per step for each piece: collection, the two counters, the replay write, the
replay sample and the update.

Against baselines in the same process, on the same batches:

* the two counters as built (they keep copies and count every ``FLUSH_STEPS`` steps) against
  the same classes counting every batch (``FLUSH_STEPS = 1``);
* with ``--algo td3``: a collector step of the loop's exploration policy against the same policy
  with TorchRL's ``safe=True`` noise module (which projects the noisy action into the box a second
  time), interleaved blocks.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict.nn import TensorDictSequential
from torchrl.modules import AdditiveGaussianModule
from torchrl_lcbt.trainers import builders, ddpg, recording, sac, td3
from torchrl_lcbt.trainers.builders import LerpSoftUpdate, LossCalls
from torchrl_lcbt.trainers.config import Config, resolve
from torchrl_lcbt.trainers.process import configure_process

MODULES = {"ddpg": ddpg, "td3": td3, "sac": sac}


def _per_call_us(function, items) -> float:
    start = time.process_time()
    for item in items:
        function(item)
    return (time.process_time() - start) / len(items) * 1e6


def counters(batches, num_envs: int, horizon: int) -> dict[str, float]:
    """Microseconds per batch of the two counters as built and counting every batch."""
    out = {}
    built = recording.FLUSH_STEPS
    for name, flush in (("as built", built), ("every batch", 1)):
        recording.FLUSH_STEPS = flush
        try:
            tracker = recording.EpisodeTracker(num_envs)
            rates = recording.StepRates(horizon)
            out[f"tracker, {name}"] = _per_call_us(tracker.update, batches)
            out[f"step rates, {name}"] = _per_call_us(rates.update, batches)
            tracker.pop(), rates.pop()  # what is left is counted too
        finally:
            recording.FLUSH_STEPS = built
    return out


def exploration_pair(config: Config, steps: int, repeats: int) -> dict[str, float]:
    """TD3: microseconds per collector step with the loop's noise module and with ``safe=True``."""
    iterators = {}
    for safe in (False, True):
        torch.manual_seed(0)
        env = builders.make_train_env(config, builders.make_attack(config, None))
        agent = td3.make_agent(config, env)
        policy = agent.policy
        if safe:
            noise = agent.exploration[0]
            spec = env.full_action_spec["action"]
            safe_noise = AdditiveGaussianModule(
                spec=spec, sigma_init=float(noise.sigma), sigma_end=float(noise.sigma), safe=True
            )
            policy = TensorDictSequential(agent.actor, safe_noise)
        config_random = Config(**{**vars(config), "init_random_frames": 0})
        iterators[safe] = iter(builders.make_collector(config_random, env, policy))
        for _ in range(steps // 4):
            next(iterators[safe])
    seconds: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(repeats):
        for safe, iterator in iterators.items():
            start = time.process_time()
            for _ in range(steps):
                next(iterator)
            seconds[safe].append((time.process_time() - start) / steps * 1e6)
    return {
        "collector step, the loop's noise": statistics.median(seconds[False]),
        "collector step, safe=True noise": statistics.median(seconds[True]),
    }


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algo", choices=sorted(MODULES), default="td3")
    parser.add_argument("--env", default="vehicle2d")
    parser.add_argument("--attack", default="lcbt")
    parser.add_argument("--steps", type=int, default=2000, help="timed loop steps")
    parser.add_argument("--warm-up", type=int, default=2000, help="uniform steps first")
    parser.add_argument("--repeats", type=int, default=5, help="blocks of the noise pair")
    parser.add_argument("--compile", action="store_true", help="the loop's --compile")
    args = parser.parse_args(argv)
    config = resolve(
        Config(
            algo=args.algo, env=args.env, attack=args.attack, preset="paper", frames=10**7,
            init_random_frames=args.warm_up, logger="none", compile=args.compile,
        )
    )  # fmt: skip
    configure_process(config)
    module = MODULES[args.algo]
    env = builders.make_train_env(config, builders.make_attack(config, None))
    agent = module.make_agent(config, env)
    loss = agent.loss
    batches_in = iter(builders.make_collector(config, env, agent.policy))
    buffer = builders.make_off_policy_buffer(config)
    optimizer = module.make_optimizer(config, loss)
    updater = LerpSoftUpdate(loss, tau=config.tau)
    calls = LossCalls(loss, module.LOSS_CALLS, compiled=args.compile)
    for _ in range(args.warm_up):
        buffer.extend(builders.replay_batch(next(batches_in), loss))
    pieces = dict.fromkeys(("collect", "replay write", "replay sample", "update"), 0.0)
    batches = []

    def step(timed: bool) -> None:
        a = time.process_time()
        batch = next(batches_in)
        b = time.process_time()
        buffer.extend(builders.replay_batch(batch, loss))
        c = time.process_time()
        sample = buffer.sample()
        d = time.process_time()
        module.update(config, calls, optimizer, updater, sample)
        e = time.process_time()
        if timed:
            batches.append(batch)
            for name, seconds in zip(pieces, (b - a, c - b, d - c, e - d)):
                pieces[name] += seconds

    for _ in range(max(args.steps // 10, 20)):  # Adam's state, the compiled graphs
        step(False)
    for _ in range(args.steps):
        step(True)
    figures = {name: seconds / args.steps * 1e6 for name, seconds in pieces.items()}
    figures.update(counters(batches, config.num_envs, horizon=1000))  # longer than any episode
    if args.algo == "td3":
        figures.update(exploration_pair(config, max(args.steps // 2, 100), args.repeats))
    print(f"{args.algo} on {args.env} ({args.attack}), --preset paper, CPU us per step:")
    for name, value in figures.items():
        print(f"  {name:36s} {value:9.1f}")
    for name in ("tracker", "step rates"):
        ratio = figures[f"{name}, as built"] / figures[f"{name}, every batch"]
        print(f"  {name}: as built / counting every batch = {ratio:.3f}")
    if args.algo == "td3":
        ratio = (
            figures["collector step, the loop's noise"] / figures["collector step, safe=True noise"]
        )
        print(f"  collector step: the loop's noise / safe=True = {ratio:.3f}")
    return figures


if __name__ == "__main__":
    main()
