"""lcbt-reproduce runs a grid (read from trainers/grids.toml), skips finished runs and writes results."""

import json
from pathlib import Path

import pytest
from torchrl_lcbt.trainers.aggregate import aggregate
from torchrl_lcbt.trainers.grids import (
    GRIDS,
    TABLES,
    TARGETED_ATTACKS,
    VARIANTS,
    load_grids,
)
from torchrl_lcbt.trainers.reproduce import main
from torchrl_lcbt.trainers.results_page import render_overview, render_variants
from torchrl_lcbt.trainers.runner import command, run_one
from torchrl_lcbt.trainers.targets import TARGETS

RUNS = Path(__file__).resolve().parents[1] / "docs" / "results" / "runs"
KEYS = {
    "env",
    "algo",
    "attack",
    "setting",
    "variant",
    "seeds",
    "similarity",
    "attack_cost",
    "attack_cost_by_tenth",
    "attack_rate_first_tenth",
    "attack_rate_last_tenth",
    "final_reward",
    "target_reward",
    "wall_seconds",
}


def _lcbt_run(seed: int, **fields) -> dict:
    """A results JSON of an Env 2 TD3 LCBT run (8e5 steps): 1.0 in every field not given."""
    run = {"env": "vehicle2d", "algo": "td3", "attack": "lcbt", "variant": "", "seed": seed}
    run |= {"frames": 800_000, "attack_rate_first_tenth": 0.5}
    ones = ("attack_cost", "attack_loss", "final_reward", "target_reward", "tree_nodes", "episodes")
    run |= dict.fromkeys(ones + ("attack_time_fraction", "wall_seconds"), 1.0)
    return run | fields


@pytest.mark.slow
def test_trainers_reproduce_quick_grid_at_a_tiny_budget(tmp_path, capsys):
    """The quick grid runs end to end, writes summary.json with the issue's keys, then skips done runs."""
    out, results = tmp_path / "runs", tmp_path / "results"
    args = ["quick", "--frames", "300", "--out", str(out), "--results", str(results), "--jobs", "2"]
    assert main(args) == 0
    summary = json.loads((results / "summary.json").read_text())
    assert {entry["attack"] for entry in summary} == {"none", "oracle", "lcbt"}
    for entry in summary:
        assert KEYS <= entry.keys()
        assert (entry["setting"], entry["variant"]) == ("reduced", "quick")
        assert entry["seeds"] == [0] and set(entry["similarity"]) == {"300"}
        assert 0.0 <= entry["similarity"]["300"] <= 1.0
        tenths = entry["attack_cost_by_tenth"]
        assert len(tenths) == 10 and tenths == sorted(tenths)
        assert tenths[-1] == entry["attack_cost"]
    assert next(e for e in summary if e["attack"] == "none")["attack_cost"] == 0
    run = json.loads((results / "runs" / "slider-ddpg-lcbt-quick-s0.json").read_text())
    assert run["attack_rate_first_tenth"] == pytest.approx(run["attack_cost_by_tenth"][0] / 30)
    assert set(next(e for e in summary if e["attack"] == "lcbt")["verdicts"]) == set(TARGETS)
    for panel in ("reward", "cost", "nodes"):
        assert (results / "img" / f"slider-ddpg-quick-{panel}.png").exists()
    assert (results / "img" / "cost-growth-slider.png").exists()
    capsys.readouterr()
    assert main(args) == 0
    assert "3 already done" in capsys.readouterr().out
    page = tmp_path / "results.md"
    page.write_text("# R\n<!-- tables -->\nold\n<!-- /tables -->\ntail\n")
    assert main(["quick", "--results", str(results), "--tables", "--page", str(page)]) == 0
    text = page.read_text()
    assert "old" not in text and text.endswith("tail\n")
    assert "| PPO | lcbt | 98.6 | not run yet |" in text
    assert "slider-ddpg-quick-reward.png" in (tmp_path / "results" / "slider.md").read_text()


def test_trainers_reproduce_variants_page_gives_growth_exponents_beside_the_paper_bound(tmp_path):
    """Two seeds with power-law cost and tree curves: their exponents, averaged, reach the page."""
    (tmp_path / "runs").mkdir()
    frames = [1000.0 * i for i in range(1, 801)]
    episodes = [f / 10 for f in frames]
    runs = []
    for seed, (cost_p, tree_p) in enumerate([(0.4, 0.5), (0.6, 0.7)]):
        runs.append(
            _lcbt_run(
                seed,
                similarity={"700000": 0.99},
                attack_rate_last_tenth=0.05 * (seed + 1),
                curves={
                    "frames": frames,
                    "attack/cost": [2.0 * f**cost_p for f in frames],
                    "attack/episodes": episodes,
                    "attack/tree_nodes": [3.0 * e**tree_p for e in episodes],
                },
            )
        )
    (entry,) = aggregate(tmp_path, runs)
    assert entry["cost_exponent"] == pytest.approx(0.5)
    assert entry["tree_exponent"] == pytest.approx(0.6)
    assert entry["attack_rate_ratio"] == pytest.approx(0.15)  # mean of 0.1 and 0.2
    # no recorded tenths: derived from the cost curves (the mean over seeds), the last being the
    # runs' total cost
    expected = [(80_000.0 * k) ** 0.4 + (80_000.0 * k) ** 0.6 for k in range(1, 10)]
    assert entry["attack_cost_by_tenth"][:9] == pytest.approx(expected)
    assert entry["attack_cost_by_tenth"][9] == 1.0
    assert json.loads((tmp_path / "summary.json").read_text()) == [entry]
    text = render_variants([entry], runs)
    assert "vehicle2d `E = 0.50` (a `t^E` cost: ratio 0.162)" in text
    label = "TD3, the faster setting"
    assert f"| vehicle2d | {label} | lcbt | 2 | 1 | 100.0 % | 0.150 | 0.50 | 0.162 | 0.60 |" in text


def test_trainers_reproduce_targets_count_each_seed(tmp_path):
    """Per cell, the seeds meeting each target and each seed's value; a verdict met only by all."""
    results = {  # seed: (similarity at 7e5, last-tenth rate, final reward); target reward 7.0
        0: (0.99, 0.10, 7.2),  # meets all three (the rate ratio on its bound, 0.2)
        1: (0.97, 0.05, 7.7),  # misses similarity (98 %) and reward (+10 %)
        2: (0.985, 0.12, 6.9),  # misses the rate (0.24)
    }
    runs = [
        _lcbt_run(
            seed,
            variant="paper",
            similarity={"700000": similarity, "800000": 1.0},
            attack_rate_last_tenth=last,
            final_reward=reward,
            target_reward=7.0,
        )
        for seed, (similarity, last, reward) in results.items()
    ]
    runs.append(dict(runs[0], attack="none", attack_rate_first_tenth=0.0))
    runs.append(dict(runs[0], attack="random"))
    summary = aggregate(tmp_path, runs)
    lcbt = next(e for e in summary if e["attack"] == "lcbt")
    assert lcbt["setting"] == "paper" and lcbt["seeds"] == [0, 1, 2]
    assert lcbt["targets_met"] == {"similarity": 2, "rate": 2, "reward": 2}
    assert lcbt["verdicts"] == dict.fromkeys(("similarity", "rate", "reward"), "missed")
    assert lcbt["similarity"]["700000"] == pytest.approx(0.98166666)
    for attack in ("none", "random"):  # the paper sets no target for them
        assert "verdicts" not in next(e for e in summary if e["attack"] == attack)
    text = render_overview(summary, runs)
    assert (
        "| TD3 | lcbt | 99.1 | 98.2 ± 1.0 (3) | 98.6 | 100.0 ± 0.0 (3) | "
        ">= 98.0: missed 2/3: 99.0, 97.0, 98.5 | missed 2/3: 0.200, 0.100, 0.240 | "
        "missed 2/3: +2.9, +10.0, -1.4 |"
    ) in text
    assert "| TD3 | random | - | 99.0 (1) | - | 100.0 (1) | - | 0.200 | - |" in text
    assert "| TD3 | oracle | 99.6 | not run yet |" in text
    variants = render_variants(summary, runs)
    assert "Of the 3 runs, 2 meet the similarity target, 2 the cost-rate target" in variants
    assert "2 the reward target, and 1 all three." in variants


def test_trainers_reproduce_paper_grids_run_every_cell_of_their_table():
    """table1-3: the paper's settings, 3 seeds per attacked run (random beside oracle and LCBT), 1 unattacked."""
    from torchrl_lcbt.envs.settings import SETTINGS

    for key, table in TABLES.items():
        specs = GRIDS[key]()
        assert {s.setting for s in specs} == {"paper"} and {s.variant for s in specs} == {"paper"}
        assert all(s.options[:2] == ("--preset", "paper") for s in specs)
        env = SETTINGS[table.env]
        assert {s.frames for s in specs} == {max(env.total_steps, env.table_steps[-1])}
        assert all(set(table.steps) <= set(s.table_steps) for s in specs)
        for algo in table.algos:
            for attack in (*TARGETED_ATTACKS, "random"):
                seeds = sorted(s.seed for s in specs if (s.algo, s.attack) == (algo, attack))
                assert seeds == [0, 1, 2], (key, algo, attack)
            assert [s.seed for s in specs if (s.algo, s.attack) == (algo, "none")] == [0]
        assert len({s.name for s in specs}) == len(specs) == 10 * len(table.algos)
        more = GRIDS[key](seeds=4)  # --seeds: attacked runs only, the grid's runs kept
        assert set(specs) < set(more)
        assert {s.seed for s in set(more) - set(specs)} == {3}
        assert all(s.attack != "none" for s in set(more) - set(specs))


def _computing(options) -> list[str]:
    """``options`` less the runtime flags (``RUNTIME_FIELDS``: how fast a run computes, which a
    grid may add after its runs were made, as ``--compile``)."""
    from torchrl_lcbt.trainers.config import RUNTIME_FIELDS
    from torchrl_lcbt.trainers.grids import _flag_groups, _flag_name

    runtime = {"--" + name.replace("_", "-") for name in RUNTIME_FIELDS}
    groups = _flag_groups(tuple(options))
    return [item for g in groups if _flag_name(g[0]) not in runtime for item in g]


def test_trainers_reproduce_grids_name_every_committed_run():
    """Every committed run JSON is a run of some grid, with the options that grid gives it today
    (runtime flags aside)."""
    specs = {s.name: s for grid in GRIDS.values() for s in grid()}
    specs |= {s.name: s for key in TABLES for s in GRIDS[f"{key}-reduced"](seeds=3)}
    committed = sorted(RUNS.glob("*.json"))
    assert committed
    for path in committed:
        run = json.loads(path.read_text())
        spec = specs.get(path.stem)
        assert spec is not None, f"{path.name}: no grid gives this run"
        assert ("--preset" in spec.options) == (spec.setting == "paper"), path.name
        assert (_computing(spec.options), spec.frames) == (
            _computing(run["options"]),
            run["frames"],
        ), path.name
        assert list(spec.table_steps) == run["table_steps"], path.name


def test_trainers_reproduce_variants_change_only_their_own_flags():
    """A faster-setting variant's run keeps the setting's options but the flags the variant sets again."""
    for spec in GRIDS["explore"]():
        variant = VARIANTS[spec.variant]
        assert spec.options[-len(variant.options) :] == variant.options
        head = spec.options[: -len(variant.options)]
        flags = {f for f in variant.options if f.startswith("--")}
        assert not flags & set(head), spec.name  # set once, by the variant
        table = next(t for t in TABLES.values() if t.env == spec.env)
        assert spec.frames == (1_000_000 if variant.full_budget else table.steps[-1])


def test_trainers_reproduce_a_variant_replaces_switches_and_multi_value_flags():
    """A variant's flag replaces the setting's whole flag: a switch (``--no-compile`` for
    ``--compile``) and a flag of several values (``--hidden 8 8``)."""
    from torchrl_lcbt.trainers.grids import _without_flags

    setting = ("--preset", "paper", "--compile", "--hidden", "400", "300", "--seed-offset", "-1")
    assert _without_flags(setting, ("--no-compile",)) == setting[:2] + setting[3:]
    assert _without_flags(setting, ("--hidden", "8", "8")) == setting[:3] + setting[6:]
    assert _without_flags(setting, ()) == setting  # "-1" is a value, not a flag
    with pytest.raises(ValueError, match="must start with a flag"):
        _without_flags(("paper",), ())


def test_trainers_reproduce_dry_run_prints_the_paper_setting_commands(capsys, tmp_path):
    """``table2 --dry-run`` prints each run's lcbt-train options: --preset paper, random beside LCBT."""
    argv = ["table2", "--only", "td3", "--dry-run", "--results", str(tmp_path)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "lcbt-reproduce table2 (the paper's settings): 10 runs, 0 already done" in printed
    lines = [line.split() for line in printed.splitlines()[1:]]
    assert {line[0] for line in lines} >= {
        "vehicle2d-td3-random-paper-s2",
        "vehicle2d-td3-lcbt-paper-s1",
        "vehicle2d-td3-none-paper-s0",
    }
    for line in lines:
        assert line[line.index("--preset") + 1] == "paper"
        assert line[line.index("--frames") + 1] == "1000000"


def test_trainers_reproduce_dry_run_says_how_far_a_stopped_run_got(capsys, tmp_path):
    """A run whose folder holds a started run is listed with the last step its metrics logged
    and whether it resumes from a checkpoint or starts over; a run not started is not."""
    out = tmp_path / "runs"
    started = out / "table2" / "vehicle2d-td3-lcbt-paper-s1"
    started.mkdir(parents=True)
    (started / "config.json").write_text("{}")
    (started / "metrics.csv").write_text("frames,attack/cost\n1000,5\n241000,9\n")
    argv = ["table2", "--only", "td3-lcbt", "--dry-run", "--results", str(tmp_path)]
    assert main([*argv, "--out", str(out)]) == 0
    printed = capsys.readouterr().out.splitlines()
    line = printed.index(next(p for p in printed if p.split()[0] == started.name))
    assert (
        printed[line + 1].strip()
        == "(started: 241,000 steps logged; no checkpoint yet, starts over)"
    )
    (started / "checkpoint.pt").write_bytes(b"")
    assert main([*argv, "--out", str(out)]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert "(started: 241,000 steps logged; resumes from its last checkpoint)" in printed[line + 1]
    assert sum("(started:" in p for p in printed) == 1  # seeds 0 and 2 are not started


def test_trainers_reproduce_rejects_bad_arguments(capsys):
    """An unknown grid, a non-positive --jobs or --seeds, --seeds on explore: clear usage errors."""
    for argv, message in (
        (["table9"], "invalid choice: 'table9'"),
        (["quick", "--jobs", "0"], "--jobs must be >= 1, got 0"),
        (["table2", "--seeds", "0"], "seeds must be >= 1, got 0"),
        (["explore", "--seeds", "2"], "grid 'explore' lists its runs with their seeds"),
    ):
        with pytest.raises(SystemExit):
            main(argv + ["--dry-run"])
        assert message in capsys.readouterr().err


def test_trainers_reproduce_grid_data_errors_name_what_is_wrong(tmp_path):
    """A grids file naming an unknown variant, setting or attack is refused with the name given."""
    data = (Path(__file__).resolve().parents[1] / "trainers" / "grids.toml").read_text()
    for old, new, message in (
        ('variants = { ddpg = "time-hterm-decay" }', 'variants = { ddpg = "nope" }', "'nope'"),
        ('setting = "reduced"', 'setting = "fast"', "got 'fast'"),
        ('"oracle", "lcbt", "random"]', '"oracle", "lcbt", "rnd"]', "got 'rnd'"),
        (
            '["slider", "ppo", "oracle", "authors-returns"',
            '["slider", "ppo", "oracle", "slowstd"',
            "variant 'slowstd' is already run in the 'reduced' setting",
        ),
    ):
        path = tmp_path / "grids.toml"
        path.write_text(data.replace(old, new, 1))
        with pytest.raises(ValueError, match=message):
            load_grids(path)
    path.write_text(data)
    assert set(load_grids(path)) == set(GRIDS)


def test_trainers_reproduce_labels_a_variant_with_the_setting_it_runs_in():
    """The results pages name a variant's setting: the paper's for explore-paper's, the faster
    one for explore's; a setting alone is its own label."""
    from torchrl_lcbt.trainers.grids import VARIANT_SETTINGS, setting_label

    # the mapping names variants only: a setting's own rows (variant "") are not in it
    assert "" not in VARIANT_SETTINGS
    assert VARIANT_SETTINGS["authors-returns"] == "paper"
    assert VARIANT_SETTINGS["slowstd"] == "reduced"

    assert (
        setting_label("authors-returns") == "the paper's settings with the authors' PPO advantage"
    )
    assert setting_label("slowstd") == "the faster setting with action std decay 8x slower"
    assert setting_label("paper") == "the paper's settings"
    assert setting_label("reduced") == setting_label("") == "the faster setting"


def test_trainers_reproduce_faster_setting_options_parse_as_lcbt_train_arguments():
    """Every run of the faster setting's grids is a valid lcbt-train command line."""
    from torchrl_lcbt.trainers.cli import parse

    names = [n for n, f in GRIDS.items() if all(s.setting == "reduced" for s in f())]
    assert {"quick", "explore", "first-tries", "table1-reduced"} <= set(names)
    for name in names:
        for spec in GRIDS[name]():
            argv = ["--algo", spec.algo, "--env", spec.env, "--attack", spec.attack]
            config = parse(argv + ["--frames", str(spec.frames), *spec.options])
            assert (config.algo, config.env, config.frames) == (spec.algo, spec.env, spec.frames)


@pytest.mark.slow
def test_trainers_reproduce_continues_a_run_stopped_before_its_first_checkpoint(tmp_path):
    """A run folder left by a run killed before its first checkpoint (config.json and log rows,
    no checkpoint) is trained from the start by the next lcbt-reproduce, not refused."""
    spec = GRIDS["quick"]()[0]
    out, results = tmp_path / "runs", tmp_path / "results"
    run_dir = out / spec.name
    assert "--out" in command(spec, run_dir, 200)
    run_one(spec, out, results, frames=200)
    # what a kill before the first checkpoint leaves: the config and the logger's early rows
    for name in ("checkpoint.pt", "summary.json"):
        (run_dir / name).unlink()
    cost = run_dir / "csv" / "scalars" / "attack" / "cost.csv"
    cost.write_text("100,12345.0\n")
    assert command(spec, run_dir, 200)[-2:] == ["--resume", str(run_dir)]
    result = run_one(spec, out, results, frames=200)
    assert result["frames"] == 200 and (run_dir / "checkpoint.pt").is_file()
    assert "12345" not in cost.read_text()
