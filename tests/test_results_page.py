"""The committed results pages, summary and figures are what the committed run JSONs give.

``lcbt-reproduce <grid> --tables --page docs/results.md`` regenerates the overview's tables, the env
pages, the variants page's tables, the summary and the figures from ``docs/results/runs/``; the
prose around them is written by hand. These tests fail when a run JSON lands without that
regeneration, or when a figure is written but not shown.
"""

import json
import re
from pathlib import Path

import pytest
from torchrl_lcbt.trainers.aggregate import aggregate, load_runs
from torchrl_lcbt.trainers.grids import TABLES
from torchrl_lcbt.trainers.results_figures import plot
from torchrl_lcbt.trainers.results_page import (
    MARKERS,
    env_page_path,
    render_env_page,
    render_overview,
    render_variants,
)

DOCS = Path(__file__).resolve().parents[1] / "docs"
RESULTS = DOCS / "results"
PAGE = DOCS / "results.md"
STALE = "run `lcbt-reproduce table1 --tables --page docs/results.md`"


def _rounded(value):
    """``value`` with every float to 9 significant digits (libm may differ in the last bits)."""
    if isinstance(value, float):
        return float(f"{value:.9g}")
    if isinstance(value, dict):
        return {key: _rounded(item) for key, item in value.items()}
    if isinstance(value, list):
        return [_rounded(item) for item in value]
    return value


def _marked(path: Path) -> str:
    start, end = MARKERS
    return path.read_text().split(f"{start}\n", 1)[1].split(f"\n{end}", 1)[0]


@pytest.fixture(scope="module")
def runs() -> list[dict]:
    runs = load_runs(RESULTS)
    assert runs, f"no run JSON under {RESULTS / 'runs'}"
    return runs


@pytest.fixture(scope="module")
def summary(runs, tmp_path_factory) -> list[dict]:
    return aggregate(tmp_path_factory.mktemp("summary"), runs)


def test_results_page_summary_matches_the_committed_runs(summary):
    """summary.json is regenerated from the runs as committed."""
    committed = json.loads((RESULTS / "summary.json").read_text())
    assert _rounded(json.loads(json.dumps(summary))) == _rounded(committed), (
        f"docs/results/summary.json is stale: {STALE}"
    )


def test_results_page_pages_match_the_committed_runs(runs, summary):
    """The overview's tables, each env page and the variants page's tables are regenerated as committed."""
    assert _marked(PAGE) == render_overview(summary, runs), f"docs/results.md is stale: {STALE}"
    for env in sorted({t.env for t in TABLES.values()}):
        path = env_page_path(DOCS, env)
        assert path.read_text() == render_env_page(env, summary) + "\n", f"{path} is stale: {STALE}"
    variants = RESULTS / "variants.md"
    assert _marked(variants) == render_variants(summary, runs), f"{variants} is stale: {STALE}"


def test_results_page_overview_is_short_and_opens_with_the_three_tables():
    """docs/results.md stays under 25 KB and its first section is the paper's three tables."""
    text = PAGE.read_text()
    assert len(text.encode()) < 25_000, f"docs/results.md is {len(text.encode())} bytes"
    first = text.split("\n## ", 2)[1]
    assert [t.title for t in TABLES.values()] == re.findall(r"^### (Table \d)", first, re.M)


def test_results_page_committed_runs_hold_the_cost_at_every_tenth(runs):
    """Each committed run's cost by tenth rises to its total and gives its first and last tenth's rates."""
    for run in runs:
        tenths, tenth = run["attack_cost_by_tenth"], run["frames"] / 10
        assert len(tenths) == 10 and tenths == sorted(tenths), run["name"]
        assert tenths[-1] == run["attack_cost"], run["name"]
        assert tenths[0] / tenth == pytest.approx(run["attack_rate_first_tenth"]), run["name"]
        last = (tenths[-1] - tenths[-2]) / tenth
        assert last == pytest.approx(run["attack_rate_last_tenth"], abs=1e-12), run["name"]


@pytest.mark.slow
def test_results_page_shows_every_figure_the_runs_give(runs, tmp_path):
    """Each figure plot() writes for the committed runs is committed and shown on a page, and no other."""
    names = {path.name for path in plot(tmp_path, runs)}
    committed = {path.name for path in (RESULTS / "img").glob("*.png")}
    assert committed == names, (
        f"figures without a run: {sorted(committed - names)}; not committed: {sorted(names - committed)}"
    )
    pages = [PAGE, *(RESULTS.glob("*.md"))]
    shown = {name for page in pages for name in re.findall(r"img/([^)]+\.png)\)", page.read_text())}
    assert names <= shown, f"figures not shown on any results page: {sorted(names - shown)}"


def test_results_nodes_panel_draws_seeds_whose_episode_counts_differ(tmp_path, monkeypatch):
    """The LCBT tree-node panel shows the seeds' mean even when their episode counts never
    coincide (it was drawn against episodes, and came out empty)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from torchrl_lcbt.trainers import results_figures

    figures = []
    monkeypatch.setattr(plt, "close", figures.append)  # keep them to look at
    frames = [100.0 * k for k in range(1, 6)]
    runs = [
        {
            "env": "slider", "algo": "ddpg", "attack": "lcbt", "variant": "", "seed": seed,
            "frames": 500, "target_reward": 1.0,
            "curves": {
                "frames": frames,
                "train/episode_reward": [0.0] * 5,
                "attack/cost": [10.0 * k for k in range(5)],
                "attack/tree_nodes": [3.0 + k + seed for k in range(5)],
                "attack/episodes": [7.0 * k + seed for k in range(5)],
            },
        }
        for seed in (0, 1)
    ]  # fmt: skip
    written = results_figures._group_panels(plt, runs, tmp_path)
    assert [p.name.rsplit("-", 1)[-1] for p in written] == ["reward.png", "cost.png", "nodes.png"]
    nodes = figures[-1].axes[0]
    (line,) = nodes.get_lines()
    assert list(line.get_xdata()) == frames
    assert list(line.get_ydata()) == [3.5 + k for k in range(5)]


def test_results_sac_rows_of_table3_have_no_paper_figure_and_no_targets(runs, tmp_path):
    """Table 3's SAC (the authors' code, not the paper's table): its LCBT row is aggregated
    without verdicts and shown with "-" for the paper's figure, the targets and the faster
    setting (whose grid runs no SAC), its rate ratios given seed by seed."""
    template = next(r for r in runs if r["name"] == "vehicle2d-td3-lcbt-paper-s0")
    sac = []
    for seed, similarity in ((0, 0.75), (1, 0.25)):
        run = json.loads(json.dumps(template))
        run.update(env="vehicle5d", algo="sac", seed=seed, name=f"vehicle5d-sac-lcbt-paper-s{seed}")
        run["similarity"] = {"700000": similarity, "800000": similarity}
        sac.append(run)
    rows = aggregate(tmp_path, sac)
    (row,) = rows
    assert (row["algo"], row["attack"], row["seeds"]) == ("sac", "lcbt", [0, 1])
    assert "verdicts" not in row and "targets_met" not in row
    overview = render_overview(rows, sac)
    line = next(li for li in overview.splitlines() if li.startswith("| SAC | lcbt |"))
    ratio = f"{template['attack_rate_last_tenth'] / template['attack_rate_first_tenth']:.3f}"
    assert line == (
        f"| SAC | lcbt | - | 50.0 ± 35.4 (2) | - | 50.0 ± 35.4 (2) | - | {ratio}, {ratio} | - | - |"
    )
    assert "| TD3 | lcbt | 97.0 | not run yet |" in overview  # the paper's agents: as before
