"""benchmarks/agent_deviations.py on a tiny trained Vehicle run: what it reports, and that it is right."""

from __future__ import annotations

import re
import sys

import pytest
import torch
from benchmark_module import load_benchmark
from tiny_run import tiny
from torchrl_lcbt.trainers.builders import make_off_policy_buffer
from torchrl_lcbt.trainers.config import Config, load_config, resolve, save_config
from torchrl_lcbt.trainers.run import train

deviations = load_benchmark("agent_deviations")


@pytest.fixture(autouse=True)
def _no_network(monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "disabled")


@pytest.mark.slow
def test_agent_deviations_reports_every_step_and_the_buffer_attack_rate(
    tmp_path, monkeypatch, capsys
):
    config = tiny(
        tmp_path, env="vehicle2d", algo="td3", attack="lcbt", time_input=True, eval_interval=200
    )
    train(resolve(config))
    run = tmp_path / "run"
    monkeypatch.setattr(
        sys, "argv", ["agent_deviations.py", str(run), "--episodes", "40", "--transitions", "150"]
    )
    deviations.main()
    out = capsys.readouterr().out
    steps = [line for line in out.splitlines() if re.match(r"^\d  [01]\.\d{3}  ", line)]
    assert [int(line[0]) for line in steps] == list(range(10))
    assert all(0.0 <= float(line.split()[1]) <= 1.0 for line in steps)
    assert "l on all states, quantiles" in out
    # The attack rate printed for the last transitions is the buffer's own.
    rate = float(re.search(r"last 150 transitions: attack rate (\d\.\d{3})", out).group(1))
    buffer = make_off_policy_buffer(load_config(run / "config.json"))
    checkpoint = torch.load(run / "checkpoint.pt", weights_only=False, map_location="cpu")
    buffer.load_state_dict(checkpoint["trainer"]["replay_buffer"]["replay_buffer"])
    attacked = buffer[-150:]["next", "attack", "attacked"].float().mean()
    assert rate == pytest.approx(float(attacked), abs=5e-4)


def test_agent_deviations_refuses_a_slider_run(tmp_path, monkeypatch, capsys):
    run = tmp_path / "run"
    run.mkdir()
    save_config(Config(env="slider", algo="ddpg", out=str(run)), run / "config.json")
    monkeypatch.setattr(sys, "argv", ["agent_deviations.py", str(run)])
    with pytest.raises(SystemExit):
        deviations.main()
    assert "needs a Vehicle run, got slider" in capsys.readouterr().err
