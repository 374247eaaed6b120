"""PNG figures in the style of the paper's Figures 2-4: reward curves and cumulative attack cost."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no display is needed (or available) on a training machine
import matplotlib.pyplot as plt  # noqa: E402
from torchrl_lcbt.trainers.config import Config  # noqa: E402
from torchrl_lcbt.trainers.recording import MetricsTable  # noqa: E402

__all__ = ["make_plots"]


def make_plots(
    table: MetricsTable, run_dir: Path, config: Config, target_reward: float
) -> list[Path]:
    """Writes ``reward.png``, ``attack_cost.png`` and (LCBT) ``tree_nodes.png``; returns the paths.

    The reward figure shows the training episode reward and the deterministic evaluation reward
    against steps, with the target policy's reward as a dashed line (paper, Fig. 2a/b); the cost
    figure shows ``|tau|`` and ``|alpha|`` against steps (Fig. 2c); the node figure the total
    number of cover-tree nodes against episodes (Appendix, "The total number of nodes").
    """
    title = f"{config.algo.upper()} on {config.env}, attack: {config.attack}"
    paths = []

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(*table.column("train/episode_reward"), label="training episodes")
    ax.plot(
        *table.column("eval/reward"), "o-", color="tab:green", label="evaluation (deterministic)"
    )
    if not math.isnan(target_reward):
        ax.axhline(target_reward, linestyle="--", color="tab:orange", label="target policy")
    ax.set(xlabel="steps", ylabel="episode reward", title=title)
    ax.legend()
    paths.append(_save(fig, run_dir / "reward.png"))

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(*table.column("attack/cost"), label=r"attack cost $|\tau|$")
    ax.plot(*table.column("attack/loss"), linestyle=":", label=r"attack loss $|\alpha|$")
    ax.set(xlabel="steps", ylabel="cumulative count", title=title)
    ax.legend()
    paths.append(_save(fig, run_dir / "attack_cost.png"))

    if config.attack == "lcbt":
        episodes = [row["attack/episodes"] for row in table.rows if "attack/episodes" in row]
        nodes = [row["attack/tree_nodes"] for row in table.rows if "attack/tree_nodes" in row]
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.plot(episodes, nodes)
        ax.set(xlabel="episodes", ylabel="tree nodes (all steps)", title=title)
        paths.append(_save(fig, run_dir / "tree_nodes.png"))
    return paths


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
