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

import pytest  # noqa: E402


@pytest.fixture(autouse=True)
def _subnormals_restored():
    """Each test starts with torch's default (subnormal floats kept): an in-process ``lcbt-train``
    sets ``torch.set_flush_denormal`` process-wide (``--flush-denormal``), and hypothesis refuses
    to draw floats in a worker where an earlier test left it on."""
    yield
    torch.set_flush_denormal(False)
