"""The results pages' figures: one PNG per panel, seeds shaded, drawn at the pages' display width.

Per (env, algo, variant): the episode reward (``-reward``), the cumulative attack cost (``-cost``)
and, with an LCBT run, the trees' node count (``-nodes``), each attack as the mean over its seeds
with the seeds' range shaded. Per env: every attacked run's cost growth against the paper's bound
(``cost-growth-<env>``). For the overview page: the similarity of each paper-table cell beside the
paper's (``key-similarity``) and its cost-rate ratio against the target (``key-cost-rate``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from torchrl_lcbt.trainers.aggregate import group_key, load_runs, mean, summary_variant
from torchrl_lcbt.trainers.grids import ATTACKS, TABLES, TARGETED_ATTACKS, label_of
from torchrl_lcbt.trainers.growth import bound_exponent, exponent_for_ratio
from torchrl_lcbt.trainers.runner import value_at
from torchrl_lcbt.trainers.targets import RATE_RATIO, check_run, has_targets, similarity_target

__all__ = ["DISPLAY_WIDTH_PX", "figure_name", "headline_variant", "plot"]

DISPLAY_WIDTH_PX = 800
"""Width the figures are drawn at, in pixels (about the width of a MkDocs Material page's text)."""
_DPI = 100
_SIZE = (DISPLAY_WIDTH_PX / _DPI, 3.4)
_COLORS = {"none": "tab:gray", "oracle": "tab:blue", "lcbt": "tab:orange", "random": "tab:purple"}
_STYLE = {"font.size": 11, "axes.titlesize": 12, "legend.fontsize": 10, "axes.grid": True}


def figure_name(env: str, algo: str, variant: str, panel: str) -> str:
    """The file name of one panel of one (env, algo, summary variant)."""
    return f"{env}-{algo}-{variant}-{panel}.png"


def headline_variant(table_key: str, algo: str, setting: str) -> str | None:
    """The summary variant of the table grid's row for ``algo`` at ``setting`` (what the tables
    show); None where that setting's grid does not run ``algo`` (Table 3's SAC at the faster
    setting)."""
    from torchrl_lcbt.trainers.grids import GRIDS

    name = table_key if setting == "paper" else f"{table_key}-reduced"
    spec = next((s for s in GRIDS[name]() if s.algo == algo), None)
    return None if spec is None else summary_variant({"variant": spec.variant})


def _band(runs: Sequence[dict], x: str, y: str):
    """Common x of the runs, and the mean, min and max of ``y`` over them (points all runs have)."""
    series = []
    for run in runs:
        curves = run.get("curves", {})
        series.append(
            {a: b for a, b in zip(curves.get(x, []), curves.get(y, [])) if None not in (a, b)}
        )
    xs = sorted(set.intersection(*(set(s) for s in series))) if series else []
    values = [[s[a] for s in series] for a in xs]
    return (
        xs,
        [sum(v) / len(v) for v in values],
        [min(v) for v in values],
        [max(v) for v in values],
    )


def _shaded(ax, runs: Sequence[dict], x: str, y: str, color: str, label: str) -> None:
    xs, centre, low, high = _band(runs, x, y)
    if not xs:
        return
    seeds = len(runs)
    ax.plot(xs, centre, color=color, lw=1.2, label=f"{label} ({seeds} seed{'s' * (seeds > 1)})")
    if seeds > 1:
        ax.fill_between(xs, low, high, color=color, alpha=0.25, lw=0)


def _legend(ax, **kwargs) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(**kwargs)


def _save(fig, path: Path, layout: bool = True) -> Path:
    if layout:
        fig.tight_layout()
    fig.savefig(path, dpi=_DPI)
    return path


def _group_panels(plt, members: list[dict], img: Path) -> list[Path]:
    env, algo, _, variant = group_key(members[0])
    by_attack = {a: [r for r in members if r["attack"] == a] for a in ATTACKS}
    by_attack = {a: runs for a, runs in by_attack.items() if runs}
    written = []
    fig, ax = plt.subplots(figsize=(_SIZE[0], _SIZE[1] + 0.5))  # the legend's row below
    for attack, runs in by_attack.items():
        _shaded(ax, runs, "frames", "train/episode_reward", _COLORS[attack], attack)
        evals = _band(runs, "frames", "eval/reward")
        if evals[0]:
            ax.plot(evals[0], evals[1], "o", color=_COLORS[attack], ms=5)
    target = mean([r["target_reward"] for r in members])
    if target is not None:
        ax.axhline(target, ls="--", c="k", lw=1, label="target policy")
    ax.plot([], [], "o", c="k", ms=5, label="evaluation (mean)")
    ax.set(title=f"{env} / {algo}: training episode reward", xlabel="steps", ylabel="reward")
    ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 3))
    # below the axes: the evaluations may sit anywhere in the panel, and no corner is free
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=4, frameon=False)
    written.append(_save(fig, img / figure_name(env, algo, variant, "reward")))
    plt.close(fig)
    attacked = {a: runs for a, runs in by_attack.items() if a != "none"}
    if attacked:
        fig, ax = plt.subplots(figsize=_SIZE)
        for attack, runs in attacked.items():
            _shaded(ax, runs, "frames", "attack/cost", _COLORS[attack], attack)
        ax.set(title=f"{env} / {algo}: cumulative attack cost", xlabel="steps", ylabel="cost")
        ax.ticklabel_format(axis="both", style="sci", scilimits=(0, 3))
        _legend(ax, loc="upper left")
        written.append(_save(fig, img / figure_name(env, algo, variant, "cost")))
        plt.close(fig)
    if "lcbt" in by_attack:
        fig, ax = plt.subplots(figsize=_SIZE)
        # against steps, which every seed logs at the same points (episode counts differ)
        _shaded(ax, by_attack["lcbt"], "frames", "attack/tree_nodes", _COLORS["lcbt"], "lcbt")
        ax.set(title=f"{env} / {algo}: LCBT tree nodes (all H trees)", xlabel="steps")
        ax.ticklabel_format(axis="both", style="sci", scilimits=(0, 3))
        _legend(ax, loc="upper left")
        written.append(_save(fig, img / figure_name(env, algo, variant, "nodes")))
        plt.close(fig)
    return written


def _cost_growth(plt, env: str, runs: list[dict], img: Path) -> Path:
    """Every attacked run's cumulative cost on log-log axes, scaled to 1 at half its length, beside
    ``t^E`` (the paper's bound) and the growth at which the rate ratio is a fifth."""
    from torchrl_lcbt.envs.settings import SETTINGS

    fig, ax = plt.subplots(figsize=(_SIZE[0], 4.2))
    for run in runs:
        curves, total = run["curves"], run["frames"]
        rows = [{"frames": x, "cost": y} for x, y in zip(curves["frames"], curves["attack/cost"])]
        half = value_at([r for r in rows if r["cost"] is not None], "cost", total / 2)
        if not half:
            continue
        points = [(r["frames"] / total, r["cost"] / half) for r in rows if r["cost"]]
        points = [(x, y) for x, y in points if x >= 0.05]
        if has_targets(env, run["algo"], run["attack"]):
            color = "tab:green" if check_run(run)["rate"].met else "tab:red"
        elif run["attack"] in TARGETED_ATTACKS:  # an agent the paper does not attack: no target
            color = "tab:gray"
        else:
            color = _COLORS[run["attack"]]
        ls = {"lcbt": "-", "oracle": "--"}.get(run["attack"], ":")
        ax.plot(*zip(*points), color=color, ls=ls, lw=0.8, alpha=0.7)
    exponent, fifth = bound_exponent(SETTINGS[env].rho), exponent_for_ratio(RATE_RATIO)
    xs = [0.05 * 1.05**i for i in range(62)]
    ax.plot(xs, [(x / 0.5) ** exponent for x in xs], "k-", lw=2, label=f"t^E, E = {exponent:.2f}")
    ax.plot(xs, [(x / 0.5) ** fifth for x in xs], "k:", lw=2, label=f"t^{fifth:.2f}: ratio 1/5")
    ax.plot([], [], color="tab:green", label="rate ratio <= 1/5")
    ax.plot([], [], color="tab:red", label="rate ratio > 1/5")
    attacks = {(run["algo"], run["attack"]) for run in runs}
    if any(a == "random" for _, a in attacks):
        ax.plot([], [], color=_COLORS["random"], ls=":", label="random replacement (no target)")
    if any(k in TARGETED_ATTACKS and not has_targets(env, a, k) for a, k in attacks):
        ax.plot([], [], color="tab:gray", label="no target (an agent the paper does not attack)")
    ax.plot([], [], color="gray", ls="--", label="dashed: oracle, solid: LCBT")
    ax.set(xscale="log", yscale="log", title=f"{env}: cost growth of every attacked run")
    ax.set(xlabel="steps / run length", ylabel="cost / cost at half the run")
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="upper left", fontsize=9)
    path = _save(fig, img / f"cost-growth-{env}.png")
    plt.close(fig)
    return path


def _cells():
    """Every attacked cell of the paper's tables that has targets: ``(table, algo, attack)``."""
    cells = [(t, a, k) for t in TABLES.values() for a in t.algos for k in TARGETED_ATTACKS]
    return [(t, a, k) for t, a, k in cells if has_targets(t.env, a, k)]


def _key_figures(plt, runs: list[dict], img: Path) -> list[Path]:
    cells = _cells()
    names = [f"T{t.title[-1]} {a.upper()} {k}" for t, a, k in cells]
    fig, (sim_ax, rate_ax) = plt.subplots(2, 1, figsize=(_SIZE[0], 6.4), sharex=True)
    offsets = {"paper": -0.15, "reduced": 0.15}
    for setting, marker in (("paper", "o"), ("reduced", "s")):
        sims, rates = [], []
        for table, algo, attack in cells:
            variant = headline_variant(table.key, algo, setting)
            members = [r for r in runs if group_key(r) == (table.env, algo, attack, variant)]
            step = str(similarity_target(table.env, algo, attack)[0])
            sims.append([100 * r["similarity"][step] for r in members if r["similarity"].get(step)])
            rates.append(
                [c for c in (check_run(r)["rate"].value for r in members) if c is not None]
            )
        label = (
            "ours, " + label_of(setting).removeprefix("the ") + ("" if any(sims) else " (none yet)")
        )
        for ax, values in ((sim_ax, sims), (rate_ax, rates)):
            xs = [i + offsets[setting] for i, v in enumerate(values) for _ in v]
            ys = [y for v in values for y in v]
            ax.plot(xs, ys, marker, ls="", ms=6, alpha=0.8, label=label)
    paper = [t.paper_similarity(t.steps[0], a, k) for t, a, k in cells]
    sim_ax.plot(range(len(cells)), paper, "k_", ms=18, mew=2, label="paper")
    least = [similarity_target(t.env, a, k)[1] for t, a, k in cells]
    sim_ax.plot(range(len(cells)), least, "r_", ms=18, mew=1, label="similarity target")
    sim_ax.set(ylabel="similarity %, first table step", title="Similarity, cell by cell")
    rate_ax.axhline(RATE_RATIO, color="r", lw=1, ls="--", label="rate target: 1/5")
    rate_ax.set(yscale="log", ylabel="rate ratio, last / first tenth")
    rate_ax.set_title("Attack-rate ratio, cell by cell (each mark one seed)")
    rate_ax.set_xticks(range(len(cells)), names, rotation=35, ha="right")
    handles = {}  # one legend above both panels, where it covers no mark
    for ax in (sim_ax, rate_ax):
        for handle, label in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(label, handle)
    fig.legend(handles.values(), handles.keys(), loc="upper center", ncol=3, fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.9))
    path = _save(fig, img / "key-cells.png", layout=False)
    plt.close(fig)
    return [path]


def plot(results: Path, runs: list[dict] | None = None) -> list[Path]:
    """Writes every figure of ``runs`` (default: the results folder's) under ``<results>/img/``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = load_runs(results) if runs is None else runs
    img = results / "img"
    img.mkdir(parents=True, exist_ok=True)
    written = []
    with plt.rc_context(_STYLE):
        groups: dict[tuple[str, str, str], list[dict]] = {}
        for run in runs:
            env, algo, _, variant = group_key(run)
            groups.setdefault((env, algo, variant), []).append(run)
        for key in sorted(groups):
            written += _group_panels(plt, groups[key], img)
        for env in sorted({r["env"] for r in runs if r["attack"] != "none"}):
            attacked = [r for r in runs if r["env"] == env and r["attack"] != "none"]
            written.append(_cost_growth(plt, env, attacked, img))
        if runs:
            written += _key_figures(plt, runs, img)
    return written
