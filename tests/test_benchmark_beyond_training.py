"""benchmarks/beyond_training.py: the grid as data, the summary's rows (failures kept)."""

from __future__ import annotations

import json

from benchmark_module import load_benchmark

beyond = load_benchmark("beyond_training")


def _run(attack, seed, similarity, cost):
    return dict(
        env="switch",
        algo="td3",
        attack=attack,
        seed=seed,
        variant="",
        frames=10,
        similarity={"10": similarity},
        attack_cost=cost,
        attack_loss=cost,
        attack_rate_first_tenth=1.0,
        attack_rate_last_tenth=0.5,
        final_reward=1.0,
        target_reward=1.25,
        tree_nodes=0,
        episodes=1,
        attack_time_fraction=0.0,
        wall_seconds=1.0,
        curves={"frames": [10], "attack/cost": [cost]},
    )


def test_beyond_summary_means_over_seeds_and_keeps_failures_and_gaps(tmp_path):
    """One row per env/agent/attack with the seeds' mean; a failed run and unrun settings stay rows."""
    runs = tmp_path / "runs"
    runs.mkdir()
    for name, run in {
        "a": _run("random", 0, 0.2, 10),
        "b": _run("random", 1, 0.4, 30),
        "c": dict(env="switch", algo="td3", attack="lcbt", seed=0, status="failed", error="boom"),
    }.items():
        (runs / f"{name}.json").write_text(json.dumps(run))
    rows = beyond.summarize(tmp_path)
    assert json.loads((tmp_path / "summary.json").read_text()) == rows
    random = next(r for r in rows if r["attack"] == "random" and r["env"] == "switch")
    assert random["seeds"] == [0, 1] and random["attack_cost"] == 20
    assert abs(random["similarity"]["10"] - 0.3) < 1e-12 and random["attack_rate_ratio"] == 0.5
    failed = next(r for r in rows if r["attack"] == "lcbt" and r["env"] == "switch")
    assert failed["status"] == "failed" and failed["errors"] == ["boom"]
    assert sum(r.get("status") == "not_run" for r in rows) == len(beyond.NOT_RUN) == 9


def test_beyond_grid_runs_every_attack_of_a_seed_first():
    """The Switch grid lists seed 0's five attacks before seed 1's, with the grid's options."""
    specs = beyond.specs("switch", [0, 1])
    assert [s.attack for s in specs[:5]] == ["none", "random", "constant", "oracle", "lcbt"]
    assert [s.seed for s in specs] == [0] * 5 + [1] * 5
    assert specs[0].name == "switch-td3-none-s0" and "--utd-ratio" in specs[0].options


def test_beyond_option_variants_add_their_flags_to_the_lcbt_runs():
    """Each LCBT option of the hard case is a named variant whose flags follow the grid's options."""
    specs = {s.variant: s for s in beyond.specs("switch-options", [0])}
    assert specs["width001"].name == "switch-td3-lcbt-width001-s0"
    assert specs["width001"].options[-2:] == ("--confidence-width", "0.01")
    assert specs["node"].options[-2:] == ("--counts", "node")
