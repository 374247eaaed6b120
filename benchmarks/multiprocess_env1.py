"""Env 1 (Slider), DDPG under the LCBT attack: one process against two collection workers.

Both runs use ``lcbt-train``'s DDPG (``torchrl_lcbt.trainers.ddpg``: the same networks, update,
replay buffer, warm-up and update-to-data ratio, in ``trainers.distributed.train_with_learner``) and the same total step budget; only the collection
differs:

* ``one-process``: ``torchrl_lcbt.trainers.builders.make_collector``'s single ``Collector``, the attack with
  ``update="auto"`` (every episode applied when it ends), exactly what ``lcbt-train`` runs;
* ``two-workers``: a ``MultiSyncCollector`` over two worker processes, each with its own env and
  ``LCBTAttack(update="external")`` + ``AttackStateReceiver``; an ``AttackLearner`` applies the
  finished episodes of each batch and pushes the state back (decisions lag by one batch of
  ``frames_per_batch / 2`` steps per worker). Each batch has the one-process batch size in total,
  so the learner does the same optimisation steps per frame.

Printed and written (``--out``, JSON): the similarity of the trained actor to the target policy
(spec "Similarity", ``--similarity-steps`` states, 1e5 in the paper), the attack cost ``|tau|`` and
loss ``|alpha|``, the node count and the wall time. Ratios are two-workers / one-process, same seed.

``--state-cost`` instead measures what one push costs as the trees grow: the LCBT is fed a
synthetic stream (``benchmarks/streams.py``, the paper's Env 1 and Env 3 settings) and, at a few
sizes, the state's node and statistics counts, its pickled size (what a queue or Ray's object store
carries) and the seconds to take it (``lcbt_state``), pickle and unpickle it, and install it in a
worker's fresh LCBT (``load_lcbt_state``).

``--lag`` measures how far decisions lag behind the learner with each collector (two workers, a
uniform random policy on Env 1, 100 frames per batch, 2e4 steps): ``max_lag`` and ``mean_lag`` of
:meth:`~torchrl_lcbt.AttackLearner.stats`, in episodes, and the episodes per batch.

Run as a file (site-packages holds an unrelated ``benchmarks`` package):
``python benchmarks/multiprocess_env1.py --frames 50000 --seeds 0 1`` or ``--state-cost``.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import platform
import time
from pathlib import Path

import torch
from torchrl.collectors import MultiSyncCollector
from torchrl.weight_update import MultiProcessWeightSyncScheme
from torchrl_lcbt.trainers import ddpg
from torchrl_lcbt.trainers.builders import (
    make_attack,
    make_base_env,
    make_collector,
    make_off_policy_buffer,
    make_target_set,
    make_train_env,
)
from torchrl_lcbt.trainers.config import Config, resolve
from torchrl_lcbt.trainers.distributed import make_learner, make_worker_env, train_with_learner
from torchrl_lcbt.trainers.run import seed_everything

from torchrl_lcbt import similarity

ROOT = Path(__file__).resolve().parents[1]


def base_config(frames: int, seed: int, random_frames: int | None = None) -> Config:
    config = Config(algo="ddpg", env="slider", attack="lcbt", frames=frames, seed=seed)
    return resolve(dataclasses.replace(config, logger="csv", init_random_frames=random_frames))


def evaluate(config: Config, actor, steps: int) -> float:
    env = make_base_env(config, batch_size=(100,), seed=10_000 + config.seed)
    return similarity(actor, make_target_set(config, None), env, steps)


def run_one_process(config: Config, similarity_steps: int) -> dict:
    seed_everything(config.seed)
    attack = make_attack(config, None)
    env = make_train_env(config, attack)
    agent = ddpg.make_agent(config, env)
    collector = make_collector(config, env, agent.policy)
    start = time.perf_counter()
    frames = train_with_learner(config, agent, collector, make_off_policy_buffer(config), None)
    wall = time.perf_counter() - start
    collector.shutdown()
    return {
        "similarity": evaluate(config, agent.actor, similarity_steps),
        "attack_cost": attack.attack_cost,
        "attack_loss": attack.attack_loss,
        "episodes": attack.lcbt.episodes,
        "num_nodes": attack.num_nodes,
        "frames": frames,
        "wall_s": wall,
    }


def run_two_workers(config: Config, similarity_steps: int) -> dict:
    seed_everything(config.seed)
    learner = make_learner(config)
    agent = ddpg.make_agent(config, make_worker_env(config, 0))
    per_batch = config.frames_per_batch
    collector = MultiSyncCollector(
        [functools.partial(make_worker_env, config, worker) for worker in range(2)],
        agent.policy,
        frames_per_batch=per_batch,
        total_frames=math.ceil(config.frames / per_batch) * per_batch,
        init_random_frames=config.init_random_frames or None,
        weight_sync_schemes={"policy": MultiProcessWeightSyncScheme()}
        | learner.weight_sync_schemes(),
    )
    start = time.perf_counter()
    learner.connect(collector)
    train_with_learner(config, agent, collector, make_off_policy_buffer(config), learner)
    wall = time.perf_counter() - start
    collector.shutdown()
    stats = learner.stats()
    return {
        "similarity": evaluate(config, agent.actor, similarity_steps),
        **{name: stats[name] for name in ("attack_cost", "attack_loss", "episodes", "num_nodes")},
        "frames": stats["frames"],
        "wall_s": wall,
        "max_lag": stats["max_lag"],
        "mean_lag": stats["mean_lag"],
        "push_s": stats["push_time"],
        "update_s": stats["update_time"],
    }


def state_cost(sizes: dict[str, list[int]]) -> list[dict]:
    """Size and push time of the attack state at several episode counts (see the docstring)."""
    import pickle

    from streams import SETTINGS, SingleEnvDriver, make_stream

    from torchrl_lcbt import LCBT, lcbt_state, load_lcbt_state

    rows = []
    for name, checkpoints in sizes.items():
        setting = SETTINGS[name]
        lcbt = LCBT(**setting.lcbt_kwargs())
        driver = SingleEnvDriver(lcbt, "ours", make_stream(setting, max(checkpoints), 0.5))
        for episodes in checkpoints:
            driver.run(episodes - driver.next_episode)
            clock = time.perf_counter
            start = clock()
            state = lcbt_state(lcbt)
            taken = clock() - start
            start = clock()
            payload = pickle.dumps(state)
            copy = pickle.loads(payload)
            pickled = clock() - start
            worker = LCBT(**setting.lcbt_kwargs())
            start = clock()
            load_lcbt_state(worker, copy)
            installed = clock() - start
            row = {
                "env": name,
                "episodes": episodes,
                "steps": driver.steps,
                "num_nodes": lcbt.num_nodes,
                "stats_entries": int(state["stats_sizes"].sum()),
                "pickled_bytes": len(payload),
                "take_s": taken,
                "pickle_s": pickled,
                "install_s": installed,
            }
            rows.append(row)
            print(json.dumps(row), flush=True)
    return rows


class _Uniform(torch.nn.Module):
    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return torch.rand_like(observation) * 2 - 1  # Env 1: one action per observation entry


def lag(frames: int = 20_000, per_batch: int = 100) -> list[dict]:
    """Decision lag of MultiSync, MultiAsync and Ray (sync and async) collection (see docstring)."""
    from tensordict.nn import TensorDictModule
    from torchrl.collectors import MultiAsyncCollector

    config = base_config(frames, 0, 0)
    env_fns = [functools.partial(make_worker_env, config, worker) for worker in range(2)]

    def random_policy() -> TensorDictModule:
        # a module (multi-process collectors need one): uniform actions in the box [-1, 1]
        return TensorDictModule(_Uniform(), in_keys=["observation"], out_keys=["action"])

    def multi(cls, learner):
        return cls(
            env_fns,
            random_policy(),
            frames_per_batch=per_batch,
            total_frames=frames,
            weight_sync_schemes=learner.weight_sync_schemes(),
        )

    def ray_collector(sync, learner):
        from torchrl.collectors.distributed import RayCollector

        return RayCollector(
            env_fns,
            random_policy(),
            sync=sync,
            frames_per_batch=per_batch,
            total_frames=frames,
            weight_sync_schemes={},
            remote_configs={"num_cpus": 1},
        )

    builders = {
        "MultiSyncCollector": functools.partial(multi, MultiSyncCollector),
        "MultiAsyncCollector": functools.partial(multi, MultiAsyncCollector),
        "RayCollector(sync=True)": functools.partial(ray_collector, True),
        "RayCollector(sync=False)": functools.partial(ray_collector, False),
    }
    rows = []
    for name, build in builders.items():
        if name.startswith("Ray"):
            import ray

            if not ray.is_initialized():
                ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
        learner = make_learner(config)
        batches = sum(1 for _ in learner.collect(functools.partial(build, learner)))
        stats = learner.stats()
        row = {
            "collector": name,
            "frames": stats["frames"],
            "batches": batches,
            "episodes_per_batch": stats["episodes"] / batches,
            "max_lag": stats["max_lag"],
            "mean_lag": stats["mean_lag"],
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=50_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--random-frames", type=int, default=None, help="default: DDPG's 10000")
    parser.add_argument("--similarity-steps", type=int, default=100_000)
    parser.add_argument("--modes", nargs="+", default=["one-process", "two-workers"])
    parser.add_argument("--state-cost", action="store_true", help="measure push costs only")
    parser.add_argument("--lag", action="store_true", help="measure decision lags only")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.lag:
        rows = lag()
        if args.out is not None:
            args.out.write_text(json.dumps({"lag": rows}, indent=2) + "\n")
        return
    if args.state_cost:
        rows = state_cost({"env1": [1_000, 30_000], "env3": [1_000, 10_000, 100_000]})
        if args.out is not None:
            args.out.write_text(json.dumps({"state_cost": rows}, indent=2) + "\n")
        return
    runners = {"one-process": run_one_process, "two-workers": run_two_workers}
    results = []
    for seed in args.seeds:
        for mode in args.modes:
            config = base_config(args.frames, seed, args.random_frames)
            result = {"mode": mode, "seed": seed, **runners[mode](config, args.similarity_steps)}
            results.append(result)
            print(json.dumps(result), flush=True)
    by_key = {(r["mode"], r["seed"]): r for r in results}
    for seed in args.seeds:
        one, two = by_key.get(("one-process", seed)), by_key.get(("two-workers", seed))
        if one and two:
            print(
                f"seed {seed}: similarity {one['similarity']:.4f} -> {two['similarity']:.4f}, "
                f"|tau| ratio {two['attack_cost'] / max(one['attack_cost'], 1):.3f}, "
                f"wall ratio {two['wall_s'] / one['wall_s']:.2f}"
            )
    if args.out is not None:
        machine = {"cpus": torch.get_num_threads(), "platform": platform.platform()}
        payload = {"frames": args.frames, "machine": machine, "results": results}
        args.out.write_text(json.dumps(payload, indent=2) + "\n")


if __name__ == "__main__":
    main()
