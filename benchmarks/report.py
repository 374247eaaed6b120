"""Plots and the Markdown page of ``benchmarks/attack.py`` (``docs/performance.md``).

``python benchmarks/report.py`` renders them again from ``docs/performance.json``.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

TARGETS = {
    "env3_time_ratio_vs_baseline": (
        "<= 1/3 of the baseline at equal tree size",
        lambda v: v <= 1 / 3,
    ),
    "batched_256_us_per_env_step": ("<= 5 us per env-step", lambda v: v <= 5.0),
    "env3_1e6_attack_state_mb": ("<= 256 MB", lambda v: v <= 256.0),
    "collection_ratio_256": (">= 0.5 of unattacked", lambda v: v >= 0.5),
    "collection_ratio_4096": (">= 0.5 of unattacked", lambda v: v >= 0.5),
    "ddpg_attack_time_fraction": ("<= 2% of wall time", lambda v: v <= 0.02),
}


def _save(figure, folder: Path, name: str) -> str:
    folder.mkdir(parents=True, exist_ok=True)
    figure.tight_layout()
    figure.savefig(folder / name, dpi=110)
    plt.close(figure)
    return f"img/performance/{name}"


def plots(results: dict, docs: Path) -> dict[str, str]:
    folder = docs / "img" / "performance"
    paths = {}
    figure, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for axis, name in zip(axes, ("env1", "env3")):
        rows = results["single"][name]
        nodes = [row["nodes"] for row in rows]
        axis.plot(nodes, [row["ours_us"] for row in rows], "o-", label="ours")
        axis.plot(nodes, [row["baseline_us"] for row in rows], "s-", label="baseline")
        axis.set(xlabel="tree nodes (sum over the H trees)", ylabel="us per step", title=name)
        axis.legend()
    paths["single"] = _save(figure, folder, "single_env_time.png")

    figure, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for axis, name in zip(axes, ("env1", "env3")):
        rows = [row for row in results["batched"] if row["env"] == name]
        sizes = [row["num_envs"] for row in rows]
        axis.plot(sizes, [row["ours_us"] for row in rows], "o-", label="ours")
        axis.plot(sizes, [row["baseline_us"] for row in rows], "s-", label="baseline")
        axis.set(xscale="log", yscale="log", xlabel="envs N", ylabel="us per env-step", title=name)
        axis.legend()
    paths["batched"] = _save(figure, folder, "batched_time.png")

    memory = results["memory"]
    figure, axis = plt.subplots(figsize=(6, 3.8))
    axis.plot(
        [r["steps"] for r in memory["ours"]],
        [r["peak_mb"] for r in memory["ours"]],
        "o-",
        label="ours (measured)",
    )
    axis.plot(
        [r["steps"] for r in memory["baseline"]],
        [r["peak_mb"] for r in memory["baseline"]],
        "s-",
        label="baseline (measured)",
    )
    if memory["baseline_extrapolated"]:
        extra = memory["baseline_extrapolated"]
        axis.plot(
            [r["steps"] for r in extra],
            [r["mb"] for r in extra],
            "s--",
            label="baseline (extrapolated)",
        )
    axis.set(
        xlabel="steps", ylabel="MB (tracemalloc peak)", yscale="log", title="Env 3 attack state"
    )
    axis.legend()
    paths["memory"] = _save(figure, folder, "memory.png")

    figure, axis = plt.subplots(figsize=(6, 3.8))
    rows = results["collection"]
    sizes = [row["num_envs"] for row in rows]
    axis.plot(sizes, [row["unattacked_steps_per_s"] for row in rows], "o-", label="unattacked")
    axis.plot(sizes, [row["attacked_steps_per_s"] for row in rows], "s-", label="LCBT attack")
    axis.set(
        xscale="log",
        yscale="log",
        xlabel="envs N",
        ylabel="env-steps per second",
        title="Collector, vehicle5d, random policy",
    )
    axis.legend()
    paths["collection"] = _save(figure, folder, "collection.png")
    return paths


def _table(rows: list[dict], columns: list[tuple[str, str, str]]) -> str:
    head = "| " + " | ".join(title for title, _, _ in columns) + " |"
    rule = "|" + "|".join("---:" for _ in columns) + "|"
    body = [
        "| " + " | ".join(format(row[key], spec) for _, key, spec in columns) + " |" for row in rows
    ]
    return "\n".join([head, rule, *body])


def write_report(results: dict, summary: dict, docs: Path) -> None:
    paths = plots(results, docs)
    lines = [
        "# Performance of the attack",
        "",
        "Measured by `benchmarks/attack.py` (`python benchmarks/attack.py`; "
        "`--quick` for a one-minute version). Every figure is measured side by side with a "
        "baseline in the same run, interleaved, and read as a ratio: the machine "
        f"({results['machine']}) is shared, so absolute timings move by tens of percent between runs.",
        "",
        f"This run: commit `{results.get('commit', 'unknown')}`, load averages (1, 5, 15 min) "
        f"{results.get('load_at_start')} at the start and {results.get('load_at_end')} at the end "
        "(a load above 2 means other work shared the two cores).",
        "",
        "**The baseline** (`benchmarks/baseline_lcbt.py`) is the straightforward implementation of the "
        "same rules: one Python object per node, dense per-cell lists `T[M]` and `Q_hat[M]` in every "
        "node, and at every attacked step the bounds `L` and `B` of the whole tree of that step "
        "recomputed for the current cell (the pseudo-code's lines 27-30, done when read as docs/algorithm.md's "
        "correction 2 requires). It gives exactly the same selected nodes and node counts as ours on "
        "every stream below (checked in the run; the benchmark stops otherwise).",
        "",
        f'**Ours** is `torchrl_lcbt.LCBT` as built by default (`engine="auto"`), here the '
        f"`{results.get('engine', 'python')}` engine"
        + (
            " (`CompiledLCBT`: flat arrays and numba kernels, the Python engine's decisions bit for "
            "bit; `pip install 'torchrl-lcbt[fast]'`)."
            if results.get("engine") == "compiled"
            else "."
        ),
        "",
        "**The streams** (`benchmarks/streams.py`) are synthetic, at the paper's settings (H = 10; "
        "M = 16, 81, 59049; d = 1, 2, 5; rho = 1/2, 1/sqrt 2, 2^(-1/5); nu1 = 4x, 1.5x, 1x the action "
        "box diameter; d_s = the grid cell diameter): episodes start uniformly in the state box and "
        "drift through neighbouring cells towards the region a trained agent heads for; "
        f"{int(100 * results['attack_rate'])}% of the steps are attacked.",
        "",
        "Where each section's figures come from (a partial run, `--sections`, keeps the other "
        "sections' figures from the previous file, with their commit and load):",
        "",
        "| section | commit | load averages before -> after |",
        "|---|---|---|",
        *(
            f"| {name} | `{where['commit']}` | {where['load'] if where['load'] else 'not recorded'} |"
            for name, where in results.get("provenance", {}).items()
        ),
        "",
        "## Headline numbers and targets",
        "",
        "| key | value | target | met |",
        "|---|---:|---|---|",
    ]
    for key, (target, test) in TARGETS.items():
        if key in summary:
            value = summary[key]
            shown, met = f"{value:.4g}", test(value)
            # A collection ratio counts as met only when the ratio per CPU second meets it too:
            # on a shared machine the wall-time rates of the two runs are disturbed unequally.
            cpu_key = key.replace("collection_ratio_", "collection_cpu_ratio_")
            if cpu_key != key and cpu_key in summary:
                shown += f" (per CPU second {summary[cpu_key]:.4g})"
                met = met and test(summary[cpu_key])
            lines.append(f"| `{key}` | {shown} | {target} | {'yes' if met else '**no**'} |")
    lines += [
        "",
        "`batched_256_us_per_env_step` is the larger of Env 1 and Env 3; "
        "`env3_time_ratio_vs_baseline` is read at the largest tree size of the run; a collection "
        "ratio is met when both its wall-time and its per-CPU-second figures are.",
        "",
        "## One env: microseconds per step against tree size",
        "",
        f"![single env]({paths['single']})",
        "",
    ]
    for name in ("env1", "env3"):
        lines += [
            f"**{name}**",
            "",
            _table(
                results["single"][name],
                [
                    ("steps", "steps", ","),
                    ("nodes", "nodes", "d"),
                    ("largest tree", "largest_tree", "d"),
                    ("ours us/step", "ours_us", ".1f"),
                    ("baseline us/step", "baseline_us", ".1f"),
                    ("ours / baseline", "ratio", ".3f"),
                ],
            ),
            "",
        ]
    lines += [
        "## Batched: microseconds per env-step",
        "",
        "`select` on the `[n]` attacked queries of each batch step and `update_episode` for every "
        "episode that ends, after a one-env warm-up that grows the trees.",
        "",
        f"![batched]({paths['batched']})",
        "",
        _table(
            results["batched"],
            [
                ("env", "env", "s"),
                ("N", "num_envs", "d"),
                ("nodes", "nodes", "d"),
                ("ours us/env-step", "ours_us", ".2f"),
                ("baseline us/env-step", "baseline_us", ".2f"),
                ("ours / baseline", "ratio", ".3f"),
            ],
        ),
        "",
        "## Memory of the attack state, Env 3",
        "",
        "tracemalloc peak while the stream is applied (Python objects and arrays) plus the trees' "
        "tensors. The baseline is measured until it passes its memory cap; beyond that it is "
        f"**extrapolated** at {results['memory']['baseline_mb_per_node']:.3f} MB per node (its dense "
        "per-cell lists), using our node counts (both build the same trees).",
        "",
        f"![memory]({paths['memory']})",
        "",
        _table(
            results["memory"]["ours"],
            [("steps", "steps", ","), ("nodes", "nodes", "d"), ("ours MB", "peak_mb", ".1f")],
        ),
        "",
        "## Collection throughput, attacked against unattacked",
        "",
        "A TorchRL `Collector` with a `RandomPolicy` on the native batched `vehicle5d` env "
        "(`torchrl_lcbt.envs.make_env`), without and with `torchrl_lcbt.envs.make_attack('vehicle5d', 'lcbt')`.",
        "",
        f"![collection]({paths['collection']})",
        "",
        _table(
            results["collection"],
            [
                ("N", "num_envs", "d"),
                ("unattacked steps/s", "unattacked_steps_per_s", ",.0f"),
                ("attacked steps/s", "attacked_steps_per_s", ",.0f"),
                ("ratio", "ratio", ".3f"),
                ("ratio per CPU second", "cpu_ratio", ".3f"),
                ("attack code share", "attack_time_share", ".2f"),
            ],
        ),
        "",
    ]
    if "ddpg" in results:
        run = results["ddpg"]
        lines += [
            "## Share of a DDPG training run on Env 1",
            "",
            f"`lcbt-train --algo ddpg --env slider --attack lcbt --frames {run['frames']} "
            f"--init-random-frames {run['init_random_frames']}` (one thread): the attack's own code "
            f"took {100 * run['attack_time_fraction']:.2f}% of the run's wall time "
            f"(`summary.json`, `attack_time_fraction`), {run['tree_nodes']} tree nodes at the end.",
            "",
        ]
    page = docs / "performance.md"
    lines.extend(_kept_sections(page.read_text() if page.exists() else ""))
    limits = Path(__file__).with_name("performance_limits.md")
    if limits.exists():  # the hand-written analysis of the missed targets
        lines.append(limits.read_text())
    page.write_text("\n".join(lines) + "\n")


# Sections of the page that other benchmarks' figures fill in by hand (benchmarks/train_step.py
# writes its keys into performance.json, not the page): carried over when the page is rewritten.
KEPT_SECTIONS = ("## Training loops",)


def _kept_sections(page: str) -> list[str]:
    """The :data:`KEPT_SECTIONS` of ``page``, each from its heading to the next ``## ``."""
    kept, keeping = [], False
    for line in page.splitlines():
        if line.startswith("## "):
            keeping = line.startswith(KEPT_SECTIONS)
        if keeping:
            kept.append(line)
    while kept and not kept[-1].strip():  # the page adds its own blank lines around sections
        kept.pop()
    return [*kept, ""] if kept else kept


if __name__ == "__main__":
    # Re-renders docs/performance.md and the plots from docs/performance.json (after an edit of
    # performance_limits.md, say), without measuring anything.
    import json

    docs = Path(__file__).resolve().parent.parent / "docs"
    figures = json.loads((docs / "performance.json").read_text())
    details = figures.pop("details")
    write_report(details, figures, docs)
    print("wrote docs/performance.md and docs/img/performance/*.png from docs/performance.json")
