"""Two Ray actors (TorchRL's RayCollector on a local Ray cluster) share one attack state."""

import functools
import os
import pathlib
import warnings

import pytest
import torch
from multiworker import (
    LENGTHS,
    done_count,
    make_attack,
    make_worker_env,
    push_away_policy,
    replay,
    same_state,
    worker_env_0,
    worker_env_1,
)

from torchrl_lcbt import AttackLearner, receiver_path

ray = pytest.importorskip("ray")
RayCollector = pytest.importorskip("torchrl.collectors.distributed").RayCollector

pytestmark = [
    pytest.mark.slow,
    pytest.mark.filterwarnings("ignore:RayCollector iteration started:UserWarning"),
]

TESTS = pathlib.Path(__file__).resolve().parent


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    """One local Ray instance on this machine's 2 CPUs for the whole module (it takes ~10-20 s).

    Started as ``trainers/ray_cluster.py`` starts one: its actors run at the driver's priority, so
    that other processes keeping the cores busy slow them down without starving them.
    """
    from torchrl_lcbt.trainers.ray_cluster import start_local_ray

    start_local_ray(
        2,
        # The actors unpickle the workers' env factories, which live in this tests folder.
        {"env_vars": {"PYTHONPATH": str(TESTS)}},
        log_to_driver=False,
    )
    yield
    ray.shutdown()


def test_ray_local_instance_actors_run_at_the_drivers_priority():
    """start_local_ray's actors are not niced below the driver (Ray's default is niceness 15): other
    busy processes slow them down by their share of the cores, they do not starve them."""

    @ray.remote(num_cpus=1)
    class Probe:
        def niceness(self) -> int:
            return os.nice(0)

    probe = Probe.remote()
    assert ray.get(probe.niceness.remote()) == os.nice(0)
    ray.kill(probe)


def ray_collector(env_fns, *, sync, frames_per_batch, total_frames):
    return RayCollector(
        env_fns,
        push_away_policy(),
        sync=sync,
        frames_per_batch=frames_per_batch,
        total_frames=total_frames,
        # The policy is fixed here; a training run keeps TorchRL's default RayWeightSyncScheme.
        weight_sync_schemes={},
        remote_configs={"num_cpus": 1, "memory": 512 * 1024**2},
    )


def run(learner, make_collector, **kwargs):
    batches, generations = [], []
    for batch in learner.collect(make_collector, **kwargs):
        batches.append(batch.clone())
        generations.append(learner.restarts)
    return batches, generations


def make_learner():
    return AttackLearner(make_attack(), receiver_path(worker_env_0()))


def test_ray_sync_two_actors_equal_one_process_replay():
    """RayCollector(sync=True): one tree equal to a one-process replay; no decision lags."""
    learner = make_learner()
    make = functools.partial(
        ray_collector,
        [worker_env_0, worker_env_1],
        sync=True,
        frames_per_batch=24,
        total_frames=240,
    )
    batches, _ = run(learner, make)
    assert batches[0].batch_size == (2, 2, 6)
    expected, applied = replay(batches, check_decisions=True)[:2]
    assert same_state(learner.attack.lcbt, expected)
    assert learner.attack.lcbt.num_nodes > 3 * expected.horizon
    assert learner.updater.episodes_applied == applied == done_count(batches)
    assert set(learner.updater.episodes_by_worker) == {0, 1}
    assert learner.stats()["max_lag"] == 0


def test_ray_async_two_actors_equal_one_process_replay():
    """RayCollector(sync=False): one actor's batch at a time, never joined across actors."""
    learner = make_learner()
    make = functools.partial(
        ray_collector,
        [worker_env_0, worker_env_1],
        sync=False,
        frames_per_batch=12,
        total_frames=240,
    )
    batches, _ = run(learner, make)
    assert {int(batch["next", "attack", "worker"].flatten()[0]) for batch in batches} == {0, 1}
    expected, applied = replay(batches)[:2]
    assert same_state(learner.attack.lcbt, expected)
    assert learner.updater.episodes_applied == applied == done_count(batches)
    assert learner.stats()["dropped_steps"] == 0


def test_ray_actor_killed_mid_episode_loses_nothing_finished():
    """An actor whose process dies mid-episode: the run restarts and nothing delivered is lost."""
    learner = make_learner()
    built = []

    def make():
        second = make_worker_env if built else functools.partial(make_worker_env, die_at=23)
        built.append(True)
        return ray_collector(
            [worker_env_0, functools.partial(second, LENGTHS[1])],
            sync=True,
            frames_per_batch=24,
            total_frames=144,
        )

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        batches, generations = run(learner, make, max_restarts=1)
    assert any("attack state is consistent" in str(w.message) for w in caught)
    assert learner.restarts == 1 and generations.count(0) == 3
    expected, applied = replay(batches, generations)[:2]
    assert same_state(learner.attack.lcbt, expected)
    assert learner.updater.episodes_applied == applied == done_count(batches)


def test_ray_cluster_script_trains_ddpg_on_two_actors(tmp_path):
    """trainers/ray_cluster.py (the multi-machine recipe) runs end to end on the local cluster."""
    from torchrl_lcbt.trainers import ray_cluster

    out, checkpoint = tmp_path / "run.json", tmp_path / "attack.pt"
    result = ray_cluster.main(
        ["--frames", "400", "--frames-per-batch", "100", "--init-random-frames", "200"]
        + ["--similarity-steps", "500", "--out", str(out), "--checkpoint", str(checkpoint)]
    )
    assert out.is_file() and checkpoint.is_file()
    assert result["frames"] == 400 and result["episodes"] > 0 and result["max_lag"] == 0
    saved = torch.load(checkpoint, weights_only=True)
    assert int(saved["lcbt"]["episodes"]) == result["episodes"]
