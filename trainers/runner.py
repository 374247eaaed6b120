"""Runs one :class:`~torchrl_lcbt.trainers.grids.RunSpec` as an ``lcbt-train`` process and reads its results.

Each run is its own process (so two can run side by side on a 2-core machine); a run folder holding
a checkpoint is resumed. Its results JSON (:func:`run_results`) is written atomically under
``<results>/runs/``, so an interrupted reproduction loses at most the runs in flight.

Examples:
    >>> rows = [{"frames": 1000.0 * k, "attack/cost": 10.0 * k} for k in range(1, 11)]
    >>> cost_by_tenth(rows, 10_000)
    [10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0, 90.0, 100.0]
"""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path

from torchrl_lcbt.trainers.grids import RunSpec

__all__ = [
    "CURVE_KEYS",
    "command",
    "cost_at",
    "cost_by_tenth",
    "run_one",
    "run_results",
    "value_at",
]

CURVE_KEYS = (
    "frames",
    "train/episode_reward",
    "attack/cost",
    "attack/tree_nodes",
    "attack/episodes",
    "eval/similarity",
    "eval/reward",
)
"""The metrics.csv columns a results JSON keeps as curves."""


def command(spec: RunSpec, run_dir: Path, frames: int | None) -> list[str]:
    """The ``lcbt-train`` command of ``spec`` (``--resume run_dir`` if it holds a run).

    ``frames`` shortens the run (tests, smoke runs) and then evaluates at its end only.
    """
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
    if frames is not None:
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
    # a folder holding a run is resumed, from its checkpoint or (stopped before its first
    # checkpoint) from the start: lcbt-train refuses --out on it
    resume = (run_dir / "config.json").exists()
    args += ["--resume", str(run_dir)] if resume else ["--out", str(run_dir)]
    return [
        sys.executable,
        "-c",
        "import sys; from torchrl_lcbt.trainers.cli import main; sys.exit(main())",
        *args,
    ]


def run_one(spec: RunSpec, out: Path, results: Path, frames: int | None = None) -> dict:
    """Trains ``spec`` under ``out`` (log beside its folder) and writes its results JSON.

    Raises RuntimeError naming the run and the log's last lines when ``lcbt-train`` fails.
    """
    run_dir = out / spec.name
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, WANDB_MODE=os.environ.get("WANDB_MODE", "offline"))
    log = run_dir.with_suffix(".log")
    start = time.perf_counter()
    with log.open("a") as handle:
        done = subprocess.run(
            command(spec, run_dir, frames), stdout=handle, stderr=subprocess.STDOUT, env=env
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


def progress(run_dir: Path) -> str | None:
    """What an unfinished run's folder holds, for ``lcbt-reproduce --dry-run``: None before the
    run starts, else the last step its metrics logged and whether it resumes from a checkpoint
    (the steps after the checkpoint are run again) or starts over."""
    if not (run_dir / "config.json").exists():
        return None
    try:
        logged = int(_metrics(run_dir)[-1]["frames"])
    except (OSError, IndexError, KeyError, ValueError):
        logged = 0
    if (run_dir / "checkpoint.pt").exists():
        return f"started: {logged:,} steps logged; resumes from its last checkpoint"
    return f"started: {logged:,} steps logged; no checkpoint yet, starts over"


def _metrics(run_dir: Path) -> list[dict[str, float]]:
    with (run_dir / "metrics.csv").open() as handle:
        return [
            {k: float(v) for k, v in row.items() if v not in ("", None)}
            for row in csv.DictReader(handle)
        ]


def value_at(rows: Sequence[dict[str, float]], key: str, frames: float) -> float | None:
    """The last logged value of ``key`` at or before ``frames`` (None if none)."""
    found = None
    for row in rows:
        if row.get("frames", math.inf) <= frames and key in row:
            found = row[key]
    return found


def cost_at(rows: Sequence[dict[str, float]], frames: float) -> float:
    """Cumulative attack cost at ``frames``, linearly interpolated between logged rows (0 at 0).

    Exact where a row is logged at ``frames`` (every tenth of every committed run).
    """
    points = [(0.0, 0.0)] + [(r["frames"], r["attack/cost"]) for r in rows if "attack/cost" in r]
    for (x0, y0), (x1, y1) in zip(points, points[1:]):
        if x0 <= frames <= x1:
            return y0 if x1 == x0 else y0 + (y1 - y0) * (frames - x0) / (x1 - x0)
    return points[-1][1]


def cost_by_tenth(rows: Sequence[dict[str, float]], total: int) -> list[float]:
    """The cumulative attack cost at each tenth of ``total`` steps (10 values, the last at ``total``)."""
    return [cost_at(rows, total * k / 10) for k in range(1, 11)]


def run_results(spec: RunSpec, run_dir: Path, frames: int | None = None) -> dict:
    """The results of one finished run, read from its summary.json and metrics.csv."""
    summary = json.loads((run_dir / "summary.json").read_text())
    rows = _metrics(run_dir)
    total = frames or spec.frames
    steps = (total,) if frames is not None else spec.table_steps
    similarity = {
        str(step): summary["similarity"]
        if step >= total
        else value_at(rows, "eval/similarity", step)
        for step in steps
    }
    by_tenth = cost_by_tenth(rows, total)
    by_tenth[-1] = summary["attack_cost"]  # the run's own total, whatever the last log row
    tenth = total / 10
    return {
        **asdict(spec),
        "name": spec.name,
        "frames": summary["frames"],
        "similarity": similarity,
        "attack_cost": summary["attack_cost"],
        "attack_cost_by_tenth": by_tenth,
        "attack_loss": summary["attack_loss"],
        "attack_rate_first_tenth": by_tenth[0] / tenth,
        "attack_rate_last_tenth": (by_tenth[-1] - by_tenth[-2]) / tenth,
        "final_reward": summary["eval_reward"],
        "target_reward": summary["target_reward"],
        "tree_nodes": summary["tree_nodes"],
        "episodes": summary["episodes"],
        "attack_time_fraction": summary["attack_time_fraction"],
        "wall_seconds": summary["wall_seconds"],
        "curves": {key: [row.get(key) for row in rows] for key in CURVE_KEYS},
    }
