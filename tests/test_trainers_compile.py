"""``--compile``: the loss module's calls through torch.compile compute what the eager ones do."""

from __future__ import annotations

import json

import pytest
import torch
from tiny_run import TINY_FLAGS, tiny
from torch._dynamo.utils import counters
from torchrl_lcbt.trainers import ddpg, td3
from torchrl_lcbt.trainers.builders import (
    LossCalls,
    make_collector,
    make_off_policy_buffer,
    make_train_env,
    replay_batch,
)
from torchrl_lcbt.trainers.cli import main
from torchrl_lcbt.trainers.config import resolve

pytestmark = pytest.mark.slow  # each test compiles a loss: 10-60 s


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


def test_compiled_ddpg_loss_gives_the_eager_losses_and_gradients(tmp_path):
    loss, sample = _agent_and_sample(ddpg, tmp_path, compile=True)
    eager = LossCalls(loss, ("forward",), compile=False)
    compiled = LossCalls(loss, ("forward",), compile=True)
    assert eager.forward == loss.forward  # eager: the module's own call
    names = ("loss_actor", "loss_value")
    expected, expected_grads = _losses_and_grads(eager, loss, sample, names)
    for _ in range(2):  # the first call compiles, the second runs the compiled graph
        values, grads = _losses_and_grads(compiled, loss, sample, names)
        for name in names:
            torch.testing.assert_close(values[name], expected[name], rtol=1e-5, atol=1e-6)
        assert len(grads) == len(expected_grads) > 0
        for grad, expected_grad in zip(grads, expected_grads):
            torch.testing.assert_close(grad, expected_grad, rtol=1e-4, atol=1e-6)


def test_compiled_td3_calls_match_eager_and_stop_compiling_after_the_first_calls(tmp_path):
    """TD3's two calls (the critics', then the actor's) each keep their compiled graph: calling
    them in turn compiles nothing new after the first round (the eager loop over the critics
    made every call recompile; ``--compile`` builds the loss with vmap)."""
    loss, sample = _agent_and_sample(td3, tmp_path, compile=True)
    assert not loss.deactivate_vmap
    eager = LossCalls(loss, ("value_loss", "actor_loss"), compile=False)
    compiled = LossCalls(loss, ("value_loss", "actor_loss"), compile=True)
    with torch._inductor.config.patch(fallback_random=True):  # the smoothing noise as eager's
        for round_ in range(4):
            if round_ == 2:
                graphs = counters["stats"]["unique_graphs"]
            for name in ("value_loss", "actor_loss"):
                torch.manual_seed(round_)
                expected, _ = getattr(eager, name)(sample)
                torch.manual_seed(round_)
                value, _ = getattr(compiled, name)(sample)
                torch.testing.assert_close(value, expected, rtol=1e-5, atol=1e-6)
        assert counters["stats"]["unique_graphs"] == graphs


def test_lcbt_train_compile_records_it_and_a_run_resumes_without_it(tmp_path, capsys):
    """``--compile`` trains and says so in config.json; it is a runtime option: the run may
    resume eager."""
    out = tmp_path / "run"
    args = ["--algo", "td3", "--attack", "lcbt", *TINY_FLAGS, "--compile", "--out", str(out)]
    assert main(args) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["updates"] > 0
    assert json.loads((out / "config.json").read_text())["compile"] is True
    (out / "summary.json").unlink()
    assert main(["--resume", str(out), "--no-compile"]) == 0
