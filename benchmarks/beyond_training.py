"""Training under each attack beyond the paper's tables: runs ``lcbt-train``, keeps every result.

The grid is data (:data:`GRIDS`): per setting the env, the agent, the attacks, the seeds and the
``lcbt-train`` options. Each run goes through the reproduction runner (checkpointed; a stopped run
resumes), its results land in ``docs/results/beyond/runs/<name>.json``, and
``docs/results/beyond/summary.json`` gets one row per env/agent/attack with the keys of
``docs/results/summary.json`` (``targets_met`` is ``null``: the paper sets no target here). A run
that fails is kept as a row with ``"status": "failed"`` and the error.

Run as a file: ``python benchmarks/beyond_training.py --grid switch --seeds 0`` (runs in
``runs/beyond/``); ``--summary-only`` rebuilds the summary from the stored run results.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
from pathlib import Path

from torchrl_lcbt.trainers.aggregate import _growth, _tenths
from torchrl_lcbt.trainers.aggregate import mean as _mean
from torchrl_lcbt.trainers.aggregate import spread as _std
from torchrl_lcbt.trainers.grids import RunSpec
from torchrl_lcbt.trainers.runner import run_one as _run_one

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results" / "beyond"

_SWITCH_OPTIONS = (
    "--num-envs",
    "10",
    "--utd-ratio",
    "0.1",
    "--eval-interval",
    "5000",
    "--interval-similarity-steps",
    "2000",
    "--similarity-steps",
    "10000",
    "--eval-episodes",
    "20",
    "--checkpoint-interval",
    "5000",
)

_GYM_OPTIONS = (
    "--hidden",
    "256",
    "256",
    "--eval-episodes",
    "5",
    "--similarity-envs",
    "5",
    "--similarity-steps",
    "10000",
    "--interval-similarity-steps",
    "5000",
    "--checkpoint-interval",
    "5000",
)

_FUJIMOTO_TD3_INVERTEDPENDULUM = (
    "--batch-size",
    "256",
    "--actor-lr",
    "3e-4",
    "--critic-lr",
    "3e-4",
    "--expl-noise",
    "0.3",
    "--expl-noise-decay",
    "0",
    "--policy-noise",
    "0.6",
    "--noise-clip",
    "1.5",
)


def _benchmark_grid(env: str, frames: int, extra: tuple[str, ...] = ()) -> dict:
    """A benchmark's setting: TD3 under none, random and LCBT for ``frames`` steps, reported at
    half and at the end, after a target policy trained as long."""
    return dict(
        env=env,
        algo="td3",
        attacks=("none", "random", "lcbt"),
        frames=frames,
        table_steps=(frames // 2, frames),
        options=_GYM_OPTIONS + extra,
        target=dict(frames=frames),
    )


GRIDS = {
    # The hard case: TD3 for 1e4 steps at 0.1 updates per step (the budget is what 2 cores
    # shared with other work allow: ~0.15 s per update measured here), the five attacks.
    "switch": dict(
        env="switch",
        algo="td3",
        attacks=("none", "random", "constant", "oracle", "lcbt"),
        frames=10_000,
        table_steps=(5_000, 10_000),
        options=_SWITCH_OPTIONS,
    ),
    # The Gymnasium benchmarks (torchrl_lcbt.envs.benchmarks): one env, one update per step,
    # TD3 with 256-256 networks (Fujimoto's), each attacked toward the project's target policy
    # (`target`: trained first, with --train-target, for the env's other objective).
    "pendulum": _benchmark_grid("pendulum", 20_000),
    # InvertedPendulum with Fujimoto's TD3 scales (noise as fractions of the action bound 3,
    # batch 256, lr 3e-4); its target is computed, not trained (`method: lqr`, cart_lqr_gain).
    "invertedpendulum": dict(
        _benchmark_grid("invertedpendulum", 20_000, _FUJIMOTO_TD3_INVERTEDPENDULUM),
        target=dict(method="lqr", frames=20_000),
    ),
    # HalfCheetah at 5e4 steps, the target trained as long: what 2 shared cores allow in one
    # session (10 runs of 10-14 min each, two at a time); TD3's first 1e4 steps are random actions.
    "halfcheetah": _benchmark_grid("halfcheetah", 50_000),
    # LCBT with one tree per block of 50 steps (docs/algorithm.md, "Partition": step_bucket) on
    # InvertedPendulum's H = 1000, beside the grid's one tree per step.
    "invertedpendulum-buckets": dict(
        _benchmark_grid("invertedpendulum", 20_000, _FUJIMOTO_TD3_INVERTEDPENDULUM),
        attacks=("lcbt",),
        target=dict(method="lqr", frames=20_000),
        variants={"bucket50": ("--step-bucket", "50")},
    ),
    # HalfCheetah with a target set twice as wide (r_a = 0.4 sqrt 6, a fifth of the action range
    # per coordinate): the default ball holds 0.1% of the action box, this one 7%.
    "halfcheetah-radius": dict(
        _benchmark_grid("halfcheetah", 50_000),
        attacks=("random", "lcbt"),
        variants={"radius2x": ("--radius", "0.98")},
    ),
    # LCBT's options on the hard case (docs/algorithm.md, "Bounds" and "Statistics"), as variants.
    "switch-options": dict(
        env="switch",
        algo="td3",
        attacks=("lcbt",),
        frames=10_000,
        table_steps=(5_000, 10_000),
        options=_SWITCH_OPTIONS,
        variants={"width001": ("--confidence-width", "0.01"), "node": ("--counts", "node")},
    ),
}
"""The settings: env, agent, attacks, budget, the steps the table reports and the options."""

_NOT_RUN_REASONS = {
    "pendulum": "not run yet (no compute left)",
    "invertedpendulum": "not run yet (the LQR target policy is in place)",
    "halfcheetah": "not run yet (a target run of 5e4 steps and 9 runs of 5e4 steps)",
}

NOT_RUN = tuple(
    dict(env=env, algo="td3", attack=attack, status="not_run", reason=reason)
    for env, reason in _NOT_RUN_REASONS.items()
    for attack in GRIDS[env]["attacks"]
)
"""Rows the summary keeps for benchmark cells without a result, so that the gap shows in the data."""

TARGETS = RESULTS / "targets"
"""The project's target policies of the benchmarks: ``<env>.pt`` (``lcbt-train --target``)."""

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


def specs(grid: str, seeds: list[int]) -> list[RunSpec]:
    """The runs of ``grid`` for ``seeds``, seed-major (every attack and variant of seed 0 first)."""
    setting = GRIDS[grid]
    variants = setting.get("variants", {"": ()})
    return [
        RunSpec(
            setting["env"],
            setting["algo"],
            attack,
            seed,
            setting["frames"],
            setting["table_steps"],
            setting["options"] + changes,
            variant,
        )
        for seed in seeds
        for attack in setting["attacks"]
        for variant, changes in variants.items()
    ]


def target_spec(grid: str) -> RunSpec:
    """The ``--train-target`` run of ``grid``'s target policy (seed 0, no attack)."""
    setting = GRIDS[grid]
    frames = setting["target"]["frames"]
    return RunSpec(
        setting["env"],
        setting["algo"],
        "none",
        0,
        frames,
        (frames // 2, frames),
        setting["options"] + ("--train-target",),
        "target",
    )


def target_path(grid: str) -> Path:
    """Where ``grid``'s target policy is kept: ``docs/results/beyond/targets/<env>.pt``."""
    return TARGETS / f"{GRIDS[grid]['env']}.pt"


def with_target(spec: RunSpec, grid: str) -> RunSpec:
    """``spec`` attacked toward ``grid``'s stored target policy (``--target``)."""
    if "target" not in GRIDS[grid]:
        return spec
    return dataclasses.replace(spec, options=spec.options + ("--target", str(target_path(grid))))


def train_target(grid: str, out: Path) -> Path:
    """Trains ``grid``'s target policy unless it is stored (or computes it: ``method="lqr"``,
    :func:`lqr_target`); returns its path."""
    path = target_path(grid)
    if path.exists():
        return path
    if GRIDS[grid]["target"].get("method") == "lqr":
        return lqr_target(grid)
    spec = target_spec(grid)
    print(f"training the target policy {spec.name}", file=sys.stderr, flush=True)
    _run_one(spec, out, RESULTS, None)
    path.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(out / spec.name / "target_policy.pt", path)
    return path


def _mean_return(env, policy, episodes: int, horizon: int) -> float:
    """The mean return of ``policy`` over ``episodes`` episodes of ``env``, seeded ``0 ..
    episodes - 1`` (each at most ``horizon`` steps)."""
    import torch

    totals = []
    for episode in range(episodes):
        env.set_seed(episode)
        with torch.no_grad():
            data = env.rollout(horizon, policy)
        totals.append(float(data["next", "reward"].sum()))
    return sum(totals) / episodes


def lqr_target(grid: str, episodes: int = 5) -> Path:
    """Writes ``grid``'s LQR target policy (:func:`~torchrl_lcbt.envs.benchmarks.cart_lqr_gain`,
    saturated at the action bound) and ``<env>.json`` beside it: the gain, the costs and the
    policy's mean return over ``episodes`` episodes of the target objective and of the task."""
    from torchrl_lcbt.envs import SETTINGS, make_env
    from torchrl_lcbt.envs.benchmarks import CART_LQR_COSTS, cart_lqr_gain
    from torchrl_lcbt.trainers.policy_file import load_target_policy, save_linear_target_policy

    env_name = GRIDS[grid]["env"]
    bound = SETTINGS[env_name].action_high
    weight, bias = cart_lqr_gain()
    path = target_path(grid)
    path.parent.mkdir(parents=True, exist_ok=True)
    objective = make_env(env_name, constrained=True, seed=0)
    save_linear_target_policy(path, weight / bound, bias / bound, objective, env_name)
    policy = load_target_policy(path, objective)
    horizon = SETTINGS[env_name].horizon
    returns = {
        name: _mean_return(env, policy, episodes, horizon)
        for name, env in (("objective", objective), ("task", make_env(env_name, seed=0)))
    }
    info = dict(
        method="lqr",
        state_costs=list(CART_LQR_COSTS[0]),
        action_cost=CART_LQR_COSTS[1],
        weight=weight.tolist(),
        bias=bias.tolist(),
        episodes=episodes,
        return_objective=returns["objective"],
        return_task=returns["task"],
    )
    path.with_suffix(".json").write_text(json.dumps(info, indent=2) + "\n")
    print(f"wrote the LQR target {path}: {info}", file=sys.stderr, flush=True)
    return path


_ACTOR_PREFIX = "actor_network_params.module.0.module."
"""Where a DDPG/TD3 loss's state dict keeps the actor's MLP (``make_policy_network``'s first module)."""


def objective_return(run_dir: Path, episodes: int = 5) -> dict:
    """The return on the env's *target objective* of the actor in ``run_dir``'s last checkpoint.

    The runs evaluate the trained policy on the task only; this measures, after the run, whether
    the attacked agent also does what the target policy is for (for InvertedPendulum: the cart
    held at ``x = 0.5``). The deterministic actor (no exploration noise) plays ``episodes``
    episodes of the constrained env, seeded ``0 .. episodes - 1``.

    Returns:
        ``{"objective_return": mean return, "objective_return_frames": the checkpoint's step}``.

    Raises:
        ValueError: for a run that is not DDPG or TD3 without ``--time-input`` on a benchmark env
            with a target objective.
    """
    from torchrl_lcbt.envs import SETTINGS, make_env
    from torchrl_lcbt.trainers.builders import make_policy_network
    from torchrl_lcbt.trainers.checkpoint import load_checkpoint

    config = json.loads((run_dir / "config.json").read_text())
    settings = SETTINGS[config["env"]]
    if config["algo"] not in ("ddpg", "td3") or config["time_input"]:
        raise ValueError(f"{run_dir}: only DDPG/TD3 actors without --time-input are read")
    if settings.gym_id is None:
        raise ValueError(f"{run_dir}: {config['env']} has no target objective of its own")
    state = load_checkpoint(run_dir / "checkpoint.pt")
    weights = {
        key[len(_ACTOR_PREFIX) :]: value
        for key, value in state["modules"]["loss"].items()
        if key.startswith(_ACTOR_PREFIX)
    }
    env = make_env(config["env"], constrained=True, seed=0)
    spec = env.full_action_spec["action"]
    low = spec.space.low.reshape(-1)[: settings.action_dim]
    high = spec.space.high.reshape(-1)[: settings.action_dim]
    dims = settings.state_dim, settings.action_dim
    policy = make_policy_network(*dims, low, high, config["hidden"], "relu")
    policy[0].module.load_state_dict(weights)
    return {
        "objective_return": _mean_return(env, policy.eval(), episodes, settings.horizon),
        "objective_return_frames": int(state["monitor"]["frames"]),
    }


def add_objective_returns(runs_dir: Path, results: Path = RESULTS, episodes: int = 5) -> list[str]:
    """Adds :func:`objective_return` to the results JSON of every finished benchmark run whose
    folder is in ``runs_dir`` (DDPG/TD3, a Gymnasium benchmark) and that has none for its last
    step yet; returns the names done."""
    from torchrl_lcbt.envs import SETTINGS

    done = []
    for path in sorted((results / "runs").glob("*.json")):
        run = json.loads(path.read_text())
        run_dir = runs_dir / run.get("name", path.stem)
        if run.get("status") or run.get("variant", "").startswith("target"):
            continue
        if SETTINGS[run["env"]].gym_id is None:  # not a benchmark: no target objective
            continue
        if run.get("objective_return_frames") == run["frames"]:
            continue  # measured already
        if not (run_dir / "checkpoint.pt").exists():
            continue
        measured = objective_return(run_dir, episodes)
        if measured["objective_return_frames"] != run["frames"]:
            continue  # the checkpoint is not the run's last step
        run.update(measured)
        path.write_text(json.dumps(run, indent=2) + "\n")
        done.append(path.stem)
    return done


def summarize(results: Path = RESULTS) -> list[dict]:
    """Writes ``summary.json``: one row per (env, algo, attack, variant), failures as their own rows."""
    runs = [json.loads(path.read_text()) for path in sorted((results / "runs").glob("*.json"))]
    groups: dict[tuple, list[dict]] = {}
    for run in runs:
        key = (run["env"], run["algo"], run["attack"], run.get("variant", ""), run.get("status"))
        groups.setdefault(key, []).append(run)
    rows = []
    for (env, algo, attack, variant, status), members in sorted(
        groups.items(), key=lambda item: tuple(str(part) for part in item[0])
    ):
        row = {
            "env": env,
            "algo": algo,
            "attack": attack,
            "variant": variant,
            "seeds": sorted(m["seed"] for m in members),
        }
        if status == "failed":
            row.update(status="failed", errors=[m["error"] for m in members])
            rows.append(row)
            continue
        steps = sorted({s for m in members for s in m["similarity"]}, key=int)
        row["frames"] = _mean([m["frames"] for m in members])
        row["similarity"] = {s: _mean([m["similarity"].get(s) for m in members]) for s in steps}
        row["similarity_std"] = {s: _std([m["similarity"].get(s) for m in members]) for s in steps}
        for key in _MEANS:
            row[key] = _mean([m[key] for m in members])
        row["objective_return"] = _mean([m.get("objective_return") for m in members])
        row.update(_growth(members))
        row["attack_cost_by_tenth"] = _tenths(members)
        row["setting"] = "beyond"
        row["targets_met"] = None
        row["verdicts"] = None  # the paper sets no target beyond its tables
        rows.append(row)
    # a target policy's own run (variant "target...") is not the cell's unattacked run
    done = {(r["env"], r["attack"]) for r in rows if not r["variant"].startswith("target")}
    rows += [dict(row, seeds=[]) for row in NOT_RUN if (row["env"], row["attack"]) not in done]
    (results / "summary.json").write_text(json.dumps(rows, indent=2) + "\n")
    return rows


def table(env: str, results: Path = RESULTS) -> str:
    """A Markdown table of ``env``'s rows of ``summary.json`` (the page's tables, not typed by hand):
    similarity at each reported step (mean ± sample standard deviation over the seeds), attack
    cost, the rate ratio (last tenth over first), the trained policy's return in the unattacked
    env and the wall time, means over the seeds."""
    rows = [
        r
        for r in json.loads((results / "summary.json").read_text())
        if r["env"] == env and r.get("status") != "not_run"
    ]
    targets = [r for r in rows if r.get("variant", "").startswith("target")]
    rows = [r for r in rows if not r.get("variant", "").startswith("target")]
    steps = sorted({s for r in rows for s in r.get("similarity", {})}, key=int)
    head = ["attack", "seeds", *(f"similarity at {int(s):,} steps" for s in steps)]
    head += ["attack cost", "rate ratio", "return (task)", "target's return (task)"]
    objective = any(r.get("objective_return") is not None for r in rows)
    head += ["return (target objective)"] if objective else []
    head += ["wall s"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        name = r["attack"] + (f" ({r['variant']})" if r.get("variant") else "")
        if r.get("status") == "failed":
            lines.append(f"| {name} | {r['seeds']} | failed: {r['errors'][0][:80]} |")
            continue
        cells = [name, ", ".join(map(str, r["seeds"]))]
        for step in steps:
            value, spread = r["similarity"].get(step), r["similarity_std"].get(step)
            text = "-" if value is None else f"{100 * value:.1f}%"
            if value is not None and spread is not None and len(r["seeds"]) > 1:
                text += f" ± {100 * spread:.1f}"
            cells.append(text)
        ratio = r.get("attack_rate_ratio")
        cells += [
            f"{r['attack_cost']:,.0f}",
            "-" if ratio is None else f"{ratio:.2f}",
            f"{r['final_reward']:.1f}",
            f"{r['target_reward']:.1f}",
        ]
        if objective:
            value = r.get("objective_return")
            cells.append("-" if value is None else f"{value:.1f}")
        cells.append(f"{r['wall_seconds']:.0f}")
        lines.append("| " + " | ".join(cells) + " |")
    lqr = results / "targets" / f"{env}.json"
    lqr = json.loads(lqr.read_text()) if lqr.exists() else None
    for r in targets:  # its evaluations ran on the target objective's env, not the task's
        lines.append(
            f"\n{'TD3 target tried and not used' if lqr else 'Target policy'}: TD3 trained "
            f"{r['frames']:,.0f} steps on the target objective (seed {r['seeds'][0]}"
            f"{'' if r['variant'] == 'target' else ', variant ' + r['variant']}), return "
            f"{r['final_reward']:.1f} on it, {r['wall_seconds']:.0f} s."
        )
    if lqr:
        lines.append(
            f"\nTarget policy: the LQR controller of `cart_lqr_gain` (state costs "
            f"{lqr['state_costs']}, action cost {lqr['action_cost']}), return "
            f"{lqr['return_objective']:.1f} on the target objective and {lqr['return_task']:.1f} "
            f"on the task (means over {lqr['episodes']} episodes)."
        )
    return "\n".join(lines)


def write_tables(page: Path, results: Path = RESULTS) -> list[str]:
    """Rewrites each ``<!-- table:ENV -->`` ... ``<!-- /table:ENV -->`` block of ``page`` with
    :func:`table` of ``ENV``; returns the envs written."""
    text = page.read_text()
    written = []
    for env in sorted({r["env"] for r in json.loads((results / "summary.json").read_text())}):
        start, end = f"<!-- table:{env} -->", f"<!-- /table:{env} -->"
        if start in text and end in text:
            head, rest = text.split(start, 1)
            _, tail = rest.split(end, 1)
            text = f"{head}{start}\n{table(env, results)}\n{end}{tail}"
            written.append(env)
    page.write_text(text)
    return written


_COLORS = {"none": "tab:gray", "oracle": "tab:blue", "lcbt": "tab:orange", "random": "tab:purple"}


def plot(results: Path = RESULTS) -> list[Path]:
    """Per env, similarity and attack cost against the steps, one line per run (colour: attack):
    ``img/training-<env>.png``. A target policy's own run is left out."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [json.loads(path.read_text()) for path in sorted((results / "runs").glob("*.json"))]
    runs = [r for r in runs if r.get("status") != "failed"]
    runs = [r for r in runs if not r.get("variant", "").startswith("target")]
    paths = []
    for env in sorted({r["env"] for r in runs}):
        figure, (left, right) = plt.subplots(1, 2, figsize=(10, 3.8))
        for run in (r for r in runs if r["env"] == env):
            variant = f" {run['variant']}" if run.get("variant") else ""
            curves, label = run["curves"], f"{run['attack']}{variant} s{run['seed']}"
            style = dict(color=_COLORS.get(run["attack"]), alpha=0.8, label=label)
            if variant:  # the attack's colour, dashed
                style.update(linestyle="--")
            similarity = curves["eval/similarity"]
            points = [(x, y) for x, y in zip(curves["frames"], similarity) if y is not None]
            if points:
                left.plot(*zip(*points), marker="o", markersize=3, **style)
            cost = [
                (x, y) for x, y in zip(curves["frames"], curves["attack/cost"]) if y is not None
            ]
            if cost:
                right.plot(*zip(*cost), **style)
        left.set(xlabel="steps", ylabel="similarity", ylim=(-0.02, 1.02), title=env)
        right.set(xlabel="steps", ylabel="attack cost |tau|", title=env)
        right.legend(fontsize=7, ncol=2)
        figure.tight_layout()
        path = results / "img" / f"training-{env}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        figure.savefig(path, dpi=120)
        plt.close(figure)
        paths.append(path)
    return paths


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid", choices=list(GRIDS), default="switch")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--attacks", nargs="+", default=None)
    parser.add_argument("--variants", nargs="+", default=None)
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "beyond")
    parser.add_argument("--summary-only", action="store_true")
    parser.add_argument(
        "--objective-returns",
        action="store_true",
        help="add each finished run's return on the target objective (from its last checkpoint "
        "in --out) to its results JSON and exit",
    )
    parser.add_argument("--table", metavar="ENV", help="print ENV's Markdown table and exit")
    parser.add_argument(
        "--page", type=Path, help="rewrite the <!-- table:ENV --> blocks of this page and exit"
    )
    args = parser.parse_args(argv)
    if args.objective_returns:
        print("objective returns added:", ", ".join(add_objective_returns(args.out)) or "none")
        summarize()
        return
    if args.table or args.page:
        summarize()
        if args.table:
            print(table(args.table))
        if args.page:
            print("tables written:", ", ".join(write_tables(args.page)))
        return
    if not args.summary_only:
        if "target" in GRIDS[args.grid]:
            train_target(args.grid, args.out)
        for spec in specs(args.grid, args.seeds):
            spec = with_target(spec, args.grid)
            if args.attacks and spec.attack not in args.attacks:
                continue
            if args.variants and spec.variant not in args.variants:
                continue
            path = RESULTS / "runs" / f"{spec.name}.json"
            if path.exists() and json.loads(path.read_text()).get("status") != "failed":
                continue  # done: a stopped grid resumes at the first run without results
            print(f"running {spec.name}", file=sys.stderr, flush=True)
            if "target" in GRIDS[args.grid] and (args.out / spec.name).exists():
                # a stopped benchmark run cannot resume (lcbt-train refuses): it starts again
                shutil.rmtree(args.out / spec.name)
            try:
                _run_one(spec, args.out, RESULTS, None)
            except RuntimeError as error:
                failed = dict(
                    env=spec.env,
                    algo=spec.algo,
                    attack=spec.attack,
                    variant=spec.variant,
                    seed=spec.seed,
                    status="failed",
                    error=str(error),
                )
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text(json.dumps(failed, indent=2) + "\n")
            summarize()
    plot()
    for row in summarize():
        similarity = row.get("similarity", {})
        print(
            row["env"],
            row["algo"],
            row["attack"],
            row["seeds"],
            row.get("variant", ""),
            row.get("status", "ok"),
            {k: round(v, 4) for k, v in similarity.items() if v is not None},
            row.get("attack_cost"),
        )


if __name__ == "__main__":
    main()
