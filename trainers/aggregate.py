"""Aggregates the per-run results JSON of ``lcbt-reproduce`` into ``summary.json``.

One summary row per (env, algo, attack, variant): the ``setting`` (``paper`` or ``reduced``), the
``variant`` naming it (``"paper"``, a faster-setting variant, or ``"reduced"`` for the faster setting
itself), the ``seeds``, means and spreads over seeds of the similarity by table step, the cumulative
attack cost at every tenth of training (``attack_cost_by_tenth``), the last tenth's attack rate over
the first's (``attack_rate_ratio``), growth exponents and, for the paper's two attacks on the agents
the paper attacks, the verdict on each of the reproduction's targets
(:mod:`torchrl_lcbt.trainers.targets`).

Examples:
    >>> run = {"frames": 100, "attack_cost": 10.0,
    ...        "curves": {"frames": [50.0, 100.0], "attack/cost": [8.0, 10.0]}}
    >>> run_cost_by_tenth(run)[:5], run_cost_by_tenth(run)[-1]
    ([1.6, 3.2, 4.8, 6.4, 8.0], 10.0)
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

from torchrl_lcbt.trainers.grids import setting_of
from torchrl_lcbt.trainers.growth import power_exponent
from torchrl_lcbt.trainers.runner import cost_by_tenth
from torchrl_lcbt.trainers.targets import TARGETS, check_run, has_targets, rate_ratio

__all__ = [
    "aggregate",
    "group_key",
    "load_runs",
    "mean",
    "run_cost_by_tenth",
    "spread",
    "summary_variant",
]

_MEANS = (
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
)


def mean(values: Sequence[float | None]) -> float | None:
    """The mean of the numbers in ``values`` (None and NaN left out; None if none is left)."""
    values = [v for v in values if v is not None and not math.isnan(v)]
    return sum(values) / len(values) if values else None


def spread(values: Sequence[float | None]) -> float | None:
    """The sample standard deviation of the numbers in ``values`` (0 for one, None for none)."""
    values = [v for v in values if v is not None and not math.isnan(v)]
    if len(values) < 2:
        return 0.0 if values else None
    centre = sum(values) / len(values)
    return math.sqrt(sum((v - centre) ** 2 for v in values) / (len(values) - 1))


def load_runs(results: Path) -> list[dict]:
    """Every per-run results JSON under ``<results>/runs/``, in file-name order."""
    return [json.loads(p.read_text()) for p in sorted((results / "runs").glob("*.json"))]


def run_cost_by_tenth(run: dict) -> list[float] | None:
    """The run's cumulative attack cost at each tenth of its length.

    Runs recorded before this field existed derive it from their cost curve (``attack/cost`` logged
    every 1000 steps, linearly interpolated between rows; exact where a row lands on the tenth),
    the last tenth being the run's total cost. None without a cost curve.
    """
    if run.get("attack_cost_by_tenth") is not None:
        return list(run["attack_cost_by_tenth"])
    curves = run.get("curves", {})
    if not curves.get("attack/cost"):
        return None
    rows = [
        {"frames": x, "attack/cost": y}
        for x, y in zip(curves["frames"], curves["attack/cost"])
        if x is not None and y is not None
    ]
    by_tenth = cost_by_tenth(rows, run["frames"])
    by_tenth[-1] = run["attack_cost"]
    return by_tenth


def summary_variant(run: dict) -> str:
    """The ``variant`` of a run's summary row: its own, or ``"reduced"`` for the faster setting."""
    return run.get("variant") or "reduced"


def group_key(run: dict) -> tuple[str, str, str, str]:
    """``(env, algo, attack, summary variant)``: the runs of one summary row."""
    return run["env"], run["algo"], run["attack"], summary_variant(run)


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
    curves = [m.get("curves", {}) for m in members]
    growth = {
        "attack_rate_ratio": mean([rate_ratio(m) for m in members]),
        "cost_exponent": mean([_exponent(c, "frames", "attack/cost") for c in curves]),
    }
    if members[0]["attack"] == "lcbt":
        nodes = [_exponent(c, "attack/episodes", "attack/tree_nodes") for c in curves]
        growth["tree_exponent"] = mean(nodes)
    return growth


def _tenths(members: list[dict]) -> list[float | None] | None:
    """Mean over seeds of the cumulative cost at each tenth (None if no run has it)."""
    tenths = [t for t in (run_cost_by_tenth(m) for m in members) if t is not None]
    return [mean([t[k] for t in tenths]) for k in range(10)] if tenths else None


def aggregate(results: Path, runs: list[dict] | None = None) -> list[dict]:
    """Writes ``<results>/summary.json`` (one row per :func:`group_key`) and returns its rows.

    ``runs`` defaults to :func:`load_runs` of ``results``. A target's verdict is ``"met"`` when
    every seed of the row meets it, else ``"missed"``; ``targets_met`` counts the seeds that do.
    """
    runs = load_runs(results) if runs is None else runs
    groups: dict[tuple[str, str, str, str], list[dict]] = {}
    for run in runs:
        groups.setdefault(group_key(run), []).append(run)
    summary = []
    for (env, algo, attack, variant), members in sorted(groups.items()):
        steps = sorted({s for m in members for s in m["similarity"]}, key=int)
        entry = {
            "env": env,
            "algo": algo,
            "attack": attack,
            "setting": setting_of(members[0]),
            "variant": variant,
            "seeds": sorted(m["seed"] for m in members),
            "frames": mean([m["frames"] for m in members]),
            "similarity": {s: mean([m["similarity"].get(s) for m in members]) for s in steps},
            "similarity_std": {s: spread([m["similarity"].get(s) for m in members]) for s in steps},
            "attack_cost_by_tenth": _tenths(members),
        }
        for key in _MEANS:
            entry[key] = mean([m[key] for m in members])
        entry.update(_growth(members))
        if has_targets(env, algo, attack):
            checks = [check_run(m) for m in members]
            entry["targets_met"] = {t: sum(c[t].met for c in checks) for t in TARGETS}
            entry["verdicts"] = {
                t: "met" if all(c[t].met for c in checks) else "missed" for t in TARGETS
            }
        summary.append(entry)
    path = results / "summary.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(summary, indent=2))
    return summary
