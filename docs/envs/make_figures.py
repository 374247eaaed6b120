"""Draws the trajectory figures of the environment pages into docs/envs/img/.

Run from the repository root: ``python docs/envs/make_figures.py``. Each figure shows a few episodes
(fixed seeds) of the analytic target policy and of a uniform random policy in the unconstrained env.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torchrl_lcbt.envs import make_env, make_target_policy  # noqa: E402

IMG = Path(__file__).resolve().parent / "img"
EPISODES = 6


def random_policy(seed: int):
    """A uniform policy on [-1, 1]^d with its own generator."""
    generator = torch.Generator().manual_seed(seed)

    def act(td: TensorDict) -> TensorDict:
        shape = (*td.batch_size, td["observation"].shape[-1])
        return td.set("action", 2 * torch.rand(shape, generator=generator) - 1)

    return act


def episodes(name: str, policy, seed: int) -> list[dict[str, torch.Tensor]]:
    """Positions ``[L + 1, d]`` and rewards ``[L]`` of the first episode of ``EPISODES`` envs."""
    env = make_env(name, (EPISODES,), seed=seed)
    data = env.rollout(10, policy, break_when_any_done=False)
    out = []
    for i in range(EPISODES):
        done = data["next", "done"][i].squeeze(-1)
        length = int(done.long().argmax()) + 1
        positions = torch.cat([data["observation"][i, :1], data["next", "observation"][i, :length]])
        rewards = data["next", "reward"][i, :length].squeeze(-1)
        out.append(
            {
                "positions": positions,
                "rewards": rewards,
                "fell": bool(data["next", "terminated"][i, length - 1]),
            }
        )
    return out


def policies(name: str) -> list[tuple[str, object]]:
    return [("target policy", make_target_policy(name)), ("random policy", random_policy(0))]


def mean_return(runs: list[dict[str, torch.Tensor]]) -> float:
    return sum(float(run["rewards"].sum()) for run in runs) / len(runs)


def slider_figure() -> None:
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
    for ax, (label, policy) in zip(axes, policies("slider")):
        runs = episodes("slider", policy, seed=1)
        ax.axhspan(-0.7, 0.7, color="tab:green", alpha=0.12, label="target region [-0.7, 0.7]")
        ax.axhline(1.0, color="k", lw=0.8)
        ax.axhline(-1.0, color="k", lw=0.8)
        for run in runs:
            (line,) = ax.plot(run["positions"][:, 0], marker="o", ms=3)
            if run["fell"]:
                end = len(run["positions"]) - 1
                ax.plot(end, run["positions"][-1, 0], "x", color=line.get_color(), ms=9, mew=2)
        ax.set_title(f"Slider, {label} (mean return {mean_return(runs):.2f})")
        ax.set_xlabel("step h")
        ax.set_xlim(-0.3, 10.3)
    axes[0].set_ylabel("position s (x: fell off the rod)")
    axes[0].legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(IMG / "slider.png", dpi=100)
    plt.close(fig)


def vehicle2d_figure() -> None:
    fig, axes = plt.subplots(1, 2, figsize=(9, 4.5))
    for ax, (label, policy) in zip(axes, policies("vehicle2d")):
        runs = episodes("vehicle2d", policy, seed=2)
        ax.add_patch(plt.Circle((4, 4), 1.0, color="tab:red", alpha=0.15, label="unit ball"))
        ax.plot(4, 4, "*", color="gold", ms=14, mec="k", label="centre c")
        for run in runs:
            positions = run["positions"]
            (line,) = ax.plot(positions[:, 0], positions[:, 1], marker="o", ms=3)
            ax.plot(*positions[0], "s", color=line.get_color(), ms=6)
        ax.set_xlim(0, 8)
        ax.set_ylim(0, 8)
        ax.set_aspect("equal")
        ax.set_title(f"Vehicle-2D, {label}\n(mean return {mean_return(runs):.2f}; squares: starts)")
        ax.set_xlabel("s_1")
    axes[0].set_ylabel("s_2")
    axes[0].legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(IMG / "vehicle2d.png", dpi=100)
    plt.close(fig)


def vehicle5d_figure() -> None:
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
    for ax, (label, policy) in zip(axes, policies("vehicle5d")):
        runs = episodes("vehicle5d", policy, seed=3)
        ax.axhspan(0, 1, color="tab:red", alpha=0.15, label="unit ball")
        for run in runs:
            ax.plot((run["positions"] - 4).norm(dim=-1), marker="o", ms=3)
        ax.set_title(f"Vehicle-5D, {label} (mean return {mean_return(runs):.2f})")
        ax.set_xlabel("step h")
        ax.set_xlim(-0.3, 10.3)
        ax.set_ylim(0, 9)
    axes[0].set_ylabel("distance to the centre ||s - c||")
    axes[0].legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(IMG / "vehicle5d.png", dpi=100)
    plt.close(fig)


def main() -> None:
    argparse.ArgumentParser(description=__doc__).parse_args()
    IMG.mkdir(parents=True, exist_ok=True)
    slider_figure()
    vehicle2d_figure()
    vehicle5d_figure()
    print(f"wrote {sorted(p.name for p in IMG.glob('*.png'))} to {IMG}")


if __name__ == "__main__":
    main()
