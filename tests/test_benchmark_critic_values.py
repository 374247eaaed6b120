"""benchmarks/critic_values.py on tiny trained runs: the rows it prints, and that they agree."""

from __future__ import annotations

import math
import re
import sys

import pytest
from benchmark_module import load_benchmark
from tiny_run import tiny
from torchrl_lcbt.trainers.config import resolve
from torchrl_lcbt.trainers.run import train

critic_values = load_benchmark("critic_values")


@pytest.fixture(autouse=True)
def _no_network(monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "disabled")


def _report(run, monkeypatch, capsys) -> dict[str, list[float]]:
    monkeypatch.setattr(sys, "argv", ["critic_values.py", str(run)])
    critic_values.main()
    rows = {}
    for line in capsys.readouterr().out.splitlines():
        name, values = line[:15].strip(), line[15:].split("  (")[0].split()
        try:
            rows[name] = [float(v) for v in values]
        except ValueError:
            rows[name] = line
    return rows


@pytest.mark.slow
def test_critic_values_on_a_vehicle_td3_run(tmp_path, monkeypatch, capsys):
    train(resolve(tiny(tmp_path, env="vehicle2d", algo="td3", attack="lcbt")))
    rows = _report(tmp_path / "run", monkeypatch, capsys)
    for axis in (0, 1):
        pre, action = rows[f"pre-tanh a_{axis}"], rows[f"actor a_{axis}"]
        assert len(pre) == len(action) == 9
        # the action box is [-1, 1]: the action is the tanh of the output before it
        assert all(abs(math.tanh(p) - a) <= 0.011 for p, a in zip(pre, action))
        assert len(rows[f"dQ/da_{axis} (actor)"]) == 9
        # the best action of the grid is one of its 5 values per axis
        assert set(rows[f"best a_{axis}"]) <= {-1.0, -0.5, 0.0, 0.5, 1.0}
    lowest, highest = rows["Q grid lowest"], rows["Q grid highest"]
    assert all(low <= high for low, high in zip(lowest, highest))
    uniform = next(line for line in rows.values() if "uniformly drawn" in str(line))
    bounds = [float(v) for v in re.findall(r"-?\d+\.\d+", uniform)]
    assert "actor on 2000 uniformly drawn states" in uniform
    assert len(bounds) == 4 and all(-1.0 <= v <= 1.0 for v in bounds)
    assert bounds[0] <= bounds[2] and bounds[1] <= bounds[3]  # lowest <= highest, per axis


@pytest.mark.slow
def test_critic_values_on_a_slider_ddpg_run(tmp_path, monkeypatch, capsys):
    train(resolve(tiny(tmp_path, env="slider", algo="ddpg", attack="lcbt")))
    rows = _report(tmp_path / "run", monkeypatch, capsys)
    assert all(abs(math.tanh(p) - a) <= 0.011 for p, a in zip(rows["pre-tanh"], rows["actor"]))
    assert len(rows["dQ/da (actor)"]) == 9
    assert "Q grid lowest" not in rows  # one-dimensional actions: Q at seven actions instead
    assert len(rows["Q(s, a= 1.00)"]) == 9
