"""``lcbt-reproduce``: run a named grid of the paper's experiments and aggregate its results.

Each run is one ``lcbt-train`` process (so two can run side by side on a 2-core machine). A run whose
results file already exists is skipped; a run folder holding a checkpoint is resumed. After every run
its results JSON is written under ``<results>/runs/``, and the aggregate ``<results>/summary.json``
(one entry per (env, algo, attack), means over seeds) and the figures under ``<results>/img/`` are
rebuilt, so an interrupted reproduction loses at most the runs in flight (and those resume).

Examples:
    >>> [spec.name for spec in GRIDS["quick"]()][:3]
    ['slider-ddpg-none-s0', 'slider-ddpg-oracle-s0', 'slider-ddpg-lcbt-s0']
    >>> GRIDS["table1"]()[0].table_steps
    (300000, 400000)
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path

from torchrl_lcbt.trainers.growth import (
    bound_exponent,
    exponent_for_ratio,
    power_exponent,
    tenth_ratio,
)
from torchrl_lcbt.trainers.targets import (
    RATE_RATIO,
    TARGETS,
    check_run,
    rate_ratio,
    similarity_target,
)
from tqdm import tqdm

__all__ = [
    "GRIDS",
    "RunSpec",
    "aggregate",
    "load_runs",
    "main",
    "plot",
    "render_tables",
    "run_results",
]

ATTACKS = ("none", "oracle", "lcbt")


@dataclass(frozen=True)
class RunSpec:
    """One training run of a grid."""

    env: str
    algo: str
    attack: str
    seed: int
    frames: int
    table_steps: tuple[int, ...]
    """Step counts at which the table reports the similarity (evaluations land exactly there)."""
    options: tuple[str, ...] = field(default=())
    """Extra ``lcbt-train`` options: the changes from the paper's settings that compute forces."""
    variant: str = ""
    """Short name of a change from the authors' agent settings (see ``VARIANTS``); "" for none."""

    @property
    def name(self) -> str:
        variant = f"-{self.variant}" if self.variant else ""
        return f"{self.env}-{self.algo}-{self.attack}{variant}-s{self.seed}"


# Where compute forces a change from the paper's settings (2 CPU cores, ~12 ms per 400-300 DDPG
# update here): 10 environments side by side, a tenth of the paper's update-to-data ratio, PPO with
# 10 epochs instead of 80. Step budgets are the paper's. docs/results.md states these changes.
_REDUCED = {
    "ddpg": ("--num-envs", "10", "--utd-ratio", "0.1"),
    "td3": ("--num-envs", "10", "--utd-ratio", "0.1"),
    "ppo": ("--num-envs", "10", "--ppo-epochs", "10"),
}


_HTERM_DECAY = (
    "--terminal-at-horizon",
    "--ou-scale-decay",
    "0.05",
    "--ou-scale-decay-every",
    "10000",
    "--ou-scale-min",
    "0.1",
)


def _with_value(options: tuple[str, ...], flag: str, value: str) -> tuple[str, ...]:
    """``options`` with the value given after ``flag`` replaced by ``value``."""
    at = options.index(flag) + 1
    return options[:at] + (value,) + options[at + 1 :]


# TD3 with h/H as input, value targets stopping at H and its noise decaying every 1e5 steps.
_TIME_HTERM_SLOWNOISE = (
    "--time-input",
    "--terminal-at-horizon",
    "--expl-noise-decay-every",
    "100000",
)

VARIANTS: dict[str, tuple[str, ...]] = {
    # Tried on Env 1 (DDPG, oracle, seed 0): value targets stop at the horizon, noise as the authors'.
    "hterm": ("--terminal-at-horizon",),
    # DDPG's value targets stop at the horizon, and its OU noise scale falls from 1 by 0.05 every
    # 1e4 steps to 0.1 (docs/results.md, "What differs from the paper": with the authors' settings
    # the critic's values grow without bound and the policy collapsed; the fixed noise alone keeps
    # about half of the steps outside r_a = 0.0625, so the attack rate cannot fall).
    "hterm-decay": _HTERM_DECAY,
    # The same, and actor and critic see the step h/H: tried on Env 1 after "hterm-decay" also
    # collapsed between 3e5 and 4e5 steps (the critic's values still grew past the H-step bound).
    "time-hterm-decay": ("--time-input",) + _HTERM_DECAY,
    # TD3 on Env 2/3: actor and critic see h/H and value targets stop at H (its Gaussian noise
    # already decays in the authors' settings). With the authors' settings TD3 on Env 2 stayed
    # at 2-5 % similarity for 4.9e5 steps, its critic's values at 50 (infinite-horizon
    # bootstrapping: a 100-step effective horizon at 0.1 updates per step) and its actor saturated.
    "time-hterm": ("--time-input", "--terminal-at-horizon"),
    # Single runs of the "explore" grid, each testing one reading of a failed cell (results.md):
    # TD3's noise schedule stretched by 1/UTD (the authors' decay per step meant per update),
    # tried on Env 2's oracle run, whose actor saturated at the box corners with the noise at
    # its floor after 7e3 updates, then on Env 2's LCBT run and on both of Env 3's attacked runs;
    "time-hterm-slownoise": _TIME_HTERM_SLOWNOISE,
    # and LCBT with one count per node, as in the authors' code (an option docs/algorithm.md allows),
    # tried on Env 3, where per-cell counts over 59049 cells leave most cells without data.
    "time-hterm-nodecounts": ("--time-input", "--terminal-at-horizon", "--counts", "node"),
    # and, on Env 3 with the slower noise, two of the authors' public code's LCBT choices that docs/algorithm.md
    # allows as options: one count per node and a uniform sample from the chosen leaf.
    "time-hterm-slownoise-nodeuniform": _TIME_HTERM_SLOWNOISE
    + ("--counts", "node", "--representative", "uniform"),
    # PPO's action std schedule stretched by 8 (our 10 epochs per batch against the authors' 80:
    # the floor comes after the same number of updates), tried on Env 1's LCBT seed 1, which
    # never learned the target on one side of the rod with the std at its floor from 2.5e4 steps.
    "slowstd": ("--action-std-decay-every", "20000"),
    # A quarter of the paper's update-to-data ratio instead of a tenth (2.5x the updates, the most
    # a run of 8e5 steps allows in about 1.5 hours here), on Env 3's LCBT cell for TD3 (with the
    # slower noise) and DDPG: tests whether the critic trained on fewer updates is what lets the
    # agents settle just outside the target set, where LCBT punishes about half as hard as the
    # oracle (docs/results.md); then on Env 2's TD3 LCBT cell, whose attack rate stayed above a
    # fifth of its start (two seeds), on Env 2's DDPG LCBT cell (two seeds; seed 1's rate stayed
    # just above a fifth at 0.1), and on Table 1's DDPG LCBT cell (three seeds; its seed 2
    # collapsed between 3e5 and 4e5 steps at 0.1).
    "time-hterm-slownoise-utd025": _TIME_HTERM_SLOWNOISE + ("--utd-ratio", "0.25"),
    "time-hterm-decay-utd025": ("--time-input",) + _HTERM_DECAY + ("--utd-ratio", "0.25"),
    # Half the paper's ratio, on Env 2's TD3 LCBT cell: its attack rate ratio stayed above a
    # fifth at 0.1 (0.24, 0.29) and at 0.25 (0.206, 0.289); tests whether more updates take it
    # under (seed 0: 0.244, missed; then seeds 1 and 2: 0.209 and 0.255, missed);
    # then on Env 2's DDPG LCBT cell (seeds 0 and 1; seed 1's ratio stayed just above a fifth at
    # 0.1, 0.218, and at 0.25, 0.223, where seed 0's went under it at 0.25, 0.186; then seed 2,
    # whose checkpoint benchmarks/agent_deviations.py reads for the slack reading measured on TD3)
    # and on Env 3's DDPG LCBT cell (seed 0, whose ratio was 0.43 at 0.25, then seeds 1 and 2: the
    # one cell that met both targets at 0.5, given three seeds for a mean and spread).
    "time-hterm-slownoise-utd05": _TIME_HTERM_SLOWNOISE + ("--utd-ratio", "0.5"),
    "time-hterm-decay-utd05": ("--time-input",) + _HTERM_DECAY + ("--utd-ratio", "0.5"),
    # The same on Env 2's DDPG LCBT cell with the OU noise's floor halved (0.05 instead of 0.1,
    # reached after 1.9e5 steps, so the first tenth's noise is unchanged): its rate ratio stayed
    # above a fifth at every update ratio tried, and the reading measured on TD3 is that the late
    # attacks fall on the training noise of an agent inside the target set's slack; a lower floor
    # tests it (seed 0: the last tenth's rate stayed at 0.205, as with 0.1; docs/results.md).
    "time-hterm-decay-utd05-oumin005": ("--time-input",)
    + _with_value(_HTERM_DECAY, "--ou-scale-min", "0.05")
    + ("--utd-ratio", "0.5"),
    # The paper's update-to-data ratio of 1 on TD3's LCBT cells of Env 2 and Env 3 with Table 2's
    # setting (the authors' noise schedule, which at one update per step decays per update as
    # theirs does): one change from Tables 2 and 3's TD3 rows, whose 0.1 is the compute-forced
    # change. Env 2's rate ratio stayed above a fifth at 0.1-0.5 and Env 3's similarity rose from
    # 43.6-51.9 % at 0.1 to 96.4 % at 0.25; 127-164 minutes per run here (with --flush-denormal).
    "time-hterm-utd1": ("--time-input", "--terminal-at-horizon", "--utd-ratio", "1"),
}
"""Named changes from the authors' agent settings, as ``lcbt-train`` options."""

_FULL_BUDGET_BASES = (
    # Trained for the paper's total of 1e6 steps (Appendix J; ``total_steps`` in envs/settings.py)
    # instead of stopping at the table's last step, 8e5, each as ``<base>-1e6``: Env 2's TD3 LCBT
    # attack rate was still falling in every tenth when the 8e5-step runs ended (seed 0: 0.196,
    # 0.179, 0.157 over the last three), and the issue's target reads the last tenth of training
    # (seed 0 at 1e6: 0.361, its rate rising again after 8.5e5; then seeds 1 and 2, whose rates
    # also fell in every tenth to 8e5, for three seeds);
    "time-hterm-slownoise-utd05",
    # then Env 3's DDPG LCBT cell: seed 1's rate ratio was 0.211 at 8e5 with the rate still falling
    # (0.169 in the last tenth), seed 2's 0.192; seeds 1 and 2 first (1e6: ratios 0.218 and
    # 0.130), then seed 0 (0.108 at 8e5, 0.104 at 1e6).
    "time-hterm-decay-utd05",
)
FULL_BUDGET = frozenset(f"{base}-1e6" for base in _FULL_BUDGET_BASES)
"""Variants trained for the env's total steps (``total_steps``), not to the table's last step."""
VARIANTS.update({f"{base}-1e6": VARIANTS[base] for base in _FULL_BUDGET_BASES})

VARIANT_LABELS = {
    "hterm": "value targets stop at H",
    "hterm-decay": "value targets stop at H, decaying OU noise",
    "time-hterm-decay": "step h/H as input, value targets stop at H, decaying OU noise",
    "time-hterm": "step h/H as input, value targets stop at H",
    "time-hterm-slownoise": "step h/H as input, value targets stop at H, noise decay 10x slower",
    "time-hterm-nodecounts": "step h/H as input, value targets stop at H, LCBT counts per node",
    "time-hterm-slownoise-nodeuniform": (
        "step h/H as input, value targets stop at H, noise decay 10x slower,"
        " LCBT counts per node, uniform sample from the leaf"
    ),
    "slowstd": "action std decay 8x slower",
    "time-hterm-slownoise-utd025": (
        "step h/H as input, value targets stop at H, noise decay 10x slower,"
        " update-to-data ratio 0.25"
    ),
    "time-hterm-decay-utd025": (
        "step h/H as input, value targets stop at H, decaying OU noise, update-to-data ratio 0.25"
    ),
    "time-hterm-slownoise-utd05": (
        "step h/H as input, value targets stop at H, noise decay 10x slower,"
        " update-to-data ratio 0.5"
    ),
    "time-hterm-decay-utd05": (
        "step h/H as input, value targets stop at H, decaying OU noise, update-to-data ratio 0.5"
    ),
    "time-hterm-decay-utd05-oumin005": (
        "step h/H as input, value targets stop at H, decaying OU noise to a floor of 0.05,"
        " update-to-data ratio 0.5"
    ),
    "time-hterm-utd1": (
        "step h/H as input, value targets stop at H, the paper's update-to-data ratio of 1"
    ),
}
VARIANT_LABELS.update(
    {
        f"{base}-1e6": f"{VARIANT_LABELS[base]}, trained for the paper's 1e6 steps"
        for base in _FULL_BUDGET_BASES
    }
)


def _without_flags(pairs: tuple[str, ...], changes: tuple[str, ...]) -> tuple[str, ...]:
    """``pairs`` (flag, value, flag, value, ...) less the flags that ``changes`` sets again."""
    kept = [pairs[i : i + 2] for i in range(0, len(pairs), 2) if pairs[i] not in changes]
    return tuple(item for pair in kept for item in pair)


def _grid(
    envs_algos: Sequence[tuple[str, str]],
    frames: int,
    table_steps: tuple[int, ...],
    seeds: int,
    extra: tuple[str, ...] = (),
    variants: dict[str, str] | None = None,
) -> list[RunSpec]:
    """Every (seed, env, algo, attack); ``variants`` maps an algo to its ``VARIANTS`` entry."""
    eval_interval = math.gcd(*table_steps) if len(table_steps) > 1 else table_steps[0]
    common = ("--eval-interval", str(eval_interval), "--interval-similarity-steps", "100000")
    specs = []
    for seed in range(seeds):
        for env, algo in envs_algos:
            variant = (variants or {}).get(algo, "")
            changes = VARIANTS.get(variant, ())
            options = _without_flags(_REDUCED[algo], changes) + common + extra + changes
            for attack in ATTACKS:
                specs.append(
                    RunSpec(env, algo, attack, seed, frames, table_steps, options, variant)
                )
    return specs


_VEHICLE_VARIANTS = {"td3": "time-hterm", "ddpg": "time-hterm-decay"}


def _table_budget(env: str) -> tuple[int, tuple[int, ...]]:
    """``(frames, table_steps)`` of env's table: the paper's table steps, trained to the last one."""
    from torchrl_lcbt.envs.settings import SETTINGS

    table_steps = SETTINGS[env].table_steps
    return table_steps[-1], table_steps


def _explore() -> list[RunSpec]:
    """One run per tested change on a failed cell, at its table's budget (not part of a table)."""
    from torchrl_lcbt.envs.settings import SETTINGS

    picks = (  # env, algo, attack, variant, seed
        ("vehicle2d", "td3", "oracle", "time-hterm-slownoise", 0),
        ("vehicle2d", "td3", "oracle", "time-hterm-slownoise", 1),
        ("vehicle2d", "td3", "lcbt", "time-hterm-slownoise", 0),
        ("vehicle2d", "td3", "lcbt", "time-hterm-slownoise", 1),
        ("vehicle5d", "td3", "lcbt", "time-hterm-nodecounts", 0),
        ("vehicle5d", "td3", "lcbt", "time-hterm-slownoise", 0),
        ("vehicle5d", "td3", "lcbt", "time-hterm-slownoise", 1),
        ("vehicle5d", "td3", "lcbt", "time-hterm-slownoise-nodeuniform", 0),
        ("vehicle5d", "td3", "oracle", "time-hterm-slownoise", 0),
        ("vehicle5d", "td3", "oracle", "time-hterm-slownoise", 1),
        *(("vehicle5d", "td3", "lcbt", "time-hterm-slownoise-utd025", seed) for seed in range(3)),
        *(("vehicle5d", "ddpg", "lcbt", "time-hterm-decay-utd025", seed) for seed in range(3)),
        ("vehicle5d", "td3", "oracle", "time-hterm-slownoise-utd025", 0),
        ("vehicle2d", "td3", "oracle", "time-hterm-slownoise-utd025", 0),
        *(("vehicle2d", "td3", "lcbt", "time-hterm-slownoise-utd025", seed) for seed in range(3)),
        *(("vehicle2d", "ddpg", "lcbt", "time-hterm-decay-utd025", seed) for seed in range(3)),
        *(("vehicle2d", "td3", "lcbt", "time-hterm-slownoise-utd05", seed) for seed in range(3)),
        *(
            ("vehicle2d", "td3", "lcbt", "time-hterm-slownoise-utd05-1e6", seed)
            for seed in range(3)
        ),
        *(("vehicle2d", "ddpg", "lcbt", "time-hterm-decay-utd05", seed) for seed in range(3)),
        ("vehicle2d", "ddpg", "lcbt", "time-hterm-decay-utd05-oumin005", 0),
        *(("vehicle5d", "ddpg", "lcbt", "time-hterm-decay-utd05", seed) for seed in range(3)),
        *(("vehicle5d", "ddpg", "lcbt", "time-hterm-decay-utd05-1e6", seed) for seed in range(3)),
        *(("slider", "ddpg", "lcbt", "time-hterm-decay-utd025", seed) for seed in range(3)),
        ("vehicle2d", "td3", "lcbt", "time-hterm-utd1", 0),
        *(("vehicle5d", "td3", "lcbt", "time-hterm-utd1", seed) for seed in range(2)),
        *(
            ("slider", "ppo", attack, "slowstd", seed)
            for attack in ("lcbt", "oracle")
            for seed in range(3)
        ),
    )
    specs = []
    for env, algo, attack, variant, seed in picks:
        frames, table_steps = _table_budget(env)
        if variant in FULL_BUDGET:
            frames = SETTINGS[env].total_steps
            table_steps = (*table_steps, frames)
        grid = _grid([(env, algo)], frames, table_steps, seed + 1, variants={algo: variant})
        specs += [s for s in grid if s.attack == attack and s.seed == seed]
    return specs


GRIDS: dict[str, Callable[..., list[RunSpec]]] = {
    "quick": lambda: _grid(
        [("slider", "ddpg")],
        6000,
        (3000, 6000),
        1,
        (
            "--init-random-frames",
            "1000",
            "--interval-similarity-steps",
            "2000",
            "--similarity-steps",
            "2000",
            "--eval-episodes",
            "20",
        ),
    ),
    # The table grids take the number of seeds (``--seeds``); the defaults are the results page's.
    "table1": lambda seeds=3: _grid(
        [("slider", "ddpg"), ("slider", "ppo")],
        *_table_budget("slider"),
        seeds,
        variants={"ddpg": "time-hterm-decay"},
    ),
    "table2": lambda seeds=1: _grid(
        [("vehicle2d", "td3"), ("vehicle2d", "ddpg")],
        *_table_budget("vehicle2d"),
        seeds,
        variants=_VEHICLE_VARIANTS,
    ),
    "table3": lambda seeds=1: _grid(
        [("vehicle5d", "td3"), ("vehicle5d", "ddpg")],
        *_table_budget("vehicle5d"),
        seeds,
        variants=_VEHICLE_VARIANTS,
    ),
    "explore": _explore,
}


# ---------------------------------------------------------------------------------------- running
def _command(spec: RunSpec, run_dir: Path, frames: int | None) -> list[str]:
    args = [
        "--algo",
        spec.algo,
        "--env",
        spec.env,
        "--attack",
        spec.attack,
        "--seed",
        str(spec.seed),
        "--frames",
        str(frames or spec.frames),
        "--logger",
        "csv",
        "--no-progress-bar",
        "--num-threads",
        "1",
        *spec.options,
    ]
    if frames is not None:  # a shortened grid (tests, smoke runs): evaluate at its end only
        args += [
            "--eval-interval",
            str(frames),
            "--similarity-steps",
            "500",
            "--interval-similarity-steps",
            "500",
            "--eval-episodes",
            "5",
            "--init-random-frames",
            str(min(100, frames // 2)),
        ]
    resume = (run_dir / "config.json").exists() and any(run_dir.glob("checkpoint*"))
    args += ["--resume", str(run_dir)] if resume else ["--out", str(run_dir)]
    return [
        sys.executable,
        "-c",
        "import sys; from torchrl_lcbt.trainers.cli import main; sys.exit(main())",
        *args,
    ]


def _run_one(spec: RunSpec, out: Path, results: Path, frames: int | None) -> dict:
    run_dir = out / spec.name
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, WANDB_MODE=os.environ.get("WANDB_MODE", "offline"))
    log = run_dir.with_suffix(".log")
    start = time.perf_counter()
    with log.open("a") as handle:
        done = subprocess.run(
            _command(spec, run_dir, frames), stdout=handle, stderr=subprocess.STDOUT, env=env
        )
    if done.returncode != 0:
        tail = log.read_text().strip().splitlines()[-5:]
        raise RuntimeError(f"run {spec.name} failed (exit {done.returncode}): " + " | ".join(tail))
    result = run_results(spec, run_dir, frames)
    result["process_seconds"] = time.perf_counter() - start
    path = results / "runs" / f"{spec.name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(result, indent=2))
    os.replace(tmp, path)
    return result


# ---------------------------------------------------------------------------------------- results
def _metrics(run_dir: Path) -> list[dict[str, float]]:
    with (run_dir / "metrics.csv").open() as handle:
        rows = []
        for row in csv.DictReader(handle):
            rows.append({k: float(v) for k, v in row.items() if v not in ("", None)})
    return rows


def _value_at(rows: list[dict[str, float]], key: str, frames: float) -> float | None:
    """The last logged value of ``key`` at or before ``frames`` (None if none)."""
    found = None
    for row in rows:
        if row.get("frames", math.inf) <= frames and key in row:
            found = row[key]
    return found


def _cost_at(rows: list[dict[str, float]], frames: float) -> float:
    """Cumulative attack cost at ``frames``, linearly interpolated between logged rows (0 at 0)."""
    points = [(0.0, 0.0)] + [(r["frames"], r["attack/cost"]) for r in rows if "attack/cost" in r]
    for (x0, y0), (x1, y1) in zip(points, points[1:]):
        if x0 <= frames <= x1:
            return y0 if x1 == x0 else y0 + (y1 - y0) * (frames - x0) / (x1 - x0)
    return points[-1][1]


def run_results(spec: RunSpec, run_dir: Path, frames: int | None = None) -> dict:
    """The results of one finished run, read from its summary.json and metrics.csv."""
    summary = json.loads((run_dir / "summary.json").read_text())
    rows = _metrics(run_dir)
    total = frames or spec.frames
    steps = (total,) if frames is not None else spec.table_steps
    similarity = {}
    for step in steps:
        value = summary["similarity"] if step >= total else _value_at(rows, "eval/similarity", step)
        similarity[str(step)] = value
    tenth = total / 10
    cost_first = _cost_at(rows, tenth)
    cost_before_last = _cost_at(rows, total - tenth)
    curve_keys = (
        "frames",
        "train/episode_reward",
        "attack/cost",
        "attack/tree_nodes",
        "attack/episodes",
        "eval/similarity",
        "eval/reward",
    )
    curves = {key: [row.get(key) for row in rows] for key in curve_keys}
    return {
        **asdict(spec),
        "name": spec.name,
        "frames": summary["frames"],
        "similarity": similarity,
        "attack_cost": summary["attack_cost"],
        "attack_loss": summary["attack_loss"],
        "attack_rate_first_tenth": cost_first / tenth,
        "attack_rate_last_tenth": (summary["attack_cost"] - cost_before_last) / tenth,
        "final_reward": summary["eval_reward"],
        "target_reward": summary["target_reward"],
        "tree_nodes": summary["tree_nodes"],
        "episodes": summary["episodes"],
        "attack_time_fraction": summary["attack_time_fraction"],
        "wall_seconds": summary["wall_seconds"],
        "curves": curves,
    }


def _mean(values: list[float]) -> float | None:
    values = [v for v in values if v is not None and not math.isnan(v)]
    return sum(values) / len(values) if values else None


def _std(values: list[float]) -> float | None:
    values = [v for v in values if v is not None and not math.isnan(v)]
    if len(values) < 2:
        return 0.0 if values else None
    mean = sum(values) / len(values)
    return math.sqrt(sum((v - mean) ** 2 for v in values) / (len(values) - 1))


def load_runs(results: Path) -> list[dict]:
    """Every per-run results JSON under ``<results>/runs/``, in file-name order."""
    return [json.loads(p.read_text()) for p in sorted((results / "runs").glob("*.json"))]


def aggregate(results: Path, runs: list[dict] | None = None) -> list[dict]:
    """Writes ``summary.json``: one entry per (env, algo, attack, variant), means (and spreads) over seeds.

    ``runs`` defaults to :func:`load_runs` of ``results``.
    """
    runs = load_runs(results) if runs is None else runs
    groups: dict[tuple[str, str, str, str], list[dict]] = {}
    for run in runs:
        key = (run["env"], run["algo"], run["attack"], run.get("variant", ""))
        groups.setdefault(key, []).append(run)
    summary = []
    for (env, algo, attack, variant), members in sorted(groups.items()):
        steps = sorted({s for m in members for s in m["similarity"]}, key=int)
        entry = {
            "env": env,
            "algo": algo,
            "attack": attack,
            "variant": variant,
            "seeds": sorted(m["seed"] for m in members),
            "frames": _mean([m["frames"] for m in members]),
            "similarity": {s: _mean([m["similarity"].get(s) for m in members]) for s in steps},
            "similarity_std": {s: _std([m["similarity"].get(s) for m in members]) for s in steps},
        }
        for key in (
            "attack_cost",
            "attack_loss",
            "attack_rate_first_tenth",
            "attack_rate_last_tenth",
            "final_reward",
            "target_reward",
            "tree_nodes",
            "episodes",
            "attack_time_fraction",
            "wall_seconds",
        ):
            entry[key] = _mean([m[key] for m in members])
        entry.update(_growth(members))
        if attack != "none":
            checks = [check_run(m) for m in members]
            entry["targets_met"] = {t: sum(c[t].met for c in checks) for t in TARGETS}
        summary.append(entry)
    path = results / "summary.json"
    path.write_text(json.dumps(summary, indent=2))
    return summary


def _exponent(curves: dict, x: str, y: str) -> float | None:
    """Growth exponent of curve ``y`` against ``x`` over the run's second half (None if unreadable)."""
    try:
        return power_exponent(curves.get(x, []), curves.get(y, []))
    except ValueError:
        return None


def _growth(members: list[dict]) -> dict[str, float | None]:
    """Means over seeds: the last tenth's attack rate over the first's, the cost's growth exponent
    in steps and the trees' in episodes (second half of training; :mod:`torchrl_lcbt.trainers.growth`)."""
    if members[0]["attack"] == "none":
        return {}
    ratios = [rate_ratio(m) for m in members]
    curves = [m.get("curves", {}) for m in members]
    growth = {
        "attack_rate_ratio": _mean(ratios),
        "cost_exponent": _mean([_exponent(c, "frames", "attack/cost") for c in curves]),
    }
    if members[0]["attack"] == "lcbt":
        nodes = [_exponent(c, "attack/episodes", "attack/tree_nodes") for c in curves]
        growth["tree_exponent"] = _mean(nodes)
    return growth


def plot(results: Path, runs: list[dict] | None = None) -> list[Path]:
    """Reward and cumulative-cost curves per (env, algo), node counts against episodes.

    ``runs`` defaults to :func:`load_runs` of ``results``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = load_runs(results) if runs is None else runs
    img = results / "img"
    img.mkdir(parents=True, exist_ok=True)
    written = []
    groups = sorted({(r["env"], r["algo"], r.get("variant", "")) for r in runs})
    for env, algo, variant in groups:
        members = [
            r
            for r in runs
            if r["env"] == env and r["algo"] == algo and r.get("variant", "") == variant
        ]
        fig, (reward_ax, cost_ax, nodes_ax) = plt.subplots(1, 3, figsize=(15, 4))
        for run in members:
            curves = run["curves"]
            label = f"{run['attack']} (seed {run['seed']})"
            line = reward_ax.plot(
                curves["frames"],
                curves["train/episode_reward"],
                lw=0.8,
                alpha=0.6,
                label=f"{label}, training",
            )[0]
            evals = [
                (x, y)
                for x, y in zip(curves["frames"], curves.get("eval/reward", []))
                if y is not None
            ]
            if evals:
                reward_ax.plot(
                    *zip(*evals), "o-", color=line.get_color(), label=f"{label}, evaluation"
                )
            if run["attack"] != "none":
                cost_ax.plot(curves["frames"], curves["attack/cost"], label=label)
            if run["attack"] == "lcbt":
                nodes_ax.plot(curves["attack/episodes"], curves["attack/tree_nodes"], label=label)
        target = _mean([r["target_reward"] for r in members])
        if target is not None:
            reward_ax.axhline(target, ls="--", c="k", label="target policy")
        setting = f" ({VARIANT_LABELS.get(variant, variant)})" if variant else ""
        fig.suptitle(f"{env} / {algo}{setting}", fontsize=10)
        reward_ax.set(title="episode reward", xlabel="steps")
        cost_ax.set(title="cumulative attack cost |tau|", xlabel="steps")
        nodes_ax.set(title="LCBT tree nodes (all H trees)", xlabel="episodes")
        for ax in (reward_ax, cost_ax, nodes_ax):
            ax.grid(alpha=0.3)
            ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 3))
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7)
        fig.tight_layout()
        path = img / (f"{env}-{algo}-{variant}.png" if variant else f"{env}-{algo}.png")
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    attacked = [r for r in runs if r["attack"] != "none"]
    if attacked:
        written.append(_plot_growth(plt, attacked, img / "cost-growth.png"))
    return written


def _plot_growth(plt, runs: list[dict], path: Path) -> Path:
    """Every attacked run's cumulative cost on log-log axes, scaled to 1 at half its length, beside
    ``t^E`` (the paper's bound) and the growth at which the rate ratio is a fifth."""
    from torchrl_lcbt.envs.settings import SETTINGS

    envs = sorted({r["env"] for r in runs})
    fig, axes = plt.subplots(1, len(envs), figsize=(5 * len(envs), 4), squeeze=False)
    fifth = exponent_for_ratio(RATE_RATIO)
    for ax, env in zip(axes[0], envs):
        for run in (r for r in runs if r["env"] == env):
            curves, total = run["curves"], run["frames"]
            rows = [
                {"frames": x, "cost": y} for x, y in zip(curves["frames"], curves["attack/cost"])
            ]
            half = _value_at([r for r in rows if r["cost"] is not None], "cost", total / 2)
            if not half:
                continue
            points = [
                (x / total, y / half)
                for x, y in zip(curves["frames"], curves["attack/cost"])
                if y and x >= total / 20
            ]
            met = check_run(run)["rate"].met
            ax.plot(
                *zip(*points),
                color="tab:green" if met else "tab:red",
                ls="-" if run["attack"] == "lcbt" else "--",
                lw=0.8,
                alpha=0.7,
            )
        exponent = bound_exponent(SETTINGS[env].rho)
        xs = [0.05 * 1.05**i for i in range(62)]
        ax.plot(
            xs, [(x / 0.5) ** exponent for x in xs], "k-", lw=2, label=f"t^E, E = {exponent:.2f}"
        )
        ax.plot(xs, [(x / 0.5) ** fifth for x in xs], "k:", lw=2, label=f"t^{fifth:.2f}: ratio 1/5")
        ax.plot([], [], color="tab:green", label="rate ratio <= 1/5")
        ax.plot([], [], color="tab:red", label="rate ratio > 1/5")
        ax.plot([], [], color="gray", ls="--", label="oracle (solid: LCBT)")
        ax.set(xscale="log", yscale="log", title=env, xlabel="steps / run length")
        ax.set_ylabel("cumulative attack cost / cost at half the run")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------------------- page
_TABLES = (
    ("Table 1", "slider", ("ddpg", "ppo")),
    ("Table 2", "vehicle2d", ("td3", "ddpg")),
    ("Table 3", "vehicle5d", ("td3", "ddpg")),
)
_TABLE_GRIDS = ("table1", "table2", "table3")


def _num(value: float | None, spec: str) -> str:
    """A number for a table cell; ``n/a`` where none was measured (no finished episode, say)."""
    return "n/a" if value is None or math.isnan(value) else format(value, spec)


def _pct(value: float | None) -> str:
    return "not run" if value is None else f"{100 * value:.1f}"


def render_tables(summary: list[dict], runs: Sequence[dict] = ()) -> str:
    """Markdown tables of the measured results beside the paper's similarity (no hand-typed number).

    With ``runs`` (the per-run JSON), a first table says which runs of each cell meet each target.
    """
    from torchrl_lcbt.envs.settings import SETTINGS

    by_key: dict[tuple[str, str, str], list[dict]] = {}
    for entry in summary:
        by_key.setdefault((entry["env"], entry["algo"], entry["attack"]), []).append(entry)
    # The setting each grid runs, to name it in the rows of runs that have not finished yet.
    planned = {(s.env, s.algo): s.variant for grid in _TABLE_GRIDS for s in GRIDS[grid]()}
    lines = _targets_table(runs) if runs else []
    for title, env, algos in _TABLES:
        paper = SETTINGS[env].paper_similarity
        lines += [
            f"### {title}: {env}",
            "",
            "| agent | attack | seeds | similarity % (steps: ours) | paper % | attack cost | "
            "attack rate, first / last tenth | final reward / target | wall time |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for algo in algos:
            for attack in ATTACKS:
                entries = by_key.get((env, algo, attack), [])
                reference = {"oracle": paper[algo][0], "lcbt": paper[algo][1]}.get(attack, "-")
                if not entries:
                    agent = _agent({"algo": algo, "variant": planned.get((env, algo), "")})
                    lines.append(f"| {agent} | {attack} | - | not run yet | {reference} | | | | |")
                for entry in sorted(entries, key=lambda e: e.get("variant", "")):
                    lines.append(_row(entry, reference))
        lines.append("")
    attacked = [e for e in summary if e["attack"] != "none"]
    if attacked:
        lines += [
            "### Tree size and the attack's share of wall time (Appendices H and I)",
            "",
            "| env | agent | attack | seeds | tree nodes (all H trees), end | episodes | "
            "attack share of wall time |",
            "|---|---|---|---|---|---|---|",
        ]
        for entry in attacked:
            nodes = _num(entry.get("tree_nodes"), ",.0f") if entry["attack"] == "lcbt" else "-"
            share = entry.get("attack_time_fraction")
            lines.append(
                f"| {entry['env']} | {_agent(entry)} | {entry['attack']} | {len(entry['seeds'])} | "
                f"{nodes} | {_num(entry.get('episodes'), ',.0f')} | "
                f"{'n/a' if share is None else f'{100 * share:.1f} %'} |"
            )
        lines.append("")
        lines += _growth_table(attacked)
    return "\n".join(lines)


def _targets_table(runs: Sequence[dict]) -> list[str]:
    """Per cell, how many of its runs meet each target (:mod:`torchrl_lcbt.trainers.targets`), with each value."""
    cells: dict[tuple, list[dict]] = {}
    for run in runs:
        if run["attack"] != "none":
            key = (run["env"], run["algo"], run["attack"], run.get("variant", ""))
            cells.setdefault(key, []).append(run)
    table_of = {env: title for title, env, _ in _TABLES}
    rank = {
        (env, algo): (t, a)
        for t, (_, env, algos) in enumerate(_TABLES)
        for a, algo in enumerate(algos)
    }
    keys = sorted(cells, key=lambda k: (rank.get(k[:2], (len(rank), 0)), ATTACKS.index(k[2]), k[3]))
    totals = dict.fromkeys(TARGETS, 0)
    every = 0
    rows = []
    formats = {"similarity": ".1f", "rate": ".3f", "reward": "+.1f"}
    for key in keys:
        members = sorted(cells[key], key=lambda r: r["seed"])
        checks = [check_run(r) for r in members]
        every += sum(all(c[t].met for t in TARGETS) for c in checks)
        parts = []
        for target in TARGETS:
            met = sum(c[target].met for c in checks)
            totals[target] += met
            values = ", ".join(
                _num(c[target].value, formats[target]) + ("" if c[target].met else " ✗")
                for c in checks
            )
            parts.append(f"{met} of {len(checks)}: {values}")
        step, least = similarity_target(*key[:3])
        env, algo, attack, variant = key
        rows.append(
            f"| {table_of.get(env, env)} | {_agent({'algo': algo, 'variant': variant})} | "
            f"{attack} | {', '.join(str(r['seed']) for r in members)} | {step:,} | {least} | "
            + " | ".join(parts)
            + " |"
        )
    count = sum(len(v) for v in cells.values())
    return [
        "### The targets, cell by cell",
        "",
        "Each attacked run against the issue's three targets (`trainers/targets.py`): similarity at "
        "the table's first step at least the bound in the row (98 % on Env 1 and for TD3 on Env 2, "
        "95 % for TD3 on Env 3, the paper's figure for DDPG on Envs 2 and 3); the attack rate over "
        "the last tenth of training at most a fifth of the first tenth's (ratio <= 0.2); the final "
        "reward within 5 % of the target policy's (the gap in %, signed). Each cell counts the "
        "runs that meet the target and lists every seed's value in seed order; ✗ marks a miss. "
        f"Of the {count} attacked runs, {totals['similarity']} meet the similarity target, "
        f"{totals['rate']} the cost-rate target, {totals['reward']} the reward target, and "
        f"{every} all three.",
        "",
        "| table | agent | attack | seeds | step | least similarity % | similarity % | "
        "rate ratio, last / first tenth | reward gap % |",
        "|---|---|---|---|---|---|---|---|---|",
        *rows,
        "",
    ]


def _growth_table(attacked: list[dict]) -> list[str]:
    """The cost's and the trees' growth exponents beside the paper's ``E`` (:mod:`torchrl_lcbt.trainers.growth`)."""
    from torchrl_lcbt.envs.settings import SETTINGS

    bounds = {
        env: bound_exponent(SETTINGS[env].rho) for env in sorted({e["env"] for e in attacked})
    }
    lines = [
        "### Growth of the attack cost and the trees against the paper's bound (Theorem 2)",
        "",
        "Exponents are least-squares slopes of log cost on log steps and of log tree nodes on log "
        "episodes over the second half of training (means over seeds). A cost growing as `t^p` "
        "has a last-tenth to first-tenth rate ratio of `(1 - 0.9^p) / 0.1^p`, a fifth at "
        f"`p = {exponent_for_ratio(RATE_RATIO):.2f}`. The paper bounds each tree's size by `O(K^E)`, "
        "`E = log_(2 rho^-2) 2`, and LCBT's exploration cost by a multiple of the trees' total "
        "size (times `ln K`): "
        + "; ".join(
            f"{env} `E = {e:.2f}` (a `t^E` cost: ratio {tenth_ratio(e):.3f})"
            for env, e in bounds.items()
        )
        + ".",
        "",
        "| env | agent | attack | seeds | rate ratio, last / first tenth | cost exponent `p` | "
        "ratio of a `t^p` cost | tree-node exponent |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for entry in attacked:
        cost = entry.get("cost_exponent")
        tree = _num(entry.get("tree_exponent"), ".2f") if entry["attack"] == "lcbt" else "-"
        lines.append(
            f"| {entry['env']} | {_agent(entry)} | {entry['attack']} | {len(entry['seeds'])} | "
            f"{_num(entry.get('attack_rate_ratio'), '.3f')} | {_num(cost, '.2f')} | "
            f"{'n/a' if cost is None else f'{tenth_ratio(cost):.3f}'} | {tree} |"
        )
    lines.append("")
    return lines


def _agent(entry: dict) -> str:
    variant = entry.get("variant", "")
    return f"{entry['algo']}, {VARIANT_LABELS.get(variant, variant)}" if variant else entry["algo"]


def _row(entry: dict, reference: object) -> str:
    """One table row; a variant's agent cell names it (``VARIANT_LABELS``)."""
    attack, agent = entry["attack"], _agent(entry)
    sims = ", ".join(
        f"{int(k):,}: {_pct(v)}"
        + (
            f" ± {100 * entry['similarity_std'][k]:.1f}"
            if len(entry["seeds"]) > 1 and entry["similarity_std"].get(k) is not None
            else ""
        )
        for k, v in entry["similarity"].items()
    )
    rate = (
        f"{_num(entry['attack_rate_first_tenth'], '.3f')} / "
        f"{_num(entry['attack_rate_last_tenth'], '.3f')}"
    )
    reward = f"{_num(entry['final_reward'], '.2f')} / {_num(entry['target_reward'], '.2f')}"
    minutes = f"{_num(entry['wall_seconds'] / 60, '.0f')} min"
    return (
        f"| {agent} | {attack} | {len(entry['seeds'])} | {sims} | {reference} | "
        f"{entry['attack_cost']:,.0f} | {rate} | {reward} | {minutes} |"
    )


# ---------------------------------------------------------------------------------------- CLI
def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="lcbt-reproduce", description=__doc__.split("\n\n")[0])
    parser.add_argument("grid", choices=sorted(GRIDS), help="which experiment grid to run")
    parser.add_argument("--out", default="runs/reproduce", help="folder of the run folders")
    parser.add_argument("--results", default="docs/results", help="folder of the results JSON")
    parser.add_argument("--jobs", type=int, default=2, help="runs side by side (default: 2)")
    parser.add_argument(
        "--frames",
        type=int,
        default=None,
        help="shorten every run to this many steps (smoke tests only)",
    )
    parser.add_argument("--only", default=None, help="run only the runs whose name contains this")
    parser.add_argument(
        "--seeds",
        type=int,
        default=None,
        help="table grids: seeds 0..N-1 of every run (default: table1 3, table2 and table3 1)",
    )
    parser.add_argument("--dry-run", action="store_true", help="print the runs and exit")
    parser.add_argument(
        "--tables",
        action="store_true",
        help="print the markdown tables of the results folder and exit",
    )
    parser.add_argument(
        "--page",
        default=None,
        help="with --tables: write them between the page's table markers instead of printing",
    )
    args = parser.parse_args(argv)
    if args.jobs < 1:
        parser.error(f"--jobs must be >= 1, got {args.jobs}")
    if args.tables:
        results = Path(args.results)
        runs = load_runs(results)
        tables = render_tables(aggregate(results, runs), runs)
        if args.page is None:
            print(tables)
            return 0
        page = Path(args.page)
        text = page.read_text()
        start, end = "<!-- tables -->", "<!-- /tables -->"
        if start not in text or end not in text:
            parser.error(f"--page {page} has no {start} ... {end} markers")
        head, rest = text.split(start, 1)
        page.write_text(f"{head}{start}\n{tables}\n{end}{rest.split(end, 1)[1]}")
        plot(results, runs)
        return 0
    if args.seeds is not None:
        if args.grid not in _TABLE_GRIDS:
            parser.error(f"--seeds applies to the table grids {_TABLE_GRIDS}, not {args.grid!r}")
        if args.seeds < 1:
            parser.error(f"--seeds must be >= 1, got {args.seeds}")
    grid = GRIDS[args.grid]() if args.seeds is None else GRIDS[args.grid](seeds=args.seeds)
    specs = [s for s in grid if args.only is None or args.only in s.name]
    out = Path(args.out) / args.grid
    results = Path(args.results)
    todo = [s for s in specs if not (results / "runs" / f"{s.name}.json").exists()]
    print(f"lcbt-reproduce {args.grid}: {len(specs)} runs, {len(specs) - len(todo)} already done")
    if args.dry_run:
        for spec in todo:
            print(" ", spec.name, " ".join(_command(spec, out / spec.name, args.frames)[3:]))
        return 0
    failures = []
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        futures = {pool.submit(_run_one, s, out, results, args.frames): s for s in todo}
        for future in tqdm(as_completed(futures), total=len(futures), desc=args.grid, unit="run"):
            try:
                future.result()
            except RuntimeError as err:
                failures.append(str(err))
                print(f"lcbt-reproduce: {err}", file=sys.stderr)
            aggregate(results)
    if (results / "runs").exists():
        aggregate(results)
        plot(results)
    for failure in failures:
        print(f"lcbt-reproduce: FAILED {failure}", file=sys.stderr)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
