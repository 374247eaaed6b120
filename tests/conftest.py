"""Test-wide settings: no network for wandb, a headless matplotlib, one torch thread per worker."""

import os

os.environ.setdefault("WANDB_MODE", "disabled")
os.environ.setdefault("MPLBACKEND", "Agg")

import torch  # noqa: E402

torch.set_num_threads(1)
