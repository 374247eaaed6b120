"""Where a batch step of the attacked vehicle5d Collector goes (one-off diagnostic).

``python benchmarks/ad_hoc/attack_step_profile.py N [--batches B]``: runs a TorchRL ``Collector``
with a random policy on the native batched vehicle5d env (``N`` envs) five ways, interleaved:
unattacked; with a transform that does nothing; with one that only writes a constant record (what
TorchRL's handling of the five record entries costs); with ``make_attack("vehicle5d", "lcbt")`` on
its general path (``fused = False`` and the target policy's torch path: the code before the fused
path); and as built (the fused path).
For the attacked run it times each piece of the attack's batch step with wrappers
(thread CPU time around the kernels and calls named below) and prints microseconds per
batch step, the attack's own code (``attack_time``) and the rest by difference. Process CPU time
and wall time both: the machine is shared, and CPU time is less disturbed by other work.
"""

from __future__ import annotations

import argparse
import functools
import time
from collections import defaultdict

import numpy as np
import torch
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv
from torchrl.envs.transforms import Transform
from torchrl.envs.utils import RandomPolicy
from torchrl_lcbt.envs import kernels as target_kernels
from torchrl_lcbt.envs.targets import VehicleTargetPolicy

from torchrl_lcbt import LCBTAttack, envs
from torchrl_lcbt.algorithm.compiled.lcbt import CompiledLCBT
from torchrl_lcbt.attacks import kernels as attack_kernels
from torchrl_lcbt.attacks import record as record_module
from torchrl_lcbt.attacks.fused import FusedBatchStep
from torchrl_lcbt.attacks.target import TargetActionSet


class _Nothing(Transform):
    def __init__(self) -> None:
        super().__init__(in_keys=[], out_keys=[], in_keys_inv=["action"], out_keys_inv=["action"])

    def _inv_call(self, tensordict):
        return tensordict

    def _step(self, tensordict, next_tensordict):
        return next_tensordict

    def _reset(self, tensordict, tensordict_reset):
        return tensordict_reset


class _RecordOnly(_Nothing):
    """Writes the attack's (constant) record: what carrying it through TorchRL costs."""

    def transform_observation_spec(self, observation_spec):
        spec = self.parent.full_action_spec["action"]
        observation_spec["attack"] = record_module.record_spec(
            spec, observation_spec.shape, observation_spec.device
        )
        return observation_spec

    def _write(self, tensordict):
        spec = self.parent.full_action_spec["action"]
        tensordict.set(
            "attack", record_module.null_record(tensordict.batch_size, spec, tensordict.device)
        )
        return tensordict

    def _step(self, tensordict, next_tensordict):
        return self._write(next_tensordict)

    def _reset(self, tensordict, tensordict_reset):
        return self._write(tensordict_reset)


TIMED = [
    (LCBTAttack, "_inv_call", "the attack before the base env's step (CPU)"),
    (LCBTAttack, "_step", "the attack after the base env's step (CPU)"),
    (attack_kernels, "screen", "cells, step indices, NaN and horizon checks (kernel)"),
    (
        FusedBatchStep,
        "_target_rows",
        "target set and attacked rows in all (verdicts, policy, distance, queries)",
    ),
    (VehicleTargetPolicy, "far_verdicts", "  the policy's own verdicts (kernel)"),
    (TargetActionSet, "_distance_unchecked", "  target policy + distance (the rows left)"),
    (VehicleTargetPolicy, "forward", "    target policy (Env 3's analytic policy)"),
    (attack_kernels, "attack_rows", "  verdicts and attacked queries from distances (kernel)"),
    (attack_kernels, "attack_verdicts", "  attacked queries from the policy's verdicts (kernel)"),
    (CompiledLCBT, "_select_raw", "LCBT select (kernel: one walk per distinct pair)"),
    (attack_kernels, "execute", "executed action, nodes, attack cost (kernel)"),
    (attack_kernels, "advance", "episode buffers and step counters (kernel)"),
    (CompiledLCBT, "_update_rows", "LCBT update of the ended episodes (kernel + growth)"),
    (CompiledLCBT, "_make_room", "  of which: array growth (doubling)"),
    (target_kernels, "greedy", "      of which the greedy kernel"),
]


def _wrap(owner, name: str, totals: dict) -> None:
    original = getattr(owner, name)

    @functools.wraps(original)
    def timed(*args, **kwargs):
        start = time.thread_time()
        try:
            return original(*args, **kwargs)
        finally:
            totals[name] += time.thread_time() - start

    setattr(owner, name, timed)


def run(num_envs: int, kind: str, batches: int) -> tuple[float, float, float]:
    env = envs.make_env("vehicle5d", batch_size=[num_envs], seed=0)
    attack = None
    if kind == "nothing":
        env = TransformedEnv(env, _Nothing())
    elif kind == "record":
        env = TransformedEnv(env, _RecordOnly())
    elif kind in ("attack", "general"):
        attack = envs.make_attack("vehicle5d", "lcbt")
        # "general": the path every batch step took before the fused one (the torch calls of
        # the transform and of the target policy), for a before/after in the same process.
        attack.fused = kind == "attack"
        env = TransformedEnv(env, attack)
    policy_forward = VehicleTargetPolicy.forward
    if kind == "general":
        VehicleTargetPolicy.forward = VehicleTargetPolicy._forward_torch
    policy = RandomPolicy(env.full_action_spec)
    frames = max(num_envs * 10, 200)
    collector = Collector(env, policy, frames_per_batch=frames, total_frames=frames * (batches + 1))
    iterator = iter(collector)
    next(iterator)
    attack_start = attack.attack_time if attack is not None else 0.0
    cpu, wall = time.process_time(), time.perf_counter()
    collected = sum(batch.numel() for batch in iterator)
    cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
    own = attack.attack_time - attack_start if attack is not None else 0.0
    collector.shutdown()
    VehicleTargetPolicy.forward = policy_forward
    steps = collected / num_envs
    return 1e6 * cpu / steps, 1e6 * wall / steps, 1e6 * own / steps


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("num_envs", type=int)
    parser.add_argument("--batches", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = defaultdict(list)
    for _ in range(args.repeats):
        for kind in ("plain", "nothing", "record", "general", "attack"):
            rows[kind].append(run(args.num_envs, kind, args.batches))
    print(f"N = {args.num_envs}, us per batch step (median of {args.repeats}; cpu / wall):")
    for kind, values in rows.items():
        cpu, wall, own = (float(np.median(column)) for column in zip(*values))
        print(
            f"  {kind:8s} {cpu:8.0f} / {wall:8.0f}" + (f"   attack code {own:.0f}" if own else "")
        )
    plain = np.median([v[0] for v in rows["plain"]])
    for kind in ("general", "attack"):
        ratios = [p[0] / a[0] for p, a in zip(rows["plain"], rows[kind])]
        print(
            f"  ratio to unattacked ({kind}, cpu): median "
            f"{plain / np.median([v[0] for v in rows[kind]]):.3f}, repeats "
            + " ".join(f"{r:.3f}" for r in ratios)
        )
    totals: dict = defaultdict(float)
    for owner, name, _ in TIMED:
        _wrap(owner, name, totals)
    steps = args.batches * 10
    _, _, own = run(args.num_envs, "attack", args.batches)
    print("pieces of the attack (CPU us per batch step, thread time, one timed run):")
    for _, name, label in TIMED:
        print(f"  {1e6 * totals[name] / steps:8.1f}  {label}")
    print(f"  {own:8.1f}  attack code in all (attack_time, wall)")


if __name__ == "__main__":
    main()
