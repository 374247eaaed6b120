"""benchmarks/beyond_training.py: the grid as data, the summary's rows (failures kept)."""

from __future__ import annotations

import importlib.util
import json

import pytest
from benchmark_module import load_benchmark
from tiny_run import TINY_FLAGS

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
    (bucket,) = beyond.specs("invertedpendulum-buckets", [1])
    bucket = beyond.with_target(bucket, "invertedpendulum-buckets")
    assert bucket.name == "invertedpendulum-td3-lcbt-bucket50-s1"
    assert bucket.options[-4:-2] == ("--step-bucket", "50")
    assert bucket.options[-1].endswith("targets/invertedpendulum.pt")


def test_beyond_table_is_the_summary_rows_of_one_env(tmp_path):
    """--table prints one env's rows from summary.json: means, failures kept, nothing typed."""
    runs = tmp_path / "runs"
    runs.mkdir()
    base = dict(env="pendulum", algo="td3", frames=20, table_steps=[10, 20], variant="")
    curves = {"frames": [10, 20], "attack/cost": [3, 5], "eval/similarity": [0.5, 1.0]}
    for attack, seed, similarity in (("lcbt", 0, 0.5), ("lcbt", 1, 1.0), ("none", 0, 0.0)):
        run = dict(base, attack=attack, seed=seed, name=f"pendulum-td3-{attack}-s{seed}")
        run.update(
            similarity={"10": similarity, "20": similarity},
            attack_cost=0 if attack == "none" else 4 + seed,
            attack_cost_by_tenth=[float(k) for k in range(10)],
            attack_loss=6,
            attack_rate_first_tenth=0.5,
            attack_rate_last_tenth=0.25,
            final_reward=-100.0,
            target_reward=-900.0,
            tree_nodes=3,
            episodes=2,
            attack_time_fraction=0.01,
            wall_seconds=7.0,
            curves=curves,
        )
        (runs / f"{run['name']}.json").write_text(json.dumps(run))
    failed = dict(env="pendulum", algo="td3", attack="random", variant="", seed=0)
    failed.update(status="failed", error="run pendulum-td3-random-s0 failed (exit 1): boom")
    (runs / "pendulum-td3-random-s0.json").write_text(json.dumps(failed))
    beyond.summarize(tmp_path)
    lines = beyond.table("pendulum", tmp_path).splitlines()
    assert lines[0].startswith("| attack | seeds | similarity at 10 steps | similarity at 20 steps")
    rows = {line.split(" | ")[0][2:]: line for line in lines[2:]}
    assert set(rows) == {"lcbt", "none", "random"}
    # mean ± sample std of 50% and 100%; cost: mean of 4 and 5, written 4 (:.0f)
    assert "| 0, 1 | 75.0% ± 35.4 | 75.0% ± 35.4 | 4 |" in rows["lcbt"]
    assert "| 0 | 0.0% | 0.0% | 0 |" in rows["none"]  # one seed: no spread
    assert "failed: run pendulum-td3-random-s0 failed" in rows["random"]
    summary = json.loads((tmp_path / "summary.json").read_text())
    lcbt = next(r for r in summary if r["env"] == "pendulum" and r["attack"] == "lcbt")
    assert lcbt["attack_cost_by_tenth"] == [float(k) for k in range(10)]
    assert lcbt["setting"] == "beyond" and lcbt["verdicts"] is None


def test_beyond_page_tables_are_rewritten_between_their_markers(tmp_path):
    """--page replaces each <!-- table:ENV --> block with that env's table, and nothing else."""
    (tmp_path / "runs").mkdir()
    failed = dict(env="pendulum", algo="td3", attack="lcbt", variant="", seed=0)
    failed.update(status="failed", error="boom")
    (tmp_path / "runs" / "pendulum-td3-lcbt-s0.json").write_text(json.dumps(failed))
    beyond.summarize(tmp_path)
    page = tmp_path / "page.md"
    page.write_text("intro\n<!-- table:pendulum -->\nold table\n<!-- /table:pendulum -->\nafter\n")
    assert beyond.write_tables(page, tmp_path) == ["pendulum"]
    text = page.read_text()
    assert text.startswith("intro\n<!-- table:pendulum -->\n| attack |") and "old table" not in text
    assert "| lcbt | [0] | failed: boom |" in text and text.endswith(
        "<!-- /table:pendulum -->\nafter\n"
    )


def test_beyond_plot_draws_one_figure_per_env_without_target_runs(tmp_path):
    """plot() writes img/training-<env>.png for each env with runs; a target's run draws none."""
    (tmp_path / "runs").mkdir()
    curves = {"frames": [10, 20], "attack/cost": [1, 2], "eval/similarity": [0.5, 1.0]}
    for env, variant in (("switch", ""), ("pendulum", ""), ("cheetah", "target")):
        run = dict(env=env, algo="td3", attack="lcbt", seed=0, variant=variant, curves=curves)
        (tmp_path / "runs" / f"{env}.json").write_text(json.dumps(run))
    paths = beyond.plot(tmp_path)
    assert [p.name for p in paths] == ["training-pendulum.png", "training-switch.png"]
    assert all(p.stat().st_size > 10_000 for p in paths)


needs_mujoco = pytest.mark.skipif(
    importlib.util.find_spec("mujoco") is None, reason="the [mujoco] extra is not installed"
)


@needs_mujoco
def test_invertedpendulum_target_is_computed_and_named_in_its_table(tmp_path, monkeypatch):
    """The InvertedPendulum grid computes its LQR target (no training run); its table names it,
    and calls the TD3 target run of before "tried and not used"."""
    monkeypatch.setattr(beyond, "TARGETS", tmp_path / "targets")
    path = beyond.train_target("invertedpendulum", tmp_path / "out")
    assert path == tmp_path / "targets" / "invertedpendulum.pt" and path.is_file()
    assert not (tmp_path / "out").exists()  # nothing was trained
    info = json.loads(path.with_suffix(".json").read_text())
    assert info["method"] == "lqr" and info["return_task"] == 1000.0
    assert 950 < info["return_objective"] < 1000
    runs = tmp_path / "runs"
    runs.mkdir()
    target_run = dict(_run("none", 0, 0.0, 0), env="invertedpendulum", variant="target")
    (runs / "t.json").write_text(json.dumps(target_run))
    (runs / "u.json").write_text(json.dumps(dict(target_run, variant="target-authors")))
    beyond.summarize(tmp_path)
    text = beyond.table("invertedpendulum", tmp_path)
    assert (
        "TD3 target tried and not used: TD3 trained 10 steps on the target objective (seed 0)"
        in text
    )
    assert "(seed 0, variant target-authors)" in text and "| none (target" not in text
    assert f"return {info['return_objective']:.1f} on the target objective and 1000.0" in text


def test_objective_return_plays_the_runs_last_actor_on_the_target_objective(tmp_path, capsys):
    """--objective-returns reads the actor of a finished run's last checkpoint and plays it on
    the target objective's env: with the actor's last layer set to full torque it returns what a
    full-torque policy returns there; the result lands in the run's JSON and its summary row."""
    import torch
    from torchrl_lcbt.envs import make_env
    from torchrl_lcbt.trainers.checkpoint import load_checkpoint, save_checkpoint
    from torchrl_lcbt.trainers.cli import main
    from torchrl_lcbt.trainers.policy_file import save_linear_target_policy

    task = make_env("pendulum", seed=0)
    target = tmp_path / "still.pt"
    save_linear_target_policy(target, torch.zeros(1, 3), torch.zeros(1), task, "pendulum")
    run_dir = tmp_path / "runs" / "pendulum-td3-random-s0"
    argv = ["--algo", "td3", "--env", "pendulum", "--attack", "random", *TINY_FLAGS]
    assert main([*argv, "--target", str(target), "--out", str(run_dir)]) == 0
    capsys.readouterr()
    state = load_checkpoint(run_dir / "checkpoint.pt")
    loss = state["modules"]["loss"]
    last = sorted(k for k in loss if k.startswith(beyond._ACTOR_PREFIX) and k.endswith("weight"))[
        -1
    ]
    loss[last].zero_()
    loss[last.replace("weight", "bias")].fill_(50.0)  # 2 tanh(50): full torque, whatever the state
    save_checkpoint(state, run_dir / "checkpoint.pt")
    measured = beyond.objective_return(run_dir, episodes=2)
    spin = make_env("pendulum", constrained=True, seed=0)
    expected = []
    for episode in range(2):
        spin.set_seed(episode)
        data = spin.rollout(200, lambda td: td.set("action", torch.full((1,), 2.0)))
        expected.append(float(data["next", "reward"].sum()))
    assert measured["objective_return_frames"] == 40
    assert abs(measured["objective_return"] - sum(expected) / 2) < 1e-4
    results = tmp_path / "results"
    (results / "runs").mkdir(parents=True)
    run = dict(_run("random", 0, 0.5, 3), env="pendulum", name="pendulum-td3-random-s0", frames=40)
    (results / "runs" / "pendulum-td3-random-s0.json").write_text(json.dumps(run))
    assert beyond.add_objective_returns(tmp_path / "runs", results, 2) == ["pendulum-td3-random-s0"]
    stored = json.loads((results / "runs" / "pendulum-td3-random-s0.json").read_text())
    assert stored["objective_return"] == measured["objective_return"]
    (row,) = [r for r in beyond.summarize(results) if r["env"] == "pendulum" and "status" not in r]
    assert row["objective_return"] == measured["objective_return"]
    assert "return (target objective)" in beyond.table("pendulum", results)
    with pytest.raises(ValueError, match="only DDPG/TD3 actors"):
        config = json.loads((run_dir / "config.json").read_text())
        (run_dir / "config.json").write_text(json.dumps(dict(config, algo="ppo")))
        beyond.objective_return(run_dir)
