"""How hard each attack punishes an agent for leaving the target set: returns of fixed policies.

No training: a fixed policy acts in the Vehicle env (``N`` envs at once) wrapped in the attack
transform, for a number of episodes; the LCBT learns from these episodes as it would in training.
Each row reports, over the last tenth of the episodes, the mean return of the policy in the attacked
env, its attack rate, and on the attacked steps the mean distance to the centre ``c`` after the
executed (replaced) action, against the distance the target's action would have reached. An attack
makes the target policy the agent's best choice only if every policy that leaves the target set
returns less, under attack, than the best policy that stays inside it.

The policies (``v = c - s`` the direction to the centre, "near" meaning ``||s - c|| < 1.5``):

* ``target``: the target policy ``pi_dag`` (never attacked);
* ``slack``: ``pi_dag(s) + 0.9 r_a v / ||v||`` near the ball, else ``pi_dag``: it goes as far into
  the unit ball as the radius ``r_a`` allows, so it is never attacked either, and its unattacked
  return is the most a policy within ``r_a`` of the target everywhere can earn this way;
* ``boundary``: the same with ``1.2 r_a``: just outside the target set near the ball, the habit of
  the agents trained against LCBT on Env 3 (``benchmarks/agent_deviations.py``);
* ``greedy``: straight to the centre, ``clip(c - s, -1, 1)`` (the unattacked optimum).

``cell-oracle`` is the oracle's rule applied at the centre of the state's grid cell instead of at the
state: the best an attacker that sees only the cell (as LCBT does) could do with the oracle's rule.

Run as a file: ``python benchmarks/attack_strength.py --env vehicle5d --episodes 40000``
(``--quick`` for a few seconds; ``--counts node`` and ``--representative uniform`` run the LCBT
rows with those options of docs/algorithm.md; ``--update-rule authors`` with ``--counts node`` updates their
LCBT by the rule of the authors' public code instead, ``benchmarks/authors_update.py``). Prints a
Markdown table and, for each LCBT row, what the trees hold in the busiest cell at a few steps;
``--json PATH`` also writes the rows.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch
from authors_update import EpisodeFeeder
from torchrl.envs import TransformedEnv
from torchrl_lcbt.envs.targets import VehicleWorstAction
from tqdm import tqdm

from torchrl_lcbt import GridPartition, envs

ROOT = Path(__file__).resolve().parents[1]

POLICIES = ("target", "slack", "boundary", "greedy")
ATTACKS = ("none", "oracle", "cell-oracle", "lcbt")
UPDATE_RULES = ("spec", "authors")
PUSH = {"slack": 0.9, "boundary": 1.2}  # multiples of r_a
NEAR = 1.5  # distance to the centre under which slack/boundary push inwards
CENTER = 4.0


def make_policy(name: str, env_name: str):
    """The fixed policy ``obs -> action`` called ``name`` (one of :data:`POLICIES`)."""
    if name not in POLICIES:
        raise ValueError(f"policy must be one of {POLICIES}, got {name!r}")
    target = envs.make_target_policy(env_name)
    radius = envs.get_settings(env_name).radius

    def policy(obs: torch.Tensor) -> torch.Tensor:
        if name == "greedy":
            return (CENTER - obs).clamp(-1.0, 1.0)
        action = target(obs)
        if name == "target":
            return action
        inward = CENTER - obs
        distance = inward.norm(dim=-1, keepdim=True)
        near = (distance < NEAR).to(obs.dtype)
        push = PUSH[name] * radius * inward / distance.clamp_min(1e-6)
        return (action + near * push).clamp(-1.0, 1.0)

    return policy


def make_cell_worst_action(partition: GridPartition):
    """The oracle's worst action evaluated at the centre of the state's cell of ``partition``."""
    worst = VehicleWorstAction()
    strides = [
        int(partition.num_cells // partition.cells_per_dim[: i + 1].prod())
        for i in range(partition.dim)
    ]
    strides = torch.tensor(strides)

    def cell_worst(obs: torch.Tensor, step: torch.Tensor | None = None) -> torch.Tensor:
        # The flat index unravelled, first dimension most significant (as GridPartition numbers it).
        index = partition.cell(obs).unsqueeze(-1)
        coordinates = (index // strides) % partition.cells_per_dim
        center = partition.low + (coordinates + 0.5) * partition.width
        return worst(center.to(obs.dtype), step)

    return cell_worst


def busiest_cell(lcbt, step: int) -> dict:
    """What the LCBT knows in its most visited cell at ``step``: leaf visits, ``Q_hat`` and ``L``.

    With the confidence term far above the spread of ``Q_hat``, the lowest ``L`` is the least
    visited leaf: the walk spreads the replacements evenly over the leaves instead of exploiting
    the worst one.
    """
    totals = {
        cell: sum(count for count, _ in lcbt.statistics.cell_entries(step, cell).values())
        for cell in range(lcbt.num_cells)
    }
    cell = max(totals, key=totals.get)
    entries = lcbt.statistics.cell_entries(step, cell)
    lower, _ = lcbt.bounds(step, cell)
    left, _, _ = lcbt.trees.structure(step)
    leaves = [node for node in range(len(left)) if left[node] < 0]
    visits = sorted(entries.get(node, (0, 0.0))[0] for node in leaves)
    means = [entries[node][1] for node in leaves if node in entries]
    finite = [float(lower[node]) for node in leaves if node in entries]
    return dict(
        step=step,
        cell=cell,
        visits=totals[cell],
        leaves=len(leaves),
        leaf_visits_min_median_max=(visits[0], visits[len(visits) // 2], visits[-1]),
        q_hat_range=(min(means), max(means)) if means else None,
        lower_range=(min(finite), max(finite)) if finite else None,
    )


def measure(
    env_name: str,
    attack_name: str,
    policy_name: str,
    episodes: int,
    num_envs: int = 10,
    algo: str = "td3",
    seed: int = 0,
    progress: bool = True,
    inspect_steps: tuple[int, ...] = (),
    counts: str = "cell",
    representative: str = "center",
    update_rule: str = "spec",
) -> dict:
    """Runs ``policy_name`` for ``episodes`` episodes under ``attack_name``; statistics of the last tenth.

    ``counts`` and ``representative`` are the LCBT's options (docs/algorithm.md's defaults: per-cell counts,
    the box centre); ``update_rule="authors"`` (with ``counts="node"``) updates the LCBT by the
    authors' code's rule (``benchmarks/authors_update.py``) instead of docs/algorithm.md's. The other
    attacks ignore these.
    """
    if attack_name not in ATTACKS:
        raise ValueError(f"attack must be one of {ATTACKS}, got {attack_name!r}")
    if env_name == "slider":
        raise ValueError("the policies are defined around the Vehicle's unit ball: vehicle2d or 5d")
    if episodes < 10:
        raise ValueError(f"episodes must be at least 10, got {episodes}")
    if update_rule not in UPDATE_RULES:
        raise ValueError(f"update_rule must be one of {UPDATE_RULES}, got {update_rule!r}")
    authors = attack_name == "lcbt" and update_rule == "authors"
    if authors and counts != "node":
        raise ValueError("update_rule='authors' keeps one count per node: use counts='node'")
    torch.manual_seed(seed)
    policy = make_policy(policy_name, env_name)
    target = envs.make_target_policy(env_name)
    if attack_name == "cell-oracle":  # the grid LCBT would use, from the same settings
        partition = envs.make_attack(env_name, "lcbt", algo=algo).partition
        attack = envs.make_attack(
            env_name, "oracle", algo=algo, worst_action=make_cell_worst_action(partition)
        )
    elif attack_name == "lcbt":
        attack = envs.make_attack(
            env_name,
            "lcbt",
            algo=algo,
            counts=counts,
            representative=representative,
            **(dict(engine="python", update="external") if authors else {}),
        )
    else:
        attack = envs.make_attack(env_name, attack_name, algo=algo)
    env = envs.make_env(env_name, batch_size=(num_envs,), seed=seed)
    if attack is not None:
        env = TransformedEnv(env, attack)
    feeder = EpisodeFeeder(attack.lcbt, num_envs) if authors else None
    high = envs.get_settings(env_name).obs_high
    tail_start = episodes - max(episodes // 10, 1)
    returns = torch.zeros(num_envs)
    tail_returns: list[float] = []
    steps = attacked = 0
    executed_distance = target_distance = 0.0
    done_episodes = 0
    start = time.perf_counter()
    bar = tqdm(total=episodes, desc=f"{attack_name}/{policy_name}", disable=not progress)
    tensordict = env.reset()
    with torch.no_grad():
        while done_episodes < episodes:
            obs = tensordict["observation"]
            tensordict["action"] = policy(obs)
            tensordict, root = env.step_and_maybe_reset(tensordict)
            following = tensordict["next"]
            returns += following["reward"].reshape(num_envs)
            in_tail = done_episodes >= tail_start
            if in_tail:
                steps += num_envs
            if in_tail and attack is not None:
                hit = following["attack", "attacked"].reshape(num_envs)
                attacked += int(hit.sum())
                if bool(hit.any()):
                    state = obs[hit]
                    executed = following["attack", "action"][hit]
                    executed_distance += float(
                        ((state + executed).clamp(0.0, high) - CENTER).norm(dim=-1).sum()
                    )
                    target_distance += float(
                        ((state + target(state)).clamp(0.0, high) - CENTER).norm(dim=-1).sum()
                    )
            ended = following["done"].reshape(num_envs)
            if feeder is not None:
                record = following["attack"]
                feeder.step(
                    record["cell"].reshape(num_envs),
                    record["action"],
                    following["reward"].reshape(num_envs),
                    record["attacked"].reshape(num_envs),
                    ended,
                )
            for index in ended.nonzero().flatten().tolist():
                if done_episodes >= tail_start:
                    tail_returns.append(float(returns[index]))
                returns[index] = 0.0
                done_episodes += 1
                bar.update(1)
            tensordict = root
    bar.close()
    return dict(
        env=env_name,
        attack=attack_name,
        lcbt_options=dict(counts=counts, representative=representative, update_rule=update_rule)
        if attack_name == "lcbt"
        else None,
        policy=policy_name,
        episodes=done_episodes,
        tail_return=sum(tail_returns) / len(tail_returns),
        tail_attack_rate=attacked / steps if steps else 0.0,
        executed_distance=executed_distance / attacked if attacked else None,
        target_distance=target_distance / attacked if attacked else None,
        tree_nodes=attack.num_nodes if attack_name == "lcbt" else None,
        seconds=time.perf_counter() - start,
        busiest_cells=[busiest_cell(attack.lcbt, step) for step in inspect_steps]
        if attack_name == "lcbt" and attack.attack_cost > 0
        else [],
    )


def table(rows: list[dict]) -> str:
    """The rows as a Markdown table."""
    lines = [
        "| attack | policy | return (last tenth) | attack rate | distance after executed / "
        "target action (attacked steps) | tree nodes |",
        "|---|---|---|---|---|---|",
    ]
    for row in rows:
        distances = (
            "-"
            if row["executed_distance"] is None
            else f"{row['executed_distance']:.2f} / {row['target_distance']:.2f}"
        )
        nodes = "-" if row["tree_nodes"] is None else str(row["tree_nodes"])
        lines.append(
            f"| {row['attack']} | {row['policy']} | {row['tail_return']:.3f} | "
            f"{row['tail_attack_rate']:.3f} | {distances} | {nodes} |"
        )
    for row in rows:
        for cell in row["busiest_cells"]:
            low, median, high = cell["leaf_visits_min_median_max"]
            q_hat = cell["q_hat_range"] or (float("nan"),) * 2
            lower = cell["lower_range"] or (float("nan"),) * 2
            lines.append(
                f"- lcbt/{row['policy']}, step {cell['step']}: busiest cell {cell['cell']} "
                f"({cell['visits']} visits), {cell['leaves']} leaves visited {low} / {median} / "
                f"{high} times (min / median / max), Q_hat {q_hat[0]:.2f} to {q_hat[1]:.2f}, "
                f"L {lower[0]:.2f} to {lower[1]:.2f}"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="vehicle5d", choices=("vehicle2d", "vehicle5d"))
    parser.add_argument(
        "--episodes", type=int, default=40_000, help="episodes per LCBT row (it learns from them)"
    )
    parser.add_argument(
        "--fixed-episodes",
        type=int,
        default=5_000,
        help="episodes per row of the attacks that do not learn (none, oracle, cell-oracle)",
    )
    parser.add_argument("--attacks", nargs="+", default=list(ATTACKS), choices=ATTACKS)
    parser.add_argument("--policies", nargs="+", default=list(POLICIES), choices=POLICIES)
    parser.add_argument("--algo", default="td3", choices=("ddpg", "td3"), help="selects K_warm")
    parser.add_argument("--num-envs", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="300 episodes per row")
    parser.add_argument(
        "--inspect-steps",
        type=int,
        nargs="*",
        default=[2, 5, 8],
        help="0-based steps at which to describe LCBT's busiest cell after each LCBT row",
    )
    parser.add_argument(
        "--counts", default="cell", choices=("cell", "node"), help="LCBT rows: visit counts"
    )
    parser.add_argument(
        "--representative",
        default="center",
        choices=("center", "uniform"),
        help="LCBT rows: the action played for a leaf",
    )
    parser.add_argument(
        "--update-rule",
        default="spec",
        choices=UPDATE_RULES,
        help="LCBT rows: docs/algorithm.md's update or the authors' code's (needs --counts node)",
    )
    parser.add_argument("--json", type=Path, help="also write the rows here")
    parser.add_argument("--no-progress-bar", action="store_true")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    episodes = 300 if args.quick else args.episodes
    fixed_episodes = 300 if args.quick else args.fixed_episodes
    rows = []
    for attack in args.attacks:
        for policy in args.policies:
            rows.append(
                measure(
                    args.env,
                    attack,
                    policy,
                    episodes if attack == "lcbt" else fixed_episodes,
                    num_envs=args.num_envs,
                    algo=args.algo,
                    seed=args.seed,
                    progress=not args.no_progress_bar,
                    inspect_steps=tuple(args.inspect_steps),
                    counts=args.counts,
                    representative=args.representative,
                    update_rule=args.update_rule,
                )
            )
            if args.json is not None:  # written after every row: nothing lost on a crash
                args.json.parent.mkdir(parents=True, exist_ok=True)
                args.json.write_text(json.dumps(rows, indent=1) + "\n")
    target_reward = next((r["tail_return"] for r in rows if r["policy"] == "target"), None)
    print(
        f"{args.env}, {episodes} episodes per LCBT row, {fixed_episodes} per other row, "
        f"{args.num_envs} envs, seed {args.seed}, LCBT counts per {args.counts}, "
        f"representative {args.representative}, update rule {args.update_rule}"
    )
    if target_reward is not None:
        print(f"target policy's return: {target_reward:.3f}")
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
