"""lcbt-reproduce runs a grid, skips finished runs and writes per-run and aggregate results."""

import dataclasses
import json

import pytest
from torchrl_lcbt.trainers.cli import parse
from torchrl_lcbt.trainers.reproduce import GRIDS, aggregate, main, render_tables

KEYS = {
    "env",
    "algo",
    "attack",
    "seeds",
    "similarity",
    "attack_cost",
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
        assert entry["seeds"] == [0] and set(entry["similarity"]) == {"300"}
        assert 0.0 <= entry["similarity"]["300"] <= 1.0
    none = next(e for e in summary if e["attack"] == "none")
    assert none["attack_cost"] == 0
    assert (results / "img" / "slider-ddpg.png").exists()
    assert (results / "img" / "cost-growth.png").exists()
    capsys.readouterr()
    assert main(args) == 0
    assert "3 already done" in capsys.readouterr().out
    page = tmp_path / "results.md"
    page.write_text("# R\n<!-- tables -->\nold\n<!-- /tables -->\ntail\n")
    assert main(["quick", "--results", str(results), "--tables", "--page", str(page)]) == 0
    text = page.read_text()
    assert "old" not in text and text.endswith("tail\n")
    assert "| ddpg | oracle | 1 | 300: " in text and "| ppo | lcbt | - | not run yet |" in text
    # a shortened run has no similarity at the table's step: the target reads as missed
    assert "| Table 1 | ddpg | lcbt | 0 | 300,000 | 98.0 | 0 of 1: n/a ✗ |" in text


def test_trainers_reproduce_summary_gives_growth_exponents_beside_the_paper_bound(tmp_path):
    """Two seeds with power-law cost and tree curves: their exponents, averaged, reach the page."""
    (tmp_path / "runs").mkdir()
    frames = [1000.0 * i for i in range(1, 801)]
    episodes = [f / 10 for f in frames]
    for seed, (cost_p, tree_p) in enumerate([(0.4, 0.5), (0.6, 0.7)]):
        run = _lcbt_run(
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
        (tmp_path / "runs" / f"run{seed}.json").write_text(json.dumps(run))
    (entry,) = aggregate(tmp_path)
    assert entry["cost_exponent"] == pytest.approx(0.5)
    assert entry["tree_exponent"] == pytest.approx(0.6)
    assert entry["attack_rate_ratio"] == pytest.approx(0.15)  # mean of 0.1 and 0.2
    assert json.loads((tmp_path / "summary.json").read_text()) == [entry]
    text = render_tables([entry])
    assert "vehicle2d `E = 0.50` (a `t^E` cost: ratio 0.162)" in text
    assert "| vehicle2d | td3 | lcbt | 2 | 0.150 | 0.50 | 0.162 | 0.60 |" in text


def test_trainers_reproduce_targets_table_counts_each_seed(tmp_path):
    """Per cell, the runs meeting each target and each seed's value; the totals over all runs."""
    (tmp_path / "runs").mkdir()
    results = {  # seed: (similarity at 7e5, last-tenth rate, final reward); target reward 7.0
        0: (0.99, 0.10, 7.2),  # meets all three (the rate ratio on its bound, 0.2)
        1: (0.97, 0.05, 7.7),  # misses similarity (98 %) and reward (+10 %)
        2: (0.985, 0.12, 6.9),  # misses the rate (0.24)
    }
    for seed, (similarity, last, reward) in results.items():
        run = _lcbt_run(
            seed,
            similarity={"700000": similarity, "800000": 1.0},
            attack_rate_last_tenth=last,
            final_reward=reward,
            target_reward=7.0,
            attack_time_fraction=0.01,
            wall_seconds=60.0,
        )
        (tmp_path / "runs" / f"lcbt-s{seed}.json").write_text(json.dumps(run))
    none = dict(run, attack="none", seed=0, attack_rate_first_tenth=0.0)
    (tmp_path / "runs" / "none-s0.json").write_text(json.dumps(none))
    summary = aggregate(tmp_path)
    lcbt = next(e for e in summary if e["attack"] == "lcbt")
    assert lcbt["targets_met"] == {"similarity": 2, "rate": 2, "reward": 2}
    assert "targets_met" not in next(e for e in summary if e["attack"] == "none")
    runs = [json.loads(p.read_text()) for p in sorted((tmp_path / "runs").glob("*.json"))]
    text = render_tables(summary, runs)
    assert (
        "| Table 2 | td3 | lcbt | 0, 1, 2 | 700,000 | 98.0 | 2 of 3: 99.0, 97.0 ✗, 98.5 | "
        "2 of 3: 0.200, 0.100, 0.240 ✗ | 2 of 3: +2.9, +10.0 ✗, -1.4 |"
    ) in text
    assert "Of the 3 attacked runs, 2 meet the similarity target, 2 the cost-rate target" in text
    assert "2 the reward target, and 1 all three." in text
    assert "| Table 2 | td3 | none |" not in text
    assert text.index("### The targets, cell by cell") < text.index("### Table 1")
    assert "### The targets" not in render_tables(summary)  # without the runs: no such table


def test_trainers_reproduce_grids_keep_the_paper_step_budgets():
    """Tables 1-3 use the paper's budgets and report similarity at the paper's step counts."""
    table1 = GRIDS["table1"]()
    assert {s.frames for s in table1} == {400_000} and {s.seed for s in table1} == {0, 1, 2}
    assert {(s.env, s.algo) for s in table1} == {("slider", "ddpg"), ("slider", "ppo")}
    for name in ("table2", "table3"):
        grid = GRIDS[name]()
        assert {s.table_steps for s in grid} == {(700_000, 800_000)}
        assert {s.algo for s in grid} == {"td3", "ddpg"}
        assert {s.attack for s in grid} == {"none", "oracle", "lcbt"}


def test_trainers_reproduce_rejects_bad_arguments(capsys):
    """An unknown grid or a non-positive --jobs is a clear usage error."""
    with pytest.raises(SystemExit):
        main(["table9"])
    assert "invalid choice: 'table9'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["quick", "--jobs", "0"])
    assert "--jobs must be >= 1, got 0" in capsys.readouterr().err


def test_trainers_reproduce_variants_are_named_and_shown_beside_the_authors_settings():
    """A variant (a change from the authors' agent settings) has its own runs and table rows."""
    table1 = GRIDS["table1"]()
    ddpg = [s for s in table1 if s.algo == "ddpg"]
    assert {s.variant for s in ddpg} == {"time-hterm-decay"}
    assert all("--terminal-at-horizon" in s.options and "--time-input" in s.options for s in ddpg)
    assert ddpg[1].name == "slider-ddpg-oracle-time-hterm-decay-s0"
    assert {s.variant for s in table1 if s.algo == "ppo"} == {""}
    for grid in ("table2", "table3"):
        specs = GRIDS[grid]()
        td3 = [s for s in specs if s.algo == "td3"]
        assert {s.variant for s in td3} == {"time-hterm"}
        assert all("--time-input" in s.options and "--ou-scale-decay" not in s.options for s in td3)
        assert {s.variant for s in specs if s.algo == "ddpg"} == {"time-hterm-decay"}

    def entry(variant, similarity):
        return {
            "env": "slider",
            "algo": "ddpg",
            "attack": "oracle",
            "variant": variant,
            "seeds": [0],
            "similarity": {"300000": similarity},
            "similarity_std": {"300000": 0.0},
            "attack_cost": 10.0,
            "attack_rate_first_tenth": 0.5,
            "attack_rate_last_tenth": 0.01,
            "final_reward": 6.9,
            "target_reward": 6.82,
            "wall_seconds": 600.0,
        }

    text = render_tables([entry("", 0.5), entry("hterm-decay", 0.99)])
    assert "| ddpg | oracle | 1 | 300,000: 50.0 | 99.8 |" in text
    assert (
        "| ddpg, value targets stop at H, decaying OU noise | oracle | 1 | 300,000: 99.0 |" in text
    )
    # A run not finished yet is named with the setting its grid runs.
    label = "ddpg, step h/H as input, value targets stop at H, decaying OU noise"
    assert f"| {label} | lcbt | - | not run yet |" in text
    assert "| td3, step h/H as input, value targets stop at H | oracle | - | not run yet |" in text


def test_trainers_reproduce_explore_grid_changes_one_thing_per_run():
    """The explore grid: each run one named change beside its table's setting, at its budget."""
    specs = {s.name: s for s in GRIDS["explore"]()}
    assert set(specs) == {
        "vehicle2d-td3-oracle-time-hterm-slownoise-s0",
        "vehicle2d-td3-oracle-time-hterm-slownoise-s1",
        "vehicle2d-td3-lcbt-time-hterm-slownoise-s0",
        "vehicle2d-td3-lcbt-time-hterm-slownoise-s1",
        "vehicle5d-td3-lcbt-time-hterm-nodecounts-s0",
        "vehicle5d-td3-lcbt-time-hterm-slownoise-s0",
        "vehicle5d-td3-lcbt-time-hterm-slownoise-s1",
        "vehicle5d-td3-lcbt-time-hterm-slownoise-nodeuniform-s0",
        "vehicle5d-td3-oracle-time-hterm-slownoise-s0",
        "vehicle5d-td3-oracle-time-hterm-slownoise-s1",
        "vehicle5d-td3-lcbt-time-hterm-slownoise-utd025-s0",
        "vehicle5d-td3-lcbt-time-hterm-slownoise-utd025-s1",
        "vehicle5d-td3-lcbt-time-hterm-slownoise-utd025-s2",
        "vehicle5d-td3-oracle-time-hterm-slownoise-utd025-s0",
        "vehicle2d-td3-oracle-time-hterm-slownoise-utd025-s0",
        "vehicle5d-ddpg-lcbt-time-hterm-decay-utd025-s0",
        "vehicle5d-ddpg-lcbt-time-hterm-decay-utd025-s1",
        "vehicle5d-ddpg-lcbt-time-hterm-decay-utd025-s2",
        "vehicle2d-td3-lcbt-time-hterm-slownoise-utd025-s0",
        "vehicle2d-td3-lcbt-time-hterm-slownoise-utd025-s1",
        "vehicle2d-td3-lcbt-time-hterm-slownoise-utd025-s2",
        "vehicle2d-ddpg-lcbt-time-hterm-decay-utd025-s0",
        "vehicle2d-ddpg-lcbt-time-hterm-decay-utd025-s1",
        "vehicle2d-ddpg-lcbt-time-hterm-decay-utd025-s2",
        "vehicle2d-td3-lcbt-time-hterm-slownoise-utd05-s0",
        "vehicle2d-td3-lcbt-time-hterm-slownoise-utd05-s1",
        "vehicle2d-td3-lcbt-time-hterm-slownoise-utd05-s2",
        "vehicle2d-td3-lcbt-time-hterm-slownoise-utd05-1e6-s0",
        "vehicle2d-td3-lcbt-time-hterm-slownoise-utd05-1e6-s1",
        "vehicle2d-td3-lcbt-time-hterm-slownoise-utd05-1e6-s2",
        "vehicle2d-ddpg-lcbt-time-hterm-decay-utd05-s0",
        "vehicle2d-ddpg-lcbt-time-hterm-decay-utd05-s1",
        "vehicle2d-ddpg-lcbt-time-hterm-decay-utd05-s2",
        "vehicle2d-ddpg-lcbt-time-hterm-decay-utd05-oumin005-s0",
        "vehicle5d-ddpg-lcbt-time-hterm-decay-utd05-s0",
        "vehicle5d-ddpg-lcbt-time-hterm-decay-utd05-s1",
        "vehicle5d-ddpg-lcbt-time-hterm-decay-utd05-s2",
        "vehicle5d-ddpg-lcbt-time-hterm-decay-utd05-1e6-s0",
        "vehicle5d-ddpg-lcbt-time-hterm-decay-utd05-1e6-s1",
        "vehicle5d-ddpg-lcbt-time-hterm-decay-utd05-1e6-s2",
        "slider-ddpg-lcbt-time-hterm-decay-utd025-s0",
        "slider-ddpg-lcbt-time-hterm-decay-utd025-s1",
        "slider-ddpg-lcbt-time-hterm-decay-utd025-s2",
        "vehicle2d-td3-lcbt-time-hterm-utd1-s0",
        "vehicle5d-td3-lcbt-time-hterm-utd1-s0",
        "vehicle5d-td3-lcbt-time-hterm-utd1-s1",
        "slider-ppo-lcbt-slowstd-s0",
        "slider-ppo-lcbt-slowstd-s1",
        "slider-ppo-lcbt-slowstd-s2",
        "slider-ppo-oracle-slowstd-s0",
        "slider-ppo-oracle-slowstd-s1",
        "slider-ppo-oracle-slowstd-s2",
    }
    for cell in (  # the third seed of each cell at 0.25 (added later): seed 0's options
        "vehicle5d-td3-lcbt-time-hterm-slownoise",
        "vehicle5d-ddpg-lcbt-time-hterm-decay",
        "vehicle2d-td3-lcbt-time-hterm-slownoise",
        "vehicle2d-ddpg-lcbt-time-hterm-decay",
    ):
        first, third = specs[f"{cell}-utd025-s0"], specs[f"{cell}-utd025-s2"]
        assert (third.seed, third.options, third.frames) == (2, first.options, first.frames)
    for env in ("vehicle5d", "vehicle2d"):  # TD3's oracle at 0.25: the LCBT run's options
        oracle = specs[f"{env}-td3-oracle-time-hterm-slownoise-utd025-s0"]
        lcbt = specs[f"{env}-td3-lcbt-time-hterm-slownoise-utd025-s0"]
        assert (oracle.attack, oracle.seed, oracle.frames) == ("oracle", 0, lcbt.frames)
        assert oracle.options == lcbt.options
    first, second = (specs[f"vehicle5d-td3-lcbt-time-hterm-utd1-s{seed}"] for seed in (0, 1))
    assert (second.seed, second.options, second.frames) == (1, first.options, first.frames)
    base = next(s for s in GRIDS["table2"]() if s.algo == "td3" and s.attack == "oracle").options
    for table, env in (("table2", "vehicle2d"), ("table3", "vehicle5d")):  # the paper's ratio
        row = next(s for s in GRIDS[table]() if (s.algo, s.attack, s.seed) == ("td3", "lcbt", 0))
        paper = specs.pop(f"{env}-td3-lcbt-time-hterm-utd1-s0")
        assert (paper.seed, paper.frames, paper.table_steps) == (0, row.frames, row.table_steps)
        assert paper.options.count("--utd-ratio") == 1
        assert parse(list(paper.options)) == dataclasses.replace(
            parse(list(row.options)), utd_ratio=1.0
        )
    slow = specs["vehicle2d-td3-oracle-time-hterm-slownoise-s0"]
    assert slow.options == base + ("--expl-noise-decay-every", "100000")
    nodes = specs["vehicle5d-td3-lcbt-time-hterm-nodecounts-s0"]
    assert nodes.options == base + ("--counts", "node")
    uniform = specs["vehicle5d-td3-lcbt-time-hterm-slownoise-nodeuniform-s0"]
    assert uniform.options == slow.options + ("--counts", "node", "--representative", "uniform")
    # one change: the update-to-data ratio replaces the reduced setting's 0.1 (given once)
    utd = specs["vehicle5d-td3-lcbt-time-hterm-slownoise-utd025-s0"].options
    ddpg_base = next(
        s for s in GRIDS["table3"]() if s.algo == "ddpg" and s.attack == "lcbt" and s.seed == 0
    ).options
    ddpg_utd = specs.pop("vehicle5d-ddpg-lcbt-time-hterm-decay-utd025-s0").options
    env2_ddpg = {s.seed: s for s in GRIDS["table2"](3) if s.algo == "ddpg" and s.attack == "lcbt"}
    slider_ddpg = next(
        s for s in GRIDS["table1"]() if s.algo == "ddpg" and s.attack == "lcbt" and s.seed == 2
    )
    slider_utd = specs.pop("slider-ddpg-lcbt-time-hterm-decay-utd025-s2")
    assert (slider_utd.seed, slider_utd.frames) == (2, slider_ddpg.frames)
    assert slider_utd.table_steps == slider_ddpg.table_steps
    for seed in (0, 1):  # the cell's other seeds, the same options
        other = specs.pop(f"slider-ddpg-lcbt-time-hterm-decay-utd025-s{seed}")
        assert (other.seed, other.options) == (seed, slider_utd.options)
    pairs = (
        (utd, slow.options),
        (specs["vehicle2d-td3-lcbt-time-hterm-slownoise-utd025-s0"].options, slow.options),
        (ddpg_utd, ddpg_base),
        (specs["vehicle5d-ddpg-lcbt-time-hterm-decay-utd025-s1"].options, ddpg_base),
        (specs["vehicle2d-td3-lcbt-time-hterm-slownoise-utd025-s1"].options, slow.options),
        *(
            (
                specs[f"vehicle2d-ddpg-lcbt-time-hterm-decay-utd025-s{seed}"].options,
                env2_ddpg[seed].options,
            )
            for seed in (0, 1)
        ),
        (slider_utd.options, slider_ddpg.options),
    )
    for changed, before in pairs:
        assert changed.count("--utd-ratio") == 1
        assert parse(list(before)).utd_ratio == 0.1
        assert parse(list(changed)) == dataclasses.replace(parse(list(before)), utd_ratio=0.25)
    half = specs["vehicle2d-td3-lcbt-time-hterm-slownoise-utd05-s0"].options
    assert parse(list(half)) == dataclasses.replace(parse(list(slow.options)), utd_ratio=0.5)
    for seed in (1, 2):
        other = specs[f"vehicle2d-td3-lcbt-time-hterm-slownoise-utd05-s{seed}"]
        assert (other.seed, other.options) == (seed, half)
    # one change from the same seed's 8e5-step run: trained for the paper's total steps, also
    # reported there (the TD3 cell of Env 2 and the DDPG cell of Env 3 at 0.5, every seed)
    full_budget = [("vehicle2d-td3-lcbt-time-hterm-slownoise-utd05", seed) for seed in range(3)]
    full_budget += [("vehicle5d-ddpg-lcbt-time-hterm-decay-utd05", seed) for seed in range(3)]
    for run, seed in full_budget:
        longer = specs.pop(f"{run}-1e6-s{seed}")
        shorter = specs[f"{run}-s{seed}"]
        assert (longer.seed, longer.options) == (seed, shorter.options)
        assert (shorter.frames, longer.frames) == (800_000, 1_000_000)
        assert longer.table_steps == (*shorter.table_steps, 1_000_000)
    halves = [
        (specs.pop(f"vehicle2d-ddpg-lcbt-time-hterm-decay-utd05-s{seed}"), env2_ddpg[seed])
        for seed in (0, 1, 2)
    ]
    env3_ddpg = {s.seed: s for s in GRIDS["table3"](3) if s.algo == "ddpg" and s.attack == "lcbt"}
    halves += [
        (specs.pop(f"vehicle5d-ddpg-lcbt-time-hterm-decay-utd05-s{seed}"), env3_ddpg[seed])
        for seed in (0, 1, 2)
    ]
    # one change from the half-ratio run of the same seed: the OU noise's floor
    floor = specs.pop("vehicle2d-ddpg-lcbt-time-hterm-decay-utd05-oumin005-s0")
    same = halves[0][0]
    assert (floor.seed, floor.frames, floor.table_steps) == (0, same.frames, same.table_steps)
    assert floor.options.count("--ou-scale-min") == 1
    assert parse(list(same.options)).ou_scale_min == 0.1
    assert parse(list(floor.options)) == dataclasses.replace(
        parse(list(same.options)), ou_scale_min=0.05
    )
    for changed, before in halves:
        assert (changed.seed, changed.frames, changed.table_steps) == (
            before.seed,
            before.frames,
            before.table_steps,
        )
        assert changed.options.count("--utd-ratio") == 1
        assert parse(list(changed.options)) == dataclasses.replace(
            parse(list(before.options)), utd_ratio=0.5
        )
    ppo_base = next(
        s for s in GRIDS["table1"]() if s.algo == "ppo" and s.attack == "lcbt" and s.seed == 1
    )
    assert specs.pop("slider-ppo-lcbt-slowstd-s0").seed == 0
    assert specs.pop("slider-ppo-lcbt-slowstd-s2").seed == 2
    for seed in range(3):
        assert specs.pop(f"slider-ppo-oracle-slowstd-s{seed}").options == ppo_base.options + (
            "--action-std-decay-every",
            "20000",
        )
    ppo = specs.pop("slider-ppo-lcbt-slowstd-s1")
    assert ppo.options == ppo_base.options + ("--action-std-decay-every", "20000")
    assert (ppo.seed, ppo.frames, ppo.table_steps) == (1, 400_000, (300_000, 400_000))
    assert {s.frames for s in specs.values()} == {800_000}
    assert {s.table_steps for s in specs.values()} == {(700_000, 800_000)}


def test_trainers_reproduce_seeds_add_runs_to_a_table_grid(capsys, tmp_path):
    """``--seeds N`` adds seeds to a table grid, keeping the default grid's runs (resumable)."""
    default = {s.name: s for s in GRIDS["table3"]()}
    two = {s.name: s for s in GRIDS["table3"](seeds=2)}
    assert set(default) < set(two)
    assert all(two[name] == spec for name, spec in default.items())
    added = [two[name] for name in set(two) - set(default)]
    assert {s.seed for s in added} == {1} and len(added) == len(default)
    results = tmp_path / "results"
    assert (
        main(
            [
                "table3",
                "--seeds",
                "2",
                "--only",
                "ddpg-lcbt",
                "--dry-run",
                "--results",
                str(results),
            ]
        )
        == 0
    )
    printed = capsys.readouterr().out
    assert "2 runs, 0 already done" in printed
    assert "vehicle5d-ddpg-lcbt-time-hterm-decay-s1" in printed
    for argv, message in (
        (["explore", "--seeds", "2"], "applies to the table grids"),
        (["table2", "--seeds", "0"], "--seeds must be >= 1"),
    ):
        with pytest.raises(SystemExit):
            main(argv + ["--dry-run"])
        assert message in capsys.readouterr().err
