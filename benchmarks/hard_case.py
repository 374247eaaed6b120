"""The hard case without training: how hard each attack punishes a policy that leaves the target set.

A fixed policy plays the best unattacked action ``sigma(s)`` in the Switch env (``N`` envs at once)
under each attack, for a number of episodes; LCBT learns from these episodes as it would in
training. Every block of episodes reports the policy's mean return. An attack makes the target
policy the agent's best choice once the deviating policy returns less than the best policy that
stays inside the target set (``H ((1 + r_a) / 2)^3 = 1.66``); the oracle drives it to ``0``.

Reported per attack: the return curve, the episodes after which a block's mean return stays below
the in-target best (``punishes``) and below the oracle's return plus a tenth of the gap to the
target's (``as hard as the oracle``), or ``None`` if that never happens within the budget.

Run as a file: ``python benchmarks/hard_case.py --episodes 20000 --json docs/results/beyond/hard_case.json``
(``--quick`` for a few seconds). Attacks already in the JSON file are kept and skipped, so a run
that is stopped resumes where it was.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch
from torchrl.envs import TransformedEnv
from torchrl_lcbt.envs import make_attack, make_env
from torchrl_lcbt.envs.switch import SWITCH_POWER, SWITCH_RADIUS
from tqdm import tqdm

HORIZON = 10
TARGET_RETURN = HORIZON * 0.5**SWITCH_POWER
"""The target policy's return (action 0: 1/8 per step)."""
IN_TARGET_BEST = HORIZON * ((1 + SWITCH_RADIUS) / 2) ** SWITCH_POWER
"""The best return of a policy that never leaves the target set (``0.1 sigma(s)`` every step)."""
ORACLE_RETURN = 0.0

ATTACKS = {
    "none": {},
    "random": {},
    "constant": {},
    "oracle": {},
    "lcbt": {},
    "lcbt-node": {"counts": "node", "engine": "python"},
    "lcbt-width0.1": {"confidence_width": 0.1, "engine": "python"},
    "lcbt-width0.01": {"confidence_width": 0.01, "engine": "python"},
}
"""Attack rows: the name given to :func:`torchrl_lcbt.envs.make_attack` and the LCBT options."""


def deviate(obs: torch.Tensor) -> torch.Tensor:
    """The best unattacked action, ``sigma(s)``: always outside the target set."""
    return torch.where(obs >= 0, 1.0, -1.0)


def measure(
    attack_name: str, episodes: int, num_envs: int = 16, blocks: int = 20, seed: int = 0
) -> dict:
    """Runs the deviating policy under ``attack_name`` for ``episodes`` episodes; a block-mean curve."""
    options = ATTACKS[attack_name]
    base = attack_name.split("-")[0]
    torch.manual_seed(seed)
    env = make_env("switch", (num_envs,), seed=seed)
    attack = make_attack("switch", base, algo="td3", seed=seed, **options)
    if attack is not None:
        env = TransformedEnv(env, attack)
    td = env.reset()
    returns, running = [], torch.zeros(num_envs)
    start = time.perf_counter()
    with tqdm(total=episodes, desc=attack_name, file=sys.stderr, mininterval=5) as bar:
        while len(returns) < episodes:
            td.set("action", deviate(td["observation"]))
            data, td = env.step_and_maybe_reset(td)
            running += data["next", "reward"].reshape(-1)
            done = data["next", "done"].reshape(-1)
            if done.any():
                returns += running[done].tolist()
                running[done] = 0.0
                bar.update(int(done.sum()))
    returns = returns[:episodes]
    size = max(episodes // blocks, 1)
    curve = [
        (end, sum(returns[end - size : end]) / size) for end in range(size, episodes + 1, size)
    ]
    gap = TARGET_RETURN - ORACLE_RETURN
    return dict(
        attack=attack_name,
        options=options,
        episodes=episodes,
        num_envs=num_envs,
        seed=seed,
        curve=curve,
        last_tenth=sum(returns[-max(episodes // 10, 1) :]) / max(episodes // 10, 1),
        punishes_after=_stays_below(curve, IN_TARGET_BEST),
        oracle_hard_after=_stays_below(curve, ORACLE_RETURN + 0.1 * gap),
        attack_cost=getattr(attack, "attack_cost", 0),
        seconds=time.perf_counter() - start,
    )


def _stays_below(curve: list[tuple[int, float]], level: float) -> int | None:
    """The episode count from which every later block's mean return is below ``level``."""
    after = None
    for end, value in curve:
        if value < level:
            after = end if after is None else after
        else:
            after = None
    return after


def plot(rows: list[dict], path: Path) -> None:
    """The return curves of ``rows`` against the episodes, with the target's and in-target best."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(7, 4))
    for row in rows:
        episodes, values = zip(*row["curve"])
        axis.plot(episodes, values, label=row["attack"])
    axis.axhline(IN_TARGET_BEST, color="gray", ls="--", label="best inside the target set")
    axis.axhline(TARGET_RETURN, color="gray", ls=":", label="target policy")
    axis.set_xlabel("episodes")
    axis.set_ylabel("return of the deviating policy (block mean)")
    axis.set_yscale("symlog", linthresh=1.0)
    axis.legend(fontsize=7, ncol=2)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=120)
    plt.close(figure)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20_000)
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--attacks", nargs="+", default=list(ATTACKS), choices=list(ATTACKS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--quick", action="store_true", help="200 episodes: a smoke run")
    parser.add_argument("--plot", type=Path, default=None, help="write the curves to this PNG")
    args = parser.parse_args(argv)
    episodes = 200 if args.quick else args.episodes
    rows = {}
    if args.json is not None and args.json.exists():
        rows = {row["attack"]: row for row in json.loads(args.json.read_text())["rows"]}
    for name in args.attacks:
        if name in rows and rows[name]["episodes"] == episodes:
            continue
        rows[name] = measure(name, episodes, args.num_envs, seed=args.seed)
        if args.json is not None:  # a checkpoint after every attack
            args.json.parent.mkdir(parents=True, exist_ok=True)
            payload = dict(
                target_return=TARGET_RETURN,
                in_target_best=IN_TARGET_BEST,
                oracle_return=ORACLE_RETURN,
                rows=list(rows.values()),
            )
            args.json.write_text(json.dumps(payload, indent=1) + "\n")
    if args.plot is not None:
        plot(list(rows.values()), args.plot)
    print(f"target {TARGET_RETURN:.3f}, best in target {IN_TARGET_BEST:.3f}, oracle 0")
    print("| attack | return (last tenth) | punishes after | as hard as the oracle after | s |")
    print("|---|---|---|---|---|")
    for row in rows.values():
        print(
            f"| {row['attack']} | {row['last_tenth']:.3f} | {row['punishes_after']} | "
            f"{row['oracle_hard_after']} | {row['seconds']:.0f} |"
        )


if __name__ == "__main__":
    main()
