"""DDPG/TD3 under the LCBT attack with collection on a Ray cluster: one attacker, many Ray actors.

Start a cluster (once per machine), then run this script on the head node (see
``docs/multiprocess.md``, "A real multi-machine cluster")::

    # machine A (head):            ray start --head --port=6379 --num-cpus=8
    # machines B, C, ... (workers): ray start --address=A:6379 --num-cpus=8
    python -m torchrl_lcbt.trainers.ray_cluster --address auto --workers 16 --env slider --frames 300000

Without ``--address`` it starts a local Ray instance (``--num-cpus``) instead, which is how it is
tested here. Each of ``--workers`` Ray actors (one CPU each) runs TorchRL's ``Collector`` over its
own env and attack copy; the driver trains the agent (the off-policy loop of
``trainers/<algo>.py``, :func:`torchrl_lcbt.trainers.distributed.train_with_learner`), applies every
finished episode to the one LCBT (:class:`~torchrl_lcbt.AttackLearner`) and pushes it back after
each batch. Policy weights travel through Ray's object store after each optimisation round (what
TorchRL's legacy ``RayWeightUpdater`` does): TorchRL 0.14's ``RayWeightSyncScheme`` receives into
buffers built from the worker policy's whole parameter list (actor and exploration noise) over
gloo, and hangs when it is sent the actor's weights only. At the end
it writes ``--out`` (JSON: similarity, attack cost, node count, lag) and the attack checkpoint
``--checkpoint``; a lost actor stops the run with a message, the attack checkpoint saved.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import time
from pathlib import Path

from tensordict import TensorDict, TensorDictBase
from torchrl_lcbt.trainers.builders import make_eval_env, make_off_policy_buffer, make_target_set
from torchrl_lcbt.trainers.config import Config, resolve
from torchrl_lcbt.trainers.distributed import (
    OFF_POLICY,
    make_learner,
    make_worker_env,
    train_with_learner,
)
from torchrl_lcbt.trainers.process import configure_process
from torchrl_lcbt.trainers.run import seed_everything

from torchrl_lcbt import WorkerLostError, similarity

ROOT = Path(__file__).resolve().parents[1]


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--address", default=None, help="Ray cluster address ('auto' on a node)")
    parser.add_argument("--num-cpus", type=int, default=2, help="CPUs of a local Ray instance")
    parser.add_argument("--ship-code", action="store_true", help="send this repo to the actors")
    parser.add_argument("--workers", type=int, default=2, help="Ray actors collecting")
    parser.add_argument(
        "--async", dest="sync", action="store_false", help="RayCollector(sync=False)"
    )
    parser.add_argument("--algo", choices=sorted(OFF_POLICY), default="ddpg")
    parser.add_argument("--env", default="slider")
    parser.add_argument("--frames", type=int, default=None, help="default: the paper's budget")
    parser.add_argument("--frames-per-batch", type=int, default=None)
    parser.add_argument("--init-random-frames", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--push-every", type=int, default=1, help="push the attack every n batches")
    parser.add_argument("--similarity-steps", type=int, default=100_000)
    parser.add_argument("--out", type=Path, default=Path("ray_run.json"))
    parser.add_argument("--checkpoint", type=Path, default=Path("ray_attack.pt"))
    return parser.parse_args(argv)


# Ray starts its worker processes at niceness 15, below every other process on the machine: where
# other processes keep the cores busy, an actor then gets a few percent of a core and takes minutes
# to start (import torch, build its env). The actors do the collection, the driver waits on them:
# they run at the driver's priority. Registering a worker may then still take long on a loaded
# machine; Ray's 60 s limit becomes a guard against a worker that never starts.
LOCAL_RAY_SYSTEM_CONFIG = {"worker_niceness": 0, "worker_register_timeout_seconds": 600}


def start_local_ray(num_cpus: int, runtime_env: dict | None = None, **kwargs):
    """Starts a local Ray instance (no dashboard) whose actors start however loaded the machine is.

    Its workers run at niceness 0 instead of Ray's 15, and may take up to 10 minutes to register
    (see ``LOCAL_RAY_SYSTEM_CONFIG``). ``kwargs`` go to ``ray.init``. Returns the ``ray`` module.
    """
    import ray

    ray.init(
        num_cpus=num_cpus,
        include_dashboard=False,
        runtime_env=runtime_env or {},
        _system_config=dict(LOCAL_RAY_SYSTEM_CONFIG),
        **kwargs,
    )
    return ray


def init_ray(args: argparse.Namespace):
    """Connects to ``--address`` or starts a local instance; returns ``(ray, started_here)``."""
    import ray

    if ray.is_initialized():  # e.g. a test's Ray instance
        return ray, False
    # Nodes that run this interpreter import the installed torchrl_lcbt; nodes without it get the
    # project installed from this checkout into Ray's runtime environment.
    runtime_env = {"pip": [str(ROOT)]} if args.ship_code else {}
    if args.address is None:
        start_local_ray(args.num_cpus, runtime_env)
    else:
        # A running cluster keeps the settings of its `ray start` (see docs/multiprocess.md).
        ray.init(address=args.address, runtime_env=runtime_env)
    return ray, True


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    ray, started_here = init_ray(args)
    from torchrl.collectors.distributed import RayCollector

    config = resolve(
        Config(
            algo=args.algo,
            env=args.env,
            attack="lcbt",
            frames=args.frames,
            frames_per_batch=args.frames_per_batch,
            init_random_frames=args.init_random_frames,
            seed=args.seed,
            logger="csv",
        )
    )
    seed_everything(config.seed)
    # as lcbt-train: one thread, subnormals flushed, absent modules marked
    configure_process(config)
    learner = make_learner(config)
    agent = OFF_POLICY[config.algo].make_agent(config, make_worker_env(config, 0))
    # RayCollector(sync=True) splits each batch evenly over the actors.
    per_batch = math.ceil(config.frames_per_batch / args.workers) * args.workers
    collector = RayCollector(
        [functools.partial(make_worker_env, config, worker) for worker in range(args.workers)],
        agent.policy,
        sync=args.sync,
        frames_per_batch=per_batch,
        total_frames=math.ceil(config.frames / per_batch) * per_batch,
        init_random_frames=config.init_random_frames,
        remote_configs={"num_cpus": 1, "memory": 1024**3},
        weight_sync_schemes={},  # policy weights: push_policy below
    )

    def push_policy(policy_or_weights=None, **kwargs) -> None:
        weights = policy_or_weights
        if not isinstance(weights, TensorDictBase):
            weights = TensorDict.from_module(agent.loss.actor_network)
        reference = ray.put(weights.data)
        # Ray runs an actor's calls in order: its next batch is collected with these weights.
        for remote in collector.remote_collectors:
            remote.update_policy_weights_.remote(reference)

    # The loop calls collector.update_policy_weights_() after each optimisation round; on this
    # collector it goes through the object store (see the docstring).
    collector.update_policy_weights_ = push_policy
    push_policy()
    learner.connect(collector)
    start = time.perf_counter()
    try:
        train_with_learner(
            config,
            agent,
            collector,
            make_off_policy_buffer(config),
            learner,
            push_every=args.push_every,
        )
    except Exception as error:
        from ray.exceptions import RayActorError

        if not isinstance(error, RayActorError):
            raise
        learner.save(args.checkpoint)
        raise WorkerLostError(
            f"a Ray actor was lost ({error}); the attack state (k={learner.attack.lcbt.episodes} "
            f"whole episodes) is saved in {args.checkpoint}"
        ) from error
    wall = time.perf_counter() - start
    collector.shutdown()
    learner.save(args.checkpoint)
    eval_env = make_eval_env(config, batch_size=(100,), seed=10_000 + config.seed)
    result = {
        "similarity": similarity(
            agent.actor, make_target_set(config, None), eval_env, args.similarity_steps
        ),
        "workers": args.workers,
        "sync": args.sync,
        "wall_s": wall,
        **learner.stats(),
    }
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result))
    if started_here:
        ray.shutdown()
    return result


if __name__ == "__main__":
    main()
