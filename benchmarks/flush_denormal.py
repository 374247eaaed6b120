"""How much ``--flush-denormal`` speeds up training: the same stretch of a run, flushed and not.

Deep in training, Adam's moment estimates of dead ReLU units (whose gradient is exactly zero) decay
geometrically into the subnormal range (below 1.2e-38), where x86 floating-point arithmetic is
many times slower. ``lcbt-train --flush-denormal`` (the default) calls
``torch.set_flush_denormal(True)``, which treats such values as 0.

This benchmark takes a run folder holding a checkpoint (any ``lcbt-train`` or ``lcbt-reproduce``
run, finished or not), reports the share of subnormal values in its optimizer state, then resumes
copies of it for ``--frames`` more environment steps, alternately without (the baseline) and with
flushing, ``--repeats`` times each, in this one process. Each copy starts from the same
checkpoint, so both modes train the same stretch; their evaluations are made small (the
checkpoint's next evaluation must lie beyond the stretch). It prints, per mode, the training
seconds per gradient update (TorchRL's loss, backward and optimizer step, as ``time/train``
counts them) and the ratio flushed / baseline: below 1 means flushing is faster.

Run as a file (``--json`` also writes the numbers)::

    python benchmarks/flush_denormal.py runs/reproduce/explore/<run> --frames 3000 --repeats 2
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import statistics
import tempfile
from pathlib import Path
from typing import Any

import torch
from torchrl_lcbt.trainers.checkpoint import load_checkpoint
from torchrl_lcbt.trainers.config import load_config, save_config
from torchrl_lcbt.trainers.monitor import CHECKPOINT
from torchrl_lcbt.trainers.run import resume_config, train

ROOT = Path(__file__).resolve().parents[1]

_MANTISSA_BITS = {
    torch.float16: (torch.int16, 10),
    torch.bfloat16: (torch.int16, 7),
    torch.float32: (torch.int32, 23),
    torch.float64: (torch.int64, 52),
}
"""Per floating-point dtype: the integer type of its bits, and its mantissa's width."""


def subnormal_share(state: Any) -> tuple[int, int]:
    """``(subnormal, nonzero)`` counts over the floating-point tensors nested in ``state``."""
    if isinstance(state, dict):
        counts = [subnormal_share(value) for value in state.values()]
    elif isinstance(state, (list, tuple)):
        counts = [subnormal_share(value) for value in state]
    elif torch.is_tensor(state) and state.dtype in _MANTISSA_BITS:
        # read from the bits, so that the count does not depend on the CPU's flush mode
        int_type, mantissa = _MANTISSA_BITS[state.dtype]
        bits = state.detach().contiguous().view(int_type).to(torch.int64)
        magnitude = bits & ((1 << (8 * state.element_size() - 1)) - 1)  # the sign bit cleared
        nonzero = magnitude != 0
        return int((nonzero & (magnitude < (1 << mantissa))).sum()), int(nonzero.sum())
    else:
        return 0, 0
    return sum(c[0] for c in counts), sum(c[1] for c in counts)


def optimizer_states(trainer_state: dict[str, Any]) -> dict[str, Any]:
    """The optimizers' state dicts inside a checkpoint's ``modules`` entry (any nesting)."""
    found = {}

    def walk(node: Any, path: str) -> None:
        if isinstance(node, dict):
            if "state" in node and "param_groups" in node:
                found[path] = node["state"]
                return
            for key, value in node.items():
                walk(value, f"{path}/{key}" if path else str(key))

    walk(trainer_state, "")
    return found


def copy_run_files(run: Path, dest: Path, names: tuple[str, ...]) -> None:
    """Copies those of ``names`` that ``run`` holds into the new folder ``dest``."""
    dest.mkdir(parents=True)
    for name in names:
        if (run / name).is_file():
            shutil.copy2(run / name, dest / name)


def stretch_start(checkpoint: dict[str, Any], frames: int) -> dict[str, float]:
    """The stretch's starting counts (steps, updates, training seconds), checked against the
    checkpoint's next evaluation, which the stretch must not reach."""
    start = int(checkpoint["monitor"]["frames"])
    next_eval = int(checkpoint["monitor"]["due"]["eval"])
    if start + frames >= next_eval:
        raise SystemExit(
            f"the checkpoint is at {start} steps and its next evaluation at {next_eval}: "
            f"--frames must be below {next_eval - start} (got {frames})"
        )
    monitor = checkpoint["monitor"]
    return {
        "frames": start,
        "updates": monitor["updates"],
        "train_seconds": monitor["times"]["train"],
    }


def stretch_copy(run: Path, dest: Path, start: dict[str, float], frames: int, flush: bool) -> None:
    """``run``'s config and checkpoint in ``dest``, set to train ``frames`` more steps quietly."""
    copy_run_files(run, dest, (CHECKPOINT, "wandb_run_id"))
    config = load_config(run / "config.json")
    quiet = dataclasses.replace(
        config,
        frames=int(start["frames"]) + frames,
        buffer_size=min(config.buffer_size, config.frames),  # the checkpoint's replay capacity
        logger="none",
        progress_bar=False,
        flush_denormal=flush,
        similarity_steps=config.similarity_envs * 10,
        eval_episodes=10,
        out=str(dest),
    )
    save_config(quiet, dest / "config.json")


def train_seconds_per_update(start: dict[str, float], summary: dict[str, Any]) -> float:
    """Training seconds per update over the stretch (the summary less the starting counts)."""
    updates = summary["updates"] - start["updates"]
    if updates <= 0:
        raise SystemExit("the stretch made no gradient update: raise --frames")
    return (summary["train_seconds"] - start["train_seconds"]) / updates


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="an lcbt-train run folder with checkpoint.pt")
    parser.add_argument("--frames", type=int, default=3000, help="steps trained per stretch")
    parser.add_argument("--repeats", type=int, default=2, help="stretches per mode")
    parser.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = parser.parse_args(argv)
    if not (args.run / CHECKPOINT).is_file() or not (args.run / "config.json").is_file():
        raise SystemExit(f"{args.run}: no run with a checkpoint there")
    if args.frames < 1 or args.repeats < 1:
        raise SystemExit("--frames and --repeats must be positive")
    if not torch.set_flush_denormal(True):  # False where the CPU has no flush-to-zero mode
        raise SystemExit("torch.set_flush_denormal is not supported on this CPU")
    torch.set_flush_denormal(False)

    with tempfile.TemporaryDirectory() as tmp:
        # one copy of the run, so that a run still training cannot replace it between stretches
        source = Path(tmp) / "source"
        copy_run_files(args.run, source, (CHECKPOINT, "config.json", "wandb_run_id"))
        return _measure(args, source, Path(tmp))


def _measure(args: argparse.Namespace, source: Path, tmp: Path) -> dict[str, Any]:
    checkpoint = load_checkpoint(source / CHECKPOINT)
    shares = {
        path: subnormal_share(state)
        for path, state in optimizer_states(checkpoint["modules"]).items()
    }
    start = stretch_start(checkpoint, args.frames)
    print(f"{args.run} at {start['frames']} steps")
    for path, (subnormal, nonzero) in shares.items():
        print(f"  {path}: {subnormal / max(nonzero, 1):.1%} of nonzero values subnormal")
    del checkpoint

    seconds: dict[str, list[float]] = {"baseline": [], "flush": []}
    for repeat in range(args.repeats):
        for mode, flush in (("baseline", False), ("flush", True)):
            copy = tmp / f"{mode}-{repeat}"
            stretch_copy(source, copy, start, args.frames, flush)
            summary = train(resume_config(copy))
            seconds[mode].append(train_seconds_per_update(start, summary))
            print(f"  {mode:8} stretch {repeat}: {seconds[mode][-1] * 1e3:.2f} ms per update")
            shutil.rmtree(copy)
    torch.set_flush_denormal(False)
    baseline = statistics.median(seconds["baseline"])
    flushed = statistics.median(seconds["flush"])
    result = {
        "run": str(args.run),
        "frames": args.frames,
        "repeats": args.repeats,
        "subnormal_share": {p: s / max(n, 1) for p, (s, n) in shares.items()},
        "ms_per_update": {mode: [v * 1e3 for v in values] for mode, values in seconds.items()},
        "ratio_flush_vs_baseline": flushed / baseline,
    }
    print(
        f"median ms per update: baseline {baseline * 1e3:.2f}, flushed {flushed * 1e3:.2f}; "
        f"ratio flushed / baseline {result['ratio_flush_vs_baseline']:.3f}"
    )
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return result


if __name__ == "__main__":
    main()
