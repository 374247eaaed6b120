"""``lcbt-reproduce``: run a named grid of the paper's experiments and aggregate its results.

The grids are data (``trainers/grids.toml``, read by :mod:`torchrl_lcbt.trainers.grids`):
``table1``, ``table2`` and ``table3`` run the paper's tables at the paper's settings (3 seeds of
each attacked run, random replacement beside the oracle and LCBT, 1 seed of each unattacked run);
``table1-reduced``... the same tables at the faster setting (without Table 3's SAC); ``explore`` one change per run on the
faster setting's failed cells; ``quick`` a few minutes' check. A run whose results file already
exists is skipped; a run folder holding a checkpoint is resumed (:mod:`torchrl_lcbt.trainers.runner`).
After every run the summary is rebuilt (:mod:`torchrl_lcbt.trainers.aggregate`), so an interrupted
reproduction loses at most the runs in flight (and those resume). ``--tables --page docs/results.md``
rewrites the results pages and figures (:mod:`torchrl_lcbt.trainers.results_page`,
:mod:`torchrl_lcbt.trainers.results_figures`).

Examples:
    >>> main(["table1", "--dry-run", "--only", "slider-ppo-lcbt-paper-s0", "--results", "/nonexistent"])
    lcbt-reproduce table1 (the paper's settings): 1 runs, 0 already done
      slider-ppo-lcbt-paper-s0 --algo ppo --env slider --attack lcbt --seed 0 --frames 400000 ... --preset paper ...
    0
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

from torchrl_lcbt.trainers.aggregate import aggregate, load_runs
from torchrl_lcbt.trainers.grids import GRID_REASONS, GRID_SETTINGS, GRIDS, SETTING_LABELS, RunSpec
from torchrl_lcbt.trainers.results_figures import plot
from torchrl_lcbt.trainers.results_page import write_pages
from torchrl_lcbt.trainers.runner import command, progress, run_one
from tqdm import tqdm

__all__ = ["GRIDS", "RunSpec", "main"]


def _parser() -> argparse.ArgumentParser:
    grids = "\n".join(f"  {name}: {reason}" for name, reason in GRID_REASONS.items())
    parser = argparse.ArgumentParser(
        prog="lcbt-reproduce",
        description=__doc__.split("\n\n")[0],
        epilog=f"grids:\n{grids}",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("grid", choices=list(GRIDS), help="which experiment grid to run")
    parser.add_argument("--out", default="runs/reproduce", help="folder of the run folders")
    parser.add_argument("--results", default="docs/results", help="folder of the results JSON")
    parser.add_argument("--jobs", type=int, default=2, help="runs side by side (default: 2)")
    parser.add_argument(
        "--frames",
        type=int,
        default=None,
        help="shorten every run to this many steps (smoke tests only)",
    )
    parser.add_argument("--only", default=None, help="run only the runs whose name contains this")
    parser.add_argument(
        "--seeds",
        type=int,
        default=None,
        help="seeds 0..N-1 of every attacked run of a grid (default: the grid's, from grids.toml)",
    )
    parser.add_argument("--dry-run", action="store_true", help="print the runs and exit")
    parser.add_argument(
        "--tables",
        action="store_true",
        help="print the overview tables of the results folder and exit",
    )
    parser.add_argument(
        "--page",
        default=None,
        help="with --tables: write the overview's tables into this page (between its markers), "
        "the env pages and the variants page beside it, and the figures",
    )
    return parser


def _tables(parser: argparse.ArgumentParser, results: Path, page: str | None) -> int:
    from torchrl_lcbt.trainers.results_page import render_overview

    runs = load_runs(results)
    summary = aggregate(results, runs)
    if page is None:
        print(render_overview(summary, runs))
        return 0
    try:
        write_pages(Path(page), summary, runs)
    except ValueError as err:
        parser.error(f"--page: {err}")
    plot(results, runs)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.jobs < 1:
        parser.error(f"--jobs must be >= 1, got {args.jobs}")
    results = Path(args.results)
    if args.tables:
        return _tables(parser, results, args.page)
    try:
        grid = GRIDS[args.grid](seeds=args.seeds)
    except ValueError as err:
        parser.error(f"--seeds {args.seeds}: {err}")
    specs = [s for s in grid if args.only is None or args.only in s.name]
    out = Path(args.out) / args.grid
    todo = [s for s in specs if not (results / "runs" / f"{s.name}.json").exists()]
    setting = SETTING_LABELS[GRID_SETTINGS[args.grid]]
    print(
        f"lcbt-reproduce {args.grid} ({setting}): {len(specs)} runs, "
        f"{len(specs) - len(todo)} already done"
    )
    if args.dry_run:
        for spec in todo:
            print(" ", spec.name, " ".join(command(spec, out / spec.name, args.frames)[3:]))
            state = progress(out / spec.name)
            if state is not None:  # a run in flight, or stopped: its folder says how far it got
                print(f"    ({state})")
        return 0
    failures = []
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        futures = {pool.submit(run_one, s, out, results, args.frames): s for s in todo}
        for future in tqdm(as_completed(futures), total=len(futures), desc=args.grid, unit="run"):
            try:
                future.result()
            except RuntimeError as err:
                failures.append(str(err))
                print(f"lcbt-reproduce: {err}", file=sys.stderr)
            aggregate(results)
    if (results / "runs").exists():
        plot(results)
    for failure in failures:
        print(f"lcbt-reproduce: FAILED {failure}", file=sys.stderr)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
