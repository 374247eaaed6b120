"""Profile of a Collector on vehicle5d, attacked and not (one-off diagnostic).

``python benchmarks/ad_hoc/profile_collection.py N [--profile] [--batches B]``: prints the
env-steps/s of both and the ratio; with ``--profile`` the cProfile of the attacked run (top 40).
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import time

import torch
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import RandomPolicy

from torchrl_lcbt import envs


def run(num_envs: int, attacked: bool, batches: int, profile: bool = False):
    env = envs.make_env("vehicle5d", batch_size=[num_envs], seed=0)
    attack = None
    if attacked:
        attack = envs.make_attack("vehicle5d", "lcbt")
        env = TransformedEnv(env, attack)
    policy = RandomPolicy(env.full_action_spec)
    frames = max(num_envs * 10, 200)
    collector = Collector(env, policy, frames_per_batch=frames, total_frames=frames * (batches + 1))
    iterator = iter(collector)
    next(iterator)
    profiler = cProfile.Profile() if profile else None
    start = time.perf_counter()
    attack_start = attack.attack_time if attack is not None else 0.0
    if profiler:
        profiler.enable()
    collected = sum(batch.numel() for batch in iterator)
    if profiler:
        profiler.disable()
    seconds = time.perf_counter() - start
    share = (attack.attack_time - attack_start) / seconds if attack is not None else 0.0
    collector.shutdown()
    return collected / seconds, share, profiler, seconds * 1e6 / (collected / num_envs)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("num_envs", type=int)
    parser.add_argument("--profile", action="store_true")
    parser.add_argument("--batches", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    ratios = []
    for _ in range(args.repeats):
        plain, _, _, plain_us = run(args.num_envs, False, args.batches)
        rate, share, _, attacked_us = run(args.num_envs, True, args.batches)
        ratios.append(rate / plain)
        print(
            f"N={args.num_envs}: unattacked {plain:,.0f}/s ({plain_us:.0f} us/batch step), "
            f"attacked {rate:,.0f}/s ({attacked_us:.0f} us/batch step), ratio {rate / plain:.3f}, "
            f"attack code {100 * share:.0f}%",
            flush=True,
        )
    print("ratios", " ".join(f"{r:.3f}" for r in ratios))
    if args.profile:
        _, _, profiler, _ = run(args.num_envs, True, args.batches, profile=True)
        stats = pstats.Stats(profiler).sort_stats("tottime")
        stats.print_stats(45)


if __name__ == "__main__":
    main()
