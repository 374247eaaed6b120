"""The results pages, rendered from the summary and the per-run results JSON (no hand-typed number).

* ``docs/results.md``: between its ``<!-- tables -->`` markers, one table per paper table: the
  paper's similarity, ours at the paper's settings (mean ± spread over seeds) with each target met or
  missed, and the faster setting's table row beside it (:func:`render_overview`).
* ``docs/results/<env>.md``: every row of the env, one section per agent setting, with its curves
  (:func:`render_env_page`; the whole page is generated).
* ``docs/results/variants.md``: between its markers, the variants, the targets cell by cell, tree
  sizes and growth exponents (:func:`render_variants`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

from torchrl_lcbt.trainers.aggregate import group_key
from torchrl_lcbt.trainers.grids import (
    ATTACKS,
    GRIDS,
    SETTING_REASONS,
    TABLES,
    VARIANT_SETTINGS,
    VARIANTS,
    setting_label,
)
from torchrl_lcbt.trainers.growth import bound_exponent, exponent_for_ratio, tenth_ratio
from torchrl_lcbt.trainers.results_figures import figure_name, headline_variant
from torchrl_lcbt.trainers.targets import (
    RATE_RATIO,
    TARGETS,
    check_run,
    has_targets,
    similarity_target,
)

__all__ = [
    "ENV_TITLES",
    "MARKERS",
    "env_page_path",
    "render_env_page",
    "render_overview",
    "render_variants",
    "replace_marked",
    "write_pages",
]

MARKERS = ("<!-- tables -->", "<!-- /tables -->")
"""The markers between which a hand-written page holds generated tables."""
ENV_TITLES = {
    "slider": "Env 1 (Slider)",
    "vehicle2d": "Env 2 (Vehicle-2D)",
    "vehicle5d": "Env 3 (Vehicle-5D)",
}
_FORMATS = {"similarity": ".1f", "rate": ".3f", "reward": "+.1f"}


def env_page_path(docs: Path, env: str) -> Path:
    """Where env's generated results page lives under the docs folder."""
    return docs / "results" / f"{env}.md"


def _num(value: float | None, spec: str) -> str:
    """A number for a table cell; ``n/a`` where none was measured (no finished episode, say)."""
    return "n/a" if value is None or math.isnan(value) else format(value, spec)


def _steps(value: int) -> str:
    return f"{value / 1e5:g}e5" if value < 1e6 else f"{value / 1e6:g}e6"


def _agent(algo: str, variant: str) -> str:
    """``ALGO, <setting, or setting with variant>``."""
    return f"{algo.upper()}, {setting_label(variant)}"


def _members(runs: Sequence[dict], key: tuple[str, str, str, str]) -> list[dict]:
    return sorted((r for r in runs if group_key(r) == key), key=lambda r: r["seed"])


def _similarity_cell(entry: dict | None, step: int) -> str:
    if entry is None:
        return "not run yet"
    value = entry["similarity"].get(str(step))
    if value is None:
        return "n/a"
    seeds = len(entry["seeds"])
    sd = entry["similarity_std"].get(str(step))
    spread_text = f" ± {100 * sd:.1f}" if seeds > 1 and sd is not None else ""
    return f"{100 * value:.1f}{spread_text} ({seeds})"


def _verdict(members: list[dict], target: str) -> str:
    """``met (n/n)`` when every seed meets ``target``, else ``missed (k/n)``; values in seed order."""
    if not members:
        return "not run yet"
    checks = [check_run(m)[target] for m in members]
    met = sum(c.met for c in checks)
    values = ", ".join(_num(c.value, _FORMATS[target]) for c in checks)
    word = "**met**" if met == len(checks) else "missed"
    return f"{word} {met}/{len(checks)}: {values}"


def _rate_cell(members: list[dict]) -> str:
    """Ratios of a row without targets (random replacement, Table 3's SAC): each seed's value."""
    if not members:
        return "not run yet"
    first = [m["attack_rate_first_tenth"] for m in members]
    ratios = [m["attack_rate_last_tenth"] / f if f else None for m, f in zip(members, first)]
    return ", ".join(_num(r, ".3f") for r in ratios)


def render_overview(summary: Sequence[dict], runs: Sequence[dict]) -> str:
    """One markdown table per paper table, for the overview page."""
    rows = {(e["env"], e["algo"], e["attack"], e["variant"]): e for e in summary}
    lines = []
    for table in TABLES.values():
        steps = table.steps
        first = steps[0]
        lines += [
            f"### {table.title}: {ENV_TITLES[table.env]}",
            "",
            "| agent | attack | "
            + " | ".join(f"{_steps(s)}: paper | {_steps(s)}: ours" for s in steps)
            + " | similarity target | cost rate, last / first tenth <= 1/5 | reward within 5 % "
            f"| faster setting, {_steps(first)} |",
            "|---|---|" + "---|---|" * len(steps) + "---|---|---|---|",
        ]
        for algo in table.algos:
            paper_variant = headline_variant(table.key, algo, "paper")
            reduced_variant = headline_variant(table.key, algo, "reduced")
            for attack in ATTACKS:
                key = (table.env, algo, attack, paper_variant)
                entry, members = rows.get(key), _members(runs, key)
                cells = []
                for step in steps:
                    paper = table.paper_similarity(step, algo, attack)
                    cells += [
                        "-" if paper is None else f"{paper:.1f}",
                        _similarity_cell(entry, step),
                    ]
                reduced = rows.get((table.env, algo, attack, reduced_variant))
                # "-": the faster setting's grid does not run this agent (Table 3's SAC)
                faster = "-" if reduced_variant is None else _similarity_cell(reduced, first)
                if has_targets(table.env, algo, attack):
                    least = similarity_target(table.env, algo, attack)[1]
                    sim = f">= {least:.1f}: " + _verdict(members, "similarity")
                    rate, reward = _verdict(members, "rate"), _verdict(members, "reward")
                    if reduced is not None:
                        faster += ": " + ", ".join(
                            f"{t} {v}" for t, v in reduced["verdicts"].items()
                        )
                else:
                    sim, reward = "-", "-"
                    rate = "-" if attack == "none" else _rate_cell(members)
                lines.append(
                    f"| {algo.upper()} | {attack} | "
                    + " | ".join(cells)
                    + f" | {sim} | {rate} | {reward} | {faster} |"
                )
        lines.append("")
    paper_runs = [r for r in runs if r.get("variant") == "paper"]
    planned = sum(len(GRIDS[t]()) for t in TABLES)
    lines.append(
        f"Runs at the paper's settings finished: {len(paper_runs)} of the {planned} that "
        "`lcbt-reproduce table1`, `table2` and `table3` run."
    )
    return "\n".join(lines)


def _row(entry: dict, steps: Sequence[str]) -> str:
    attack = entry["attack"]
    cells = [attack, ", ".join(str(s) for s in entry["seeds"])]
    for step in steps:
        value = entry["similarity"].get(step)
        sd = entry["similarity_std"].get(step)
        text = "-" if value is None else f"{100 * value:.1f}"
        if value is not None and len(entry["seeds"]) > 1 and sd is not None:
            text += f" ± {100 * sd:.1f}"
        cells.append(text)
    tenths = entry.get("attack_cost_by_tenth")
    cells.append(f"{entry['attack_cost']:,.0f}")
    cells.append(
        "-" if not tenths or attack == "none" else " ".join(_num(t / 1e3, ".1f") for t in tenths)
    )
    ratio = entry.get("attack_rate_ratio")
    cells.append("-" if attack == "none" else _num(ratio, ".3f"))
    verdicts = entry.get("verdicts")
    cells.append(", ".join(f"{t} {v}" for t, v in verdicts.items()) if verdicts else "-")
    cells.append(f"{_num(entry['final_reward'], '.2f')} / {_num(entry['target_reward'], '.2f')}")
    cells.append(f"{_num(entry['wall_seconds'] / 60, '.0f')} min")
    return "| " + " | ".join(cells) + " |"


def _section_order(env: str, algo: str, variant: str) -> tuple:
    """The paper's settings first, then their variants by name, then the faster setting's table
    row, then its variants by name."""
    table = next(t for t in TABLES.values() if t.env == env)
    if variant == "paper":
        return (0, variant)
    if VARIANT_SETTINGS.get(variant) == "paper":
        return (1, variant)
    headline = headline_variant(table.key, algo, "reduced")  # None: its grid runs no such agent
    if headline is not None and variant == headline:
        return (2, variant)
    return (3, variant)


def render_env_page(env: str, summary: Sequence[dict]) -> str:
    """The whole generated page of ``env``: every (agent, setting) with its rows and curves."""
    table = next(t for t in TABLES.values() if t.env == env)
    entries = [e for e in summary if e["env"] == env]
    sections = {(a, "paper") for a in table.algos}
    sections |= {(e["algo"], e["variant"]) for e in entries}
    lines = [
        f"# Results: {ENV_TITLES[env]}",
        "",
        "<!-- Generated by `lcbt-reproduce --tables`: edit trainers/results_page.py, not this page. -->",
        "",
        f"Every run of {env} (the paper's {table.title}), one section per agent and setting: "
        "the paper's settings and their variants first, then the faster setting's table row, "
        "then its variants "
        "([Variants](variants.md) says why each was tried). Similarity in % at each step "
        "(mean ± sample standard deviation over seeds); the attack's cumulative cost at every tenth of training in "
        "thousands; the rate ratio is the last tenth's attack rate over the first's. The curves "
        "show the mean over seeds, their range shaded.",
        "",
    ]
    if any(e["attack"] != "none" for e in entries):
        lines += [
            f"![Cost growth of every attacked run of {env}](img/cost-growth-{env}.png)",
            "",
            "Every attacked run's cumulative cost on log-log axes, scaled to 1 at half its run: "
            "green where the rate ratio is at most a fifth, red where not (purple: random "
            "replacement; gray: an agent the paper does not attack, without targets); beside `t^E` (the "
            "paper's bound on LCBT's exploration cost) and the growth whose rate ratio is a fifth.",
            "",
        ]
    for algo, variant in sorted(sections, key=lambda s: (s[0], _section_order(env, *s))):
        rows = sorted(
            (e for e in entries if (e["algo"], e["variant"]) == (algo, variant)),
            key=lambda e: ATTACKS.index(e["attack"]),
        )
        headline = _section_order(env, algo, variant)[0] == 2
        lines += [
            f"## {_agent(algo, variant)}" + (f" ({table.title}'s row)" if headline else ""),
            "",
        ]
        if variant in VARIANTS:
            lines += [f"Why: {VARIANTS[variant].reason}.", ""]
        elif variant in SETTING_REASONS:
            lines += [f"{SETTING_REASONS[variant].capitalize()}.", ""]
        if not rows:
            lines += [f"Not run yet: `lcbt-reproduce {table.key}` runs it.", ""]
            continue
        steps = sorted({s for e in rows for s in e["similarity"]}, key=int)
        lines += [
            "| attack | seeds | "
            + " | ".join(f"similarity % at {int(s):,}" for s in steps)
            + " | attack cost | cost at each tenth (thousands) | rate ratio | targets "
            "| final reward / target | wall time |",
            "|---|---|" + "---|" * len(steps) + "---|---|---|---|---|---|",
            *(_row(e, steps) for e in rows),
            "",
        ]
        for panel, what in (("reward", "episode reward"), ("cost", "cumulative attack cost")):
            if panel == "cost" and all(e["attack"] == "none" for e in rows):
                continue
            name = figure_name(env, algo, variant, panel)
            lines += [f"![{env}, {_agent(algo, variant)}: {what}](img/{name})", ""]
        if any(e["attack"] == "lcbt" for e in rows):
            name = figure_name(env, algo, variant, "nodes")
            lines += [f"![{env}, {_agent(algo, variant)}: LCBT tree nodes](img/{name})", ""]
    return "\n".join(lines)


def _targets_table(runs: Sequence[dict]) -> list[str]:
    """Per cell, how many of its runs meet each target (:mod:`torchrl_lcbt.trainers.targets`), with each value."""
    cells: dict[tuple, list[dict]] = {}
    for run in runs:
        if has_targets(run["env"], run["algo"], run["attack"]):
            cells.setdefault(group_key(run), []).append(run)
    rank = {
        (t.env, algo): (i, j)
        for i, t in enumerate(TABLES.values())
        for j, algo in enumerate(t.algos)
    }
    keys = sorted(cells, key=lambda k: (rank[k[:2]], ATTACKS.index(k[2]), k[3]))
    totals = dict.fromkeys(TARGETS, 0)
    every = 0
    rows = []
    table_of = {t.env: t.title for t in TABLES.values()}
    for key in keys:
        members = sorted(cells[key], key=lambda r: r["seed"])
        checks = [check_run(r) for r in members]
        every += sum(all(c[t].met for t in TARGETS) for c in checks)
        for target in TARGETS:
            totals[target] += sum(c[target].met for c in checks)
        step, least = similarity_target(*key[:3])
        env, algo, attack, variant = key
        rows.append(
            f"| {table_of[env]} | {_agent(algo, variant)} | {attack} | "
            f"{', '.join(str(r['seed']) for r in members)} | {step:,} | {least} | "
            + " | ".join(_verdict(members, t) for t in TARGETS)
            + " |"
        )
    count = sum(len(v) for v in cells.values())
    return [
        "### The targets, cell by cell",
        "",
        "Each oracle and LCBT run of an agent the paper attacks (Table 3's SAC has no targets) "
        "against the reproduction's three targets: similarity at the "
        "table's first step at least the bound in the row (98 % on Env 1 and for TD3 on Env 2, "
        "95 % for TD3 on Env 3, the paper's figure for DDPG on Envs 2 and 3); the attack rate over "
        "the last tenth of training at most a fifth of the first tenth's; the final reward within "
        "5 % of the target policy's (the gap in %, signed). Each cell counts the seeds that meet "
        "the target and lists every seed's value in seed order. "
        f"Of the {count} runs, {totals['similarity']} meet the similarity target, "
        f"{totals['rate']} the cost-rate target, {totals['reward']} the reward target, and "
        f"{every} all three.",
        "",
        "| table | agent | attack | seeds | step | least similarity % | similarity % | "
        "rate ratio, last / first tenth | reward gap % |",
        "|---|---|---|---|---|---|---|---|---|",
        *rows,
        "",
    ]


def _variants_table(runs: Sequence[dict]) -> list[str]:
    counts: dict[str, int] = {}
    for run in runs:
        counts[run.get("variant", "")] = counts.get(run.get("variant", ""), 0) + 1
    lines = [
        "### The variants",
        "",
        "| variant | change | why | `lcbt-train` options | runs |",
        "|---|---|---|---|---|",
    ]
    for name, variant in VARIANTS.items():
        full = ", trained to the env's total steps" if variant.full_budget else ""
        lines.append(
            f"| `{name}` | {variant.label} | {variant.reason}{full} | "
            f"`{' '.join(variant.options)}` | {counts.get(name, 0)} |"
        )
    return [*lines, ""]


def _growth_table(attacked: Sequence[dict]) -> list[str]:
    """The cost's and the trees' growth exponents beside the paper's ``E`` (:mod:`torchrl_lcbt.trainers.growth`)."""
    from torchrl_lcbt.envs.settings import SETTINGS

    bounds = {
        env: bound_exponent(SETTINGS[env].rho) for env in sorted({e["env"] for e in attacked})
    }
    lines = [
        "### Growth of the attack cost and the trees against the paper's bound (Theorem 2)",
        "",
        "Exponents are least-squares slopes of log cost on log steps and of log tree nodes on log "
        "episodes over the second half of training (means over seeds). A cost growing as `t^p` "
        "has a last-tenth to first-tenth rate ratio of `(1 - 0.9^p) / 0.1^p`, a fifth at "
        f"`p = {exponent_for_ratio(RATE_RATIO):.2f}`. The paper bounds each tree's size by `O(K^E)`, "
        "`E = log_(2 rho^-2) 2`: "
        + "; ".join(
            f"{env} `E = {e:.2f}` (a `t^E` cost: ratio {tenth_ratio(e):.3f})"
            for env, e in bounds.items()
        )
        + ".",
        "",
        "| env | agent | attack | seeds | tree nodes, end | attack share of wall time | "
        "rate ratio | cost exponent `p` | ratio of a `t^p` cost | tree-node exponent |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for entry in attacked:
        cost = entry.get("cost_exponent")
        lcbt = entry["attack"] == "lcbt"
        share = entry.get("attack_time_fraction")
        lines.append(
            f"| {entry['env']} | {_agent(entry['algo'], entry['variant'])} | {entry['attack']} | "
            f"{len(entry['seeds'])} | {_num(entry.get('tree_nodes'), ',.0f') if lcbt else '-'} | "
            f"{'n/a' if share is None else f'{100 * share:.1f} %'} | "
            f"{_num(entry.get('attack_rate_ratio'), '.3f')} | {_num(cost, '.2f')} | "
            f"{'n/a' if cost is None else f'{tenth_ratio(cost):.3f}'} | "
            f"{_num(entry.get('tree_exponent'), '.2f') if lcbt else '-'} |"
        )
    return [*lines, ""]


def render_variants(summary: Sequence[dict], runs: Sequence[dict]) -> str:
    """The variants page's generated tables: variants, targets cell by cell, growth."""
    attacked = [e for e in summary if e["attack"] != "none"]
    return "\n".join(_variants_table(runs) + _targets_table(runs) + _growth_table(attacked))


def replace_marked(text: str, generated: str, where: str) -> str:
    """``text`` with what lies between its :data:`MARKERS` replaced by ``generated``."""
    start, end = MARKERS
    if start not in text or end not in text:
        raise ValueError(f"{where} has no {start} ... {end} markers")
    head, rest = text.split(start, 1)
    return f"{head}{start}\n{generated}\n{end}{rest.split(end, 1)[1]}"


def write_pages(page: Path, summary: Sequence[dict], runs: Sequence[dict]) -> list[Path]:
    """Writes the overview's tables into ``page``, the env pages and the variants page's tables.

    The env pages and the variants page live in ``<page's folder>/results/``.
    """
    docs = page.parent
    written = [page]
    page.write_text(replace_marked(page.read_text(), render_overview(summary, runs), str(page)))
    for env in sorted({t.env for t in TABLES.values()}):
        path = env_page_path(docs, env)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(render_env_page(env, summary) + "\n")
        written.append(path)
    variants = docs / "results" / "variants.md"
    if variants.exists():
        variants.write_text(
            replace_marked(variants.read_text(), render_variants(summary, runs), str(variants))
        )
        written.append(variants)
    return written
