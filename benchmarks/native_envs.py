"""Env-steps per second of the native batched envs against Gymnasium's SyncVectorEnv (baseline).

For each paper env and batch size ``B`` in 1, 64, 1024, 4096 this times, in the same process:

- native: ``env.step_and_maybe_reset`` of the TorchRL env with ``batch_size=(B,)`` (what a TorchRL
  ``Collector`` calls each step; finished envs are reset in the same call);
- baseline: ``gymnasium.vector.SyncVectorEnv`` of ``B`` Gymnasium envs of :mod:`torchrl_lcbt.envs.gym_envs`, with
  ``autoreset_mode=SAME_STEP`` (same semantics: every call is one real step of every env).

Actions are drawn beforehand (uniform in the box, outside the timed loop). Each measurement repeats
whole calls until ``--seconds`` have passed, after a short warm-up, and reports env-steps/s
(``B * calls / seconds``) and the ratio native / baseline. Nothing is asserted.

Run as a file:
``python benchmarks/native_envs.py [--quick] [--threads 1] [--device cpu] [--output docs/envs/performance.md]``.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import gymnasium
import numpy as np
import torch
import torchrl

from torchrl_lcbt import envs

ROOT = Path(__file__).resolve().parents[1]
BATCH_SIZES = (1, 64, 1024, 4096)
GYM_MAKERS: dict[str, Callable[[], gymnasium.Env]] = {
    "slider": lambda: envs.SliderGymEnv(),
    "vehicle2d": lambda: envs.VehicleGymEnv(2),
    "vehicle5d": lambda: envs.VehicleGymEnv(5),
}


@dataclass(frozen=True)
class Row:
    """One measurement: env-steps per second of both implementations at one batch size."""

    env: str
    batch: int
    native: float
    baseline: float

    @property
    def ratio(self) -> float:
        return self.native / self.baseline


def timed(call: Callable[[int], None], seconds: float, warmup: int = 3) -> float:
    """Calls ``call(i)`` for ``i = 0, 1, ...`` until ``seconds`` pass; returns calls per second."""
    for i in range(warmup):
        call(i)
    calls, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds or calls < 3:
        call(warmup + calls)
        calls += 1
    return calls / elapsed


def native_rate(name: str, batch: int, seconds: float, device: str) -> float:
    env = envs.make_env(name, (batch,), device=device, seed=0)
    generator = torch.Generator().manual_seed(0)
    actions = (2 * torch.rand(64, batch, env.action_dim, generator=generator) - 1).to(device)
    state = {"td": env.reset()}

    def call(i: int) -> None:
        _, state["td"] = env.step_and_maybe_reset(state["td"].set("action", actions[i % 64]))

    with torch.no_grad():
        rate = timed(call, seconds)
    if device != "cpu":
        torch.cuda.synchronize()
    return batch * rate


def baseline_rate(name: str, batch: int, seconds: float) -> float:
    vector = gymnasium.vector.SyncVectorEnv(
        [GYM_MAKERS[name]] * batch, autoreset_mode=gymnasium.vector.AutoresetMode.SAME_STEP
    )
    vector.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(64, *vector.action_space.shape)).astype(np.float32)

    def call(i: int) -> None:
        vector.step(actions[i % 64])

    rate = timed(call, seconds)
    vector.close()
    return batch * rate


def machine() -> str:
    return (
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPU cores visible, "
        f"torch {torch.__version__} ({torch.get_num_threads()} thread(s)), "
        f"torchrl {torchrl.__version__}, gymnasium {gymnasium.__version__}, "
        f"numpy {np.__version__}, Python {platform.python_version()}"
    )


def table(rows: list[Row]) -> str:
    lines = [
        "| env | batch | native steps/s | SyncVectorEnv steps/s | native / SyncVectorEnv |",
        "|---|---:|---:|---:|---:|",
    ]
    lines += [
        f"| {r.env} | {r.batch} | {r.native:,.0f} | {r.baseline:,.0f} | {r.ratio:.2f}x |"
        for r in rows
    ]
    return "\n".join(lines)


def write_page(path: Path, rows: list[Row], args: argparse.Namespace) -> None:
    command = "python benchmarks/native_envs.py" + (" --quick" if args.quick else "")
    if args.threads:
        command += f" --threads {args.threads}"
    page = f"""# Performance of the environments

Env-steps per second of the native batched TorchRL envs (`env.step_and_maybe_reset`, what a
`Collector` calls) against Gymnasium's `SyncVectorEnv` of the same number of Gymnasium envs
(`autoreset_mode=SAME_STEP`, the baseline), measured in the same process by
`benchmarks/native_envs.py`. Actions are drawn before timing.

Command: `{command}` (device `{args.device}`, {args.seconds:g} s per measurement).
Machine: {machine()}.

{table(rows)}

Reading the table: a native step costs a roughly constant TorchRL overhead (tensordict
bookkeeping, `step_mdp`, the partial-reset merge) plus vectorised torch arithmetic, so it loses at
batch 1, where `SyncVectorEnv` only pays one small numpy step, and wins by a growing factor as the
batch grows, where `SyncVectorEnv` loops over its envs in Python. Under random actions a slider
falls off the rod after about two steps, so the Slider rows include a (partial) reset, with its
start-state draw, every other step; the Vehicle never terminates early and resets every tenth step.
Both implementations draw start states with the same torch sampler (so that they agree for a seed),
which costs the Gymnasium envs a few microseconds per reset over a pure numpy draw. On a machine
shared with other jobs the numbers moved by up to 40 % between runs, ratios included: read them as
orders of magnitude.
"""
    path.write_text(page)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="0.3 s per measurement instead of 2 s")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (0: torch default)")
    parser.add_argument("--device", default="cpu", help="device of the native envs")
    parser.add_argument("--envs", nargs="+", default=list(envs.ENV_NAMES), choices=envs.ENV_NAMES)
    parser.add_argument(
        "--output",
        type=Path,
        default=ROOT / "docs" / "envs" / "performance.md",
        help="page to write the figures to ('-' to skip writing)",
    )
    args = parser.parse_args()
    args.seconds = 0.3 if args.quick else 2.0
    if args.threads:
        torch.set_num_threads(args.threads)
    print(machine())
    rows = []
    for name in args.envs:
        for batch in BATCH_SIZES:
            row = Row(
                name,
                batch,
                native_rate(name, batch, args.seconds, args.device),
                baseline_rate(name, batch, args.seconds),
            )
            rows.append(row)
            print(
                f"{name:10s} B={batch:5d}  native {row.native:12,.0f}/s  "
                f"SyncVectorEnv {row.baseline:12,.0f}/s  ratio {row.ratio:7.2f}x",
                flush=True,
            )
    print(table(rows))
    if str(args.output) != "-":
        write_page(args.output, rows, args)
        print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
