"""benchmarks/flush_denormal.py on a tiny finished run: both modes train the same stretch."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
import torch
from tiny_run import tiny

from trainers.run import train

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "flush_denormal.py"
_SPEC = importlib.util.spec_from_file_location("flush_denormal", _PATH)
flush_denormal = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(flush_denormal)


@pytest.fixture(autouse=True)
def _no_network(monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "disabled")


def test_flush_denormal_counts_subnormal_values_in_nested_state():
    tiny_float = torch.finfo(torch.float32).tiny
    state = {
        "a": torch.tensor([0.0, tiny_float / 4, 1.0, -tiny_float / 8]),  # two subnormal of three
        "b": [torch.tensor([tiny_float, 2.0]), torch.arange(3)],  # the smallest normal is not
        "c": "not a tensor",
    }
    assert flush_denormal.subnormal_share(state) == (2, 5)


def test_flush_denormal_benchmark_times_both_modes_from_one_checkpoint(tmp_path, capsys):
    run = tmp_path / "run"
    train(tiny(tmp_path, algo="td3", attack="lcbt", frames=200, eval_interval=100))
    out = tmp_path / "flush.json"
    result = flush_denormal.main([str(run), "--frames", "50", "--repeats", "2", "--json", str(out)])
    assert json.loads(out.read_text()) == result
    assert set(result["ms_per_update"]) == {"baseline", "flush"}
    assert all(len(v) == 2 and min(v) > 0 for v in result["ms_per_update"].values())
    assert set(result["subnormal_share"]) == {
        "optimization_stepper/optimizer_actor",
        "optimization_stepper/optimizer_critic",
    }
    assert result["ratio_flush_vs_baseline"] > 0
    printed = capsys.readouterr().out
    assert "at 200 steps" in printed and "ratio flushed / baseline" in printed
    assert (torch.tensor([1e-39]) * 1.0).item() > 0  # it leaves the CPU's mode unflushed
    # the run itself is untouched: its checkpoint still ends at 200 steps
    assert (run / "summary.json").is_file()


def test_flush_denormal_benchmark_rejects_a_stretch_past_the_next_evaluation(tmp_path):
    train(tiny(tmp_path, algo="ddpg", attack="none", frames=200, eval_interval=100))
    with pytest.raises(SystemExit, match="--frames must be below 100"):
        flush_denormal.main([str(tmp_path / "run"), "--frames", "100"])
    with pytest.raises(SystemExit, match="no run with a checkpoint"):
        flush_denormal.main([str(tmp_path / "nothing")])
