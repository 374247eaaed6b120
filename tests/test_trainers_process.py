"""What the training loops set up before they train: the process settings and the replay entries."""

from __future__ import annotations

import importlib.machinery
import importlib.util
import sys

import pytest
import torch
from tensordict import TensorDict
from torchrl_lcbt.trainers import ddpg, sac, td3
from torchrl_lcbt.trainers.builders import (
    REPLAYED_RECORD,
    make_attack,
    make_collector,
    make_train_env,
    replay_batch,
)
from torchrl_lcbt.trainers.config import Config, resolve
from torchrl_lcbt.trainers.process import configure_process, mark_absent_modules

torch.set_num_threads(1)


@pytest.fixture
def restore_modules():
    """Undoes the marks a test leaves in ``sys.modules``."""
    before = {name for name, module in sys.modules.items() if module is None}
    yield
    for name in [n for n, m in sys.modules.items() if m is None and n not in before]:
        del sys.modules[name]


@pytest.mark.skipif(importlib.util.find_spec("pandas") is not None, reason="pandas is installed")
def test_process_configured_tensordict_writes_search_no_path(monkeypatch, restore_modules):
    """After configure_process, a TensorDictModule's write of a tensor (TensorDict.from_any)
    no longer searches sys.path for pandas; before, every write did."""
    # an earlier test's lcbt-train run in this process may have marked pandas already
    monkeypatch.delitem(sys.modules, "pandas", raising=False)
    searches = []
    original = importlib.machinery.PathFinder.find_spec

    def counting(name, *args, **kwargs):
        searches.append(name)
        return original(name, *args, **kwargs)

    monkeypatch.setattr(importlib.machinery.PathFinder, "find_spec", staticmethod(counting))
    tensor = torch.zeros(3)
    TensorDict.from_any(tensor)
    assert "pandas" in searches  # tensordict's own cost, without the mark
    # num_threads 0 and flush_denormal False: torch's own settings, left as they are
    configure_process(Config(num_threads=0, flush_denormal=False))
    searches.clear()
    for _ in range(3):
        TensorDict.from_any(tensor)
    assert searches == []
    with pytest.raises(ImportError):
        import pandas  # noqa: F401


def test_process_marks_only_modules_that_are_not_installed(restore_modules):
    """mark_absent_modules leaves installed modules importable and marks the missing ones."""
    marked = mark_absent_modules(["json", "torch", "no_such_module_for_lcbt_tests"])
    assert marked == ["no_such_module_for_lcbt_tests"]
    assert sys.modules["no_such_module_for_lcbt_tests"] is None
    assert mark_absent_modules(["no_such_module_for_lcbt_tests"]) == []  # already marked
    import json  # noqa: F401  still importable


@pytest.mark.parametrize("module", [ddpg, td3, sac], ids=["ddpg", "td3", "sac"])
def test_replay_batch_keeps_what_the_loss_reads_and_the_attack_replacements(tmp_path, module):
    """An attacked batch written to replay keeps the loss's inputs and the record's attacked
    flag and executed action, drops the rest, and the loss computes on a sample of it."""
    algo = module.__name__.rsplit(".", 1)[-1]
    config = resolve(
        Config(
            algo=algo, env="slider", attack="oracle", frames=40, frames_per_batch=20,
            init_random_frames=20, hidden=(8,), batch_size=8, logger="none",
            out=str(tmp_path / "run"), time_input=True,
        )
    )  # fmt: skip
    env = make_train_env(config, make_attack(config, None))
    agent = module.make_agent(config, env)
    collector = make_collector(config, env, agent.policy)
    batch = next(iter(collector))
    collector.shutdown()
    stored = replay_batch(batch, agent.loss)
    keys = set(stored.keys(True, True))
    needed = set(agent.loss.in_keys) & set(batch.keys(True, True))
    assert needed and needed <= keys
    assert set(REPLAYED_RECORD) <= keys
    assert keys == needed | set(REPLAYED_RECORD)
    assert ("next", "episode_reward") not in keys and ("next", "attack", "node") not in keys
    assert stored.batch_size == torch.Size([batch.numel()])
    assert torch.equal(stored["next", "attack", "action"], batch["next", "attack", "action"])
    losses = agent.loss.value_loss(stored[:8]) if algo == "td3" else agent.loss(stored[:8])
    first = losses[0] if isinstance(losses, tuple) else next(iter(losses.values()))
    assert torch.isfinite(first).all()


@pytest.mark.parametrize("algo", ["ddpg", "td3", "sac"])
def test_lerp_soft_update_moves_the_targets_as_torchrls_soft_update(algo):
    """LerpSoftUpdate gives the target networks exactly SoftUpdate's values, step after step,
    and leaves the trained networks and their gradients alone."""
    import copy

    from torchrl.objectives import SoftUpdate
    from torchrl_lcbt.trainers.builders import LerpSoftUpdate

    module = {"ddpg": ddpg, "td3": td3, "sac": sac}[algo]
    config = resolve(Config(algo=algo, env="vehicle2d", hidden=(8, 8), logger="none"))
    loss = module.make_agent(config, make_train_env(config, None)).loss
    twin = copy.deepcopy(loss)
    # both updaters copy the networks into the targets when built: move the networks after
    ours, theirs = LerpSoftUpdate(loss, tau=0.3), SoftUpdate(twin, tau=0.3)
    with torch.no_grad():
        for mine, reference in zip(loss.parameters(), twin.parameters()):
            mine.add_(torch.randn_like(mine) * 0.1)
            reference.copy_(mine)
    start = {key: value.clone() for key, value in loss.state_dict().items()}
    for _ in range(3):
        ours.step()
        theirs.step()
        mine, reference = loss.state_dict(), twin.state_dict()
        assert mine.keys() == reference.keys()
        assert all(torch.equal(mine[key], reference[key]) for key in mine)
    moved = [key for key in mine if not torch.equal(mine[key], start[key])]
    assert moved and all("target" in key for key in moved)  # the targets moved, and only they
    assert all(p.grad is None for p in loss.parameters())
    before = [p.clone() for p in loss.parameters()]
    ours.step()
    assert all(torch.equal(a, b) for a, b in zip(before, loss.parameters()))


def test_policy_sync_is_nothing_where_the_collector_steps_the_trained_policy():
    """The loops' single-process collector acts with weights changed after it was built, with
    no sync; a collector that does not step the policy itself gets TorchRL's weight update."""
    from torchrl_lcbt.trainers.builders import policy_sync

    config = Config(algo="ddpg", env="slider", frames=40, init_random_frames=0, logger="none")
    config = resolve(config)
    env = make_train_env(config, None)
    agent = ddpg.make_agent(config, env)
    collector = make_collector(config, env, agent.actor)
    sync = policy_sync(collector, agent.actor)
    assert sync.__name__ == "nothing_to_sync"
    with torch.no_grad():
        for param in agent.actor.parameters():
            param.zero_()
    sync()
    batch = next(iter(collector))
    # zero weights: tanh(0) puts every action at the middle of the box, here 0
    assert torch.equal(batch["action"], torch.zeros_like(batch["action"]))
    collector.shutdown()

    other = ddpg.make_agent(config, env).actor  # not the policy the collector steps
    collector = make_collector(config, env, agent.actor)
    assert policy_sync(collector, other) == collector.update_policy_weights_
    collector.shutdown()


def test_td3_exploration_keeps_actions_in_the_box_as_the_safe_module_would():
    """TD3's noisy action, with a noise far wider than the box, is clipped to the box, and is the
    action TorchRL's ``safe=True`` noise module gives for the same draw."""
    from tensordict.nn import TensorDictSequential
    from torchrl.modules import AdditiveGaussianModule

    config = resolve(Config(algo="td3", env="vehicle2d", hidden=(8, 8), logger="none"))
    env = make_train_env(config, None)
    agent = td3.make_agent(config, env)
    noise = agent.exploration[0]
    noise.sigma.fill_(50.0)
    spec = env.full_action_spec["action"]
    safe = AdditiveGaussianModule(spec=spec, sigma_init=50.0, sigma_end=50.0, safe=True)
    reference = TensorDictSequential(agent.actor, safe)
    state = env.reset()
    for seed in range(20):
        torch.manual_seed(seed)
        action = agent.policy(state.clone())["action"]
        torch.manual_seed(seed)
        assert torch.equal(action, reference(state.clone())["action"])
        assert spec.is_in(action)
    assert (action.abs() == spec.space.high).any()  # sigma 50: some coordinate was clipped
