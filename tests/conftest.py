"""Test-wide settings: no network for wandb, a headless matplotlib, one torch thread per worker.

wandb waits 30 s for its service process to start and 90 s for a run to initialise; on a loaded
machine (other processes keeping the cores busy) either may take longer. The limits are raised to
guards against a hang; child processes (the command-line tests) inherit them.
"""

import os

os.environ.setdefault("WANDB_MODE", "disabled")
os.environ.setdefault("WANDB__SERVICE_WAIT", "600")
os.environ.setdefault("WANDB_INIT_TIMEOUT", "600")
os.environ.setdefault("MPLBACKEND", "Agg")

import torch  # noqa: E402

torch.set_num_threads(1)
