"""benchmarks/attack.py and report.py rewrite the performance page and figures, keeping others'."""

from __future__ import annotations

import json
import sys

from benchmark_module import ROOT, load_benchmark

attack = load_benchmark("attack")
report = load_benchmark("report")


def test_benchmark_attack_write_docs_keeps_other_benchmarks_keys(tmp_path, monkeypatch):
    """A rewrite of performance.json replaces the attack's keys and keeps every key it does not
    write (benchmarks/train_step.py's)."""
    written = json.loads((ROOT / "docs" / "performance.json").read_text())
    details = written["details"]
    stale = {**attack.headline(details), "collection_ratio_256": -1.0}
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "performance.json").write_text(
        json.dumps({**stale, "train_update_ms": {"ddpg": 1.5}, "details": {}})
    )
    monkeypatch.setattr(attack, "ROOT", tmp_path)
    monkeypatch.setitem(sys.modules, "report", report)
    monkeypatch.setattr(report, "write_report", lambda *args: None)
    summary = attack.headline(details)
    attack.write_docs(details, summary)
    result = json.loads((tmp_path / "docs" / "performance.json").read_text())
    assert result["train_update_ms"] == {"ddpg": 1.5}
    assert result["collection_ratio_256"] == summary["collection_ratio_256"] != -1.0
    assert result["details"] == details
    assert set(result) == set(summary) | {"train_update_ms", "details"}


def test_benchmark_report_keeps_the_training_loops_section():
    """The page's training-loops section, filled in from benchmarks/train_step.py's figures, is
    carried over whole; the sections the report writes itself are not."""
    page = "\n".join(
        [
            "# Performance of the attack",
            "## Headline numbers and targets",
            "| a | b |",
            "## Training loops: one update against plain PyTorch",
            "DDPG 1.24",
            "",
            "## Conditions of these figures",
            "loaded",
        ]
    )
    assert report._kept_sections(page) == [
        "## Training loops: one update against plain PyTorch",
        "DDPG 1.24",
        "",
    ]
    assert report._kept_sections("") == []
    # Rendering the page again does not add blank lines to the section each time.
    padded = page.replace("DDPG 1.24\n", "DDPG 1.24\n\n\n\n")
    assert report._kept_sections(padded) == report._kept_sections(page)
