"""A training-run config of a few seconds, shared by the tests that train."""

from __future__ import annotations

from torchrl_lcbt.trainers.config import Config
from torchrl_lcbt.trainers.monitor import RunMonitor


def tiny(tmp_path, name: str = "run", **overrides) -> Config:
    """A run of a few seconds: small networks, 200 steps, small evaluations."""
    settings = dict(
        frames=200,
        init_random_frames=100,
        frames_per_batch=50,
        hidden=(16, 16),
        batch_size=16,
        log_interval=50,
        eval_interval=100,
        eval_episodes=5,
        similarity_steps=200,
        interval_similarity_steps=100,
        similarity_envs=10,
        checkpoint_interval=100,
        ppo_epochs=2,
        ppo_minibatch=25,
        logger="csv",
        progress_bar=False,
        num_threads=1,
        out=str(tmp_path / name),
    )
    settings.update(overrides)
    return Config(**settings)


TINY_FLAGS = [
    "--frames", "40", "--init-random-frames", "20", "--frames-per-batch", "20",
    "--hidden", "8", "--batch-size", "8", "--log-interval", "20", "--eval-interval", "40",
    "--eval-episodes", "1", "--similarity-steps", "20", "--interval-similarity-steps", "20",
    "--similarity-envs", "1", "--checkpoint-interval", "40", "--logger", "none",
    "--no-progress-bar",
]  # fmt: skip
"""``lcbt-train`` flags of a 40-step run with one checkpoint at its end (the benchmark envs' tests)."""


def interrupt_after_saves(monkeypatch, count: int) -> None:
    """Make a run die (like a kill) right after its ``count``-th checkpoint."""
    original = RunMonitor.save
    saves = []

    def save(self):
        original(self)
        saves.append(self.frames)
        if len(saves) == count:
            raise KeyboardInterrupt(f"killed after the checkpoint at {saves[-1]} steps")

    monkeypatch.setattr(RunMonitor, "save", save)
