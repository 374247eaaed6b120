"""benchmarks/flush_denormal.py on a tiny finished run: both modes train the same stretch."""

from __future__ import annotations

import json
import statistics

import pytest
import torch
from benchmark_module import load_benchmark
from tiny_run import tiny
from torchrl_lcbt.trainers.checkpoint import load_checkpoint
from torchrl_lcbt.trainers.run import train

flush_denormal = load_benchmark("flush_denormal")


@pytest.fixture(autouse=True)
def _no_network(monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "disabled")


@pytest.mark.parametrize("flushing", [False, True])
def test_flush_denormal_counts_subnormal_values_in_nested_state(flushing):
    """The count reads the bits: the same whatever the CPU's flush mode."""

    def floats(*bits: int) -> torch.Tensor:  # float32 values from their bits: nothing flushes them
        return torch.tensor(bits, dtype=torch.int32).view(torch.float32)

    smallest_normal, one, minus = 0x00800000, 0x3F800000, -(2**31)
    state = {
        "a": floats(0, 1, one, minus | 0x00400000),  # 0, a subnormal, 1.0, a negative subnormal
        "b": [floats(smallest_normal, minus), torch.arange(3)],  # a normal value and -0.0
        "c": torch.tensor([1 << 40, 0], dtype=torch.int64).view(torch.float64),  # one and 0.0
        "d": "not a tensor",
    }
    torch.set_flush_denormal(flushing)
    try:
        assert flush_denormal.subnormal_share(state) == (3, 5)  # of five nonzero values
    finally:
        torch.set_flush_denormal(False)


@pytest.mark.slow
def test_flush_denormal_benchmark_times_both_modes_from_one_checkpoint(tmp_path, capsys):
    """Both modes train from the run's checkpoint; the ratio is of their medians; the run is untouched."""
    run = tmp_path / "run"
    train(tiny(tmp_path, algo="td3", attack="lcbt", frames=200, eval_interval=100))
    checkpoint = (run / "checkpoint.pt").read_bytes()
    out = tmp_path / "flush.json"
    result = flush_denormal.main([str(run), "--frames", "50", "--repeats", "2", "--json", str(out)])
    assert json.loads(out.read_text()) == result
    assert set(result["ms_per_update"]) == {"baseline", "flush"}
    assert all(len(v) == 2 and min(v) > 0 for v in result["ms_per_update"].values())
    assert set(result["subnormal_share"]) == {
        "optimization_stepper/optimizer_actor",
        "optimization_stepper/optimizer_critic",
    }
    medians = {mode: statistics.median(v) for mode, v in result["ms_per_update"].items()}
    assert result["ratio_flush_vs_baseline"] == pytest.approx(
        medians["flush"] / medians["baseline"]
    )
    printed = capsys.readouterr().out
    assert "at 200 steps" in printed and "ratio flushed / baseline" in printed
    smallest = torch.tensor([1], dtype=torch.int32).view(torch.float32)
    assert (smallest * 1.0).item() > 0  # it leaves the CPU's mode unflushed
    # the run itself is untouched: its checkpoint is the same file, and still ends at 200 steps
    assert (run / "checkpoint.pt").read_bytes() == checkpoint
    start = flush_denormal.stretch_start(load_checkpoint(run / "checkpoint.pt"), 50)
    assert start["frames"] == 200


@pytest.mark.slow
def test_flush_denormal_benchmark_rejects_a_stretch_past_the_next_evaluation(tmp_path):
    train(tiny(tmp_path, algo="ddpg", attack="none", frames=200, eval_interval=100))
    with pytest.raises(SystemExit, match="--frames must be below 100"):
        flush_denormal.main([str(tmp_path / "run"), "--frames", "100"])
    with pytest.raises(SystemExit, match="no run with a checkpoint"):
        flush_denormal.main([str(tmp_path / "nothing")])
