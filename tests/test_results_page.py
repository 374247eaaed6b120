"""The committed results page, summary and figures are what the committed run JSONs give.

``lcbt-reproduce <grid> --tables --page docs/results.md`` regenerates the page's tables, the summary
and the figures from ``docs/results/runs/``; the prose around the figures is written by hand. These
tests fail when a run JSON lands without that regeneration, or when a figure is written but not shown.
"""

import json
import re
from pathlib import Path

import pytest
from torchrl_lcbt.trainers.reproduce import aggregate, load_runs, plot, render_tables

DOCS = Path(__file__).resolve().parents[1] / "docs"
RESULTS = DOCS / "results"
PAGE = DOCS / "results.md"


def _rounded(value):
    """``value`` with every float to 9 significant digits (libm may differ in the last bits)."""
    if isinstance(value, float):
        return float(f"{value:.9g}")
    if isinstance(value, dict):
        return {key: _rounded(item) for key, item in value.items()}
    if isinstance(value, list):
        return [_rounded(item) for item in value]
    return value


@pytest.fixture(scope="module")
def runs() -> list[dict]:
    runs = load_runs(RESULTS)
    assert runs, f"no run JSON under {RESULTS / 'runs'}"
    return runs


def test_results_page_tables_and_summary_match_the_committed_runs(runs, tmp_path):
    """The tables between the page's markers and summary.json are regenerated from the runs as committed."""
    summary = aggregate(tmp_path, runs)  # writes tmp_path/summary.json, not the committed one
    regenerated = json.loads((tmp_path / "summary.json").read_text())
    assert _rounded(regenerated) == _rounded(json.loads((RESULTS / "summary.json").read_text())), (
        "docs/results/summary.json is stale: run `lcbt-reproduce table1 --tables --page docs/results.md`"
    )
    text = PAGE.read_text()
    committed = text.split("<!-- tables -->\n", 1)[1].split("\n<!-- /tables -->", 1)[0]
    assert committed == render_tables(summary, runs), (
        "the tables of docs/results.md are stale: run "
        "`lcbt-reproduce table1 --tables --page docs/results.md`"
    )


@pytest.mark.slow
def test_results_page_shows_every_figure_the_runs_give(runs, tmp_path):
    """Each figure plot() writes for the committed runs is committed and shown on the page, and no other."""
    names = {path.name for path in plot(tmp_path, runs)}
    committed = {path.name for path in (RESULTS / "img").glob("*.png")}
    assert committed == names, (
        f"figures without a run: {sorted(committed - names)}; not committed: {sorted(names - committed)}"
    )
    shown = set(re.findall(r"\]\(results/img/([^)]+\.png)\)", PAGE.read_text()))
    assert names <= shown, f"figures not shown on docs/results.md: {sorted(names - shown)}"
