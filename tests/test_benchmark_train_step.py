"""benchmarks/train_step.py: the update pairs, the paper-setting loop and its attack share."""

from __future__ import annotations

import math

import pytest
import torch
from benchmark_module import load_benchmark
from torch._dynamo.utils import counters

train_step = load_benchmark("train_step")


def test_record_only_env_carries_the_attacks_record_and_leaves_the_actions_alone():
    """The record-only side sees the unattacked dynamics: same actions executed, a null record
    in every step of the collected batch, and the record in the replay buffer's entries."""
    torch.manual_seed(0)
    record = train_step.PaperLoop("record", grow=30)
    batch = next(record.batches)
    torch.manual_seed(0)
    plain = train_step.PaperLoop("none", grow=30)
    reference = next(plain.batches)
    assert torch.equal(batch["next", "observation"], reference["next", "observation"])
    assert not batch["next", "attack", "attacked"].any()
    assert ("next", "attack", "attacked") in record.buffer.sample().keys(True)
    for loop in (record, plain):
        loop.collector.shutdown()


def test_paper_loop_times_the_attacks_own_calls_only_when_attacked():
    loops = {name: train_step.PaperLoop(name, grow=70) for name in ("lcbt", "none")}
    for name, loop in loops.items():
        seconds, attack = loop.seconds(3)
        assert seconds > 0
        assert (attack > 0) == (name == "lcbt")
        assert attack < seconds
        loop.collector.shutdown()


@pytest.mark.slow
def test_compiled_paper_loop_runs_the_loss_compiled_and_times_the_attack():
    """The paper-setting loop with --compile updates through a compiled graph (not an eager
    fallback) and still times the attack's calls."""
    graphs = counters["stats"]["unique_graphs"]
    loop = train_step.PaperLoop("lcbt", grow=70, compiled=True)
    seconds, attack = loop.seconds(3)
    loop.collector.shutdown()
    assert counters["stats"]["unique_graphs"] > graphs
    assert 0 < attack < seconds


@pytest.mark.slow
def test_quick_run_gives_every_figure_and_writes_nothing(tmp_path):
    out = tmp_path / "performance.json"
    result = train_step.main(["--quick", "--out", str(out)])
    assert not out.exists()
    assert set(result["train_update_ratio_vs_plain"]) == {"ddpg", "td3", "sac", "ppo"}
    assert all(ratio > 0 for ratio in result["train_update_ratio_vs_plain"].values())
    # SAC's pair runs at its default, the authors' 256; DDPG and TD3 at their 64
    batches = result["train_update_batch_size"]
    assert (batches["ddpg"], batches["td3"], batches["sac"]) == (64, 64, 256)
    assert "train_update_ratio_vs_plain_compiled" not in result  # --quick compiles nothing
    share = result["attack_share_of_training_paper"]
    assert math.isfinite(share) and share > 0
    loop = result["paper_loop_cpu_us"]
    assert loop["attack_code"] < loop["attacked_loop"]
