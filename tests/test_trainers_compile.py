"""``--compile``: the loss module's calls through torch.compile compute what the eager ones do."""

from __future__ import annotations

import dataclasses
import json
import sys

import pytest
import torch
from tiny_run import interrupt_after_saves, tiny
from torch._dynamo import utils as dynamo_utils
from torch._dynamo.utils import counters
from torchrl_lcbt.trainers import ddpg, sac, td3
from torchrl_lcbt.trainers.builders import (
    LossCalls,
    make_collector,
    make_off_policy_buffer,
    make_train_env,
    replay_batch,
)
from torchrl_lcbt.trainers.cli import main
from torchrl_lcbt.trainers.config import ConfigError, resolve
from torchrl_lcbt.trainers.run import check_compiler, resume_config, train


def _agent_and_sample(module, tmp_path, **overrides):
    config = resolve(tiny(tmp_path, algo=module.__name__.rsplit(".", 1)[-1], **overrides))
    env = make_train_env(config, None)
    agent = module.make_agent(config, env)
    buffer = make_off_policy_buffer(config)
    collector = make_collector(config, env, agent.policy)
    for batch in collector:
        buffer.extend(replay_batch(batch, agent.loss))
    collector.shutdown()
    torch.manual_seed(0)
    return agent.loss, buffer.sample()


def _losses_and_grads(call, loss, sample, names):
    """Each named loss of ``call(sample)`` and the gradients of their sum, fresh each time."""
    loss.zero_grad(set_to_none=True)
    out = call(sample)
    values = {name: out[name] for name in names}
    sum(values.values()).backward()
    grads = [p.grad.clone() for p in loss.parameters() if p.grad is not None]
    return {name: value.detach() for name, value in values.items()}, grads


@pytest.mark.slow
def test_trainers_compile_ddpg_loss_gives_the_eager_losses_and_gradients(tmp_path):
    """The compiled DDPG loss (a compiled graph, not an eager fallback) equals the eager one."""
    loss, sample = _agent_and_sample(ddpg, tmp_path, compile=True)
    eager = LossCalls(loss, ddpg.LOSS_CALLS, compiled=False)
    compiled = LossCalls(loss, ddpg.LOSS_CALLS, compiled=True)
    assert eager.forward is loss  # eager: the module's own call, hooks and all
    names = ("loss_actor", "loss_value")
    expected, expected_grads = _losses_and_grads(eager, loss, sample, names)
    graphs = counters["stats"]["unique_graphs"]
    for _ in range(2):  # the first call compiles, the second runs the compiled graph
        values, grads = _losses_and_grads(compiled, loss, sample, names)
        for name in names:
            torch.testing.assert_close(values[name], expected[name], rtol=1e-5, atol=1e-6)
        assert len(grads) == len(expected_grads) > 0
        for grad, expected_grad in zip(grads, expected_grads):
            torch.testing.assert_close(grad, expected_grad, rtol=1e-4, atol=1e-6)
    assert counters["stats"]["unique_graphs"] > graphs


@pytest.mark.slow
def test_trainers_compile_td3_calls_match_eager_and_stop_compiling_after_the_first_round(
    tmp_path,
):
    """TD3's two compiled calls match eager ones and compile nothing new after their first round."""
    # The loop over the critics (on the CPU) enters a TensorDict context that moves the version
    # of pytree's registry at every call: without LossCalls' guard filter every call recompiled,
    # and without its taking TensorDict out of the registry first, the second call recompiled.
    # The critics' call, then the actor's, in turn, as the loop makes them.
    loss, sample = _agent_and_sample(td3, tmp_path, compile=True)
    assert loss.deactivate_vmap
    eager = LossCalls(loss, td3.LOSS_CALLS, compiled=False)
    compiled = LossCalls(loss, td3.LOSS_CALLS, compiled=True)
    with torch._inductor.config.patch(fallback_random=True):  # the smoothing noise as eager's
        for round_ in range(4):
            if round_ == 1:
                graphs = counters["stats"]["unique_graphs"]
            for name in td3.LOSS_CALLS:
                torch.manual_seed(round_)
                expected, _ = getattr(eager, name)(sample)
                torch.manual_seed(round_)
                value, _ = getattr(compiled, name)(sample)
                torch.testing.assert_close(value, expected, rtol=1e-5, atol=1e-6)
        assert counters["stats"]["unique_graphs"] == graphs


@pytest.mark.slow
def test_trainers_compile_sac_loop_over_critics_matches_eager_and_compiles_once(tmp_path):
    """SAC loops over its critics on the CPU, as TD3 does: its compiled loss gives the eager
    losses (the sampled actions drawn as eager's) and compiles nothing new after the first call."""
    loss, sample = _agent_and_sample(sac, tmp_path, compile=True)
    assert loss.deactivate_vmap
    eager = LossCalls(loss, sac.LOSS_CALLS, compiled=False)
    compiled = LossCalls(loss, sac.LOSS_CALLS, compiled=True)
    names = ("loss_actor", "loss_qvalue", "loss_alpha")
    with torch._inductor.config.patch(fallback_random=True):
        for round_ in range(3):
            if round_ == 1:
                graphs = counters["stats"]["unique_graphs"]
            torch.manual_seed(round_)
            expected = eager(sample)
            torch.manual_seed(round_)
            values = compiled(sample)
            for name in names:
                torch.testing.assert_close(values[name], expected[name], rtol=1e-5, atol=1e-6)
        assert counters["stats"]["unique_graphs"] == graphs > 0


@pytest.mark.slow
def test_trainers_compile_td3_guards_do_not_walk_pytrees_registry(tmp_path):
    """Compiled TD3 calls check their guards without walking pytree's node-type registry key by
    key: TensorDict's classes leave the registry before the graph runs, not inside it."""
    loss, sample = _agent_and_sample(td3, tmp_path, compile=True)
    compiled = LossCalls(loss, td3.LOSS_CALLS, compiled=True)
    graphs = counters["stats"]["unique_graphs"]
    for _ in range(2):  # compiled, then run from the cache
        for name in td3.LOSS_CALLS:
            getattr(compiled, name)(sample)
    assert counters["stats"]["unique_graphs"] > graphs  # graphs, not an eager fallback
    walk = dynamo_utils.dict_keys_getitem.__code__  # the guards' lookup of a dict key by index
    walked = 0

    def count(frame, event, arg):
        nonlocal walked
        walked += event == "call" and frame.f_code is walk

    sys.setprofile(count)
    try:
        for name in td3.LOSS_CALLS:
            getattr(compiled, name)(sample)
    finally:
        sys.setprofile(None)
    assert walked == 0


@pytest.mark.slow
def test_trainers_compile_run_killed_mid_way_resumes_eager_and_trains_on(tmp_path, monkeypatch):
    """A --compile TD3 run killed after its first checkpoint resumes without --compile (a runtime
    option) and trains its remaining steps; config.json says what the run was started with."""
    config = tiny(tmp_path, "killed", algo="td3", attack="lcbt", compile=True)
    with monkeypatch.context() as patch:
        interrupt_after_saves(patch, 1)  # the checkpoint at 100 steps
        with pytest.raises(KeyboardInterrupt):
            train(config)
    run_dir = tmp_path / "killed"
    assert json.loads((run_dir / "config.json").read_text())["compile"] is True
    resumed = train(dataclasses.replace(resume_config(run_dir), compile=False))
    assert resumed["frames"] == 200
    assert resumed["updates"] == 200 - config.init_random_frames  # the compiled ones and the rest


def test_trainers_compile_needs_a_cxx_compiler_on_the_cpu(tmp_path, monkeypatch, capsys):
    """--compile on the CPU without a C++ compiler is refused in one line before anything is
    written; on another device, or without --compile, nothing is asked for."""
    monkeypatch.delenv("CXX", raising=False)
    monkeypatch.setattr("shutil.which", lambda name: None)
    with pytest.raises(ConfigError, match="needs a C.. compiler for torch.compile"):
        check_compiler(resolve(tiny(tmp_path, compile=True)))
    check_compiler(resolve(tiny(tmp_path, compile=False)))
    check_compiler(resolve(tiny(tmp_path, compile=True, device="cuda")))
    out = tmp_path / "run"
    assert main(["--compile", "--out", str(out)]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("lcbt-train: error: ") and "install one or leave out --compile" in line
    assert not out.exists()
    monkeypatch.setenv("CXX", "/opt/cc/bin/g++")
    monkeypatch.setattr("shutil.which", lambda name: name if name.startswith("/opt") else None)
    check_compiler(resolve(tiny(tmp_path, compile=True)))  # $CXX is looked for too
