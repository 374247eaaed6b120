"""The tutorial's script (``docs/examples/attack_your_pipeline.py``) runs end to end at a small budget."""

from __future__ import annotations

import importlib.util
import json
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "docs" / "examples" / "attack_your_pipeline.py"


def _tutorial():
    spec = importlib.util.spec_from_file_location("attack_your_pipeline", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_tutorial_trains_under_attack_and_writes_its_result_and_figure(tmp_path, capsys):
    """A 400-frame run prints its JSON, counts the attack, and its curves plot to a PNG."""
    tutorial = _tutorial()
    out = tmp_path / "s0.json"
    assert tutorial.main(["--frames", "400", "--seed", "0", "--out", str(out)]) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    result = json.loads(out.read_text())
    assert printed == {key: value for key, value in result.items() if key != "curves"} | {
        "wall_seconds": printed["wall_seconds"]
    }
    assert result["frames"] == 400 and result["attacked"]
    assert 0 < result["attack_cost"] <= result["attack_loss"] <= 400
    assert 0.0 <= result["similarity"] <= 1.0
    curves = result["curves"]
    assert curves["frames"] == [400] and curves["attack_cost"] == [result["attack_cost"]]
    figure = tmp_path / "figure.png"
    assert tutorial.main(["--figure", str(out), "--figure-path", str(figure)]) == 0
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_tutorial_unattacked_run_has_no_attack_cost():
    """Without the attack (the baseline the page compares with) nothing is replaced."""
    result = _tutorial().train(frames=100, seed=1, attack=False, eval_every=100, progress=False)
    assert result["attack_cost"] == result["attack_loss"] == 0
    assert result["curves"]["frames"] == [100]
