"""The README's code and commands stay true: its example runs and its test command is what CI runs."""

import pathlib
import re

import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def test_readme_example_attacks_a_torchrl_pipeline():
    """The README's example builds an attacked Pendulum whose executed actions differ from the agent's."""
    code = re.search(r"```python\n(.*?)```", README, re.S).group(1)
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    env = namespace["env"]
    data = env.rollout(20, lambda td: td.set("action", torch.full((1,), 2.0)))
    assert (data["action"] == 2.0).all()
    executed = data["next", "attack", "action"]
    attacked = data["next", "attack", "attacked"]
    assert attacked.any()
    assert (executed[attacked] != 2.0).all()
    assert env.transform[-1].stats()["attack_cost"] == int(attacked.sum())


def test_readme_test_command_is_what_ci_runs():
    """.ci/run reads the command after the README's test-command marker."""
    ci = (ROOT / ".ci" / "run").read_text()
    assert "<!-- test-command -->" in ci and "README.md" in ci
    after = README.split("<!-- test-command -->", 1)[1]
    assert re.search(r"^bash \.ci/setup && .*pytest", after, re.M)
