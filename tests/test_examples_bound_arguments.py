"""Every public example that builds an ``LCBT`` passes the arguments that change its bound.

An argument whose omission would silently drop a term of the lower confidence bound (today
``cell_diameter``: ``L_s d_s``) must appear in every example a user copies: docstring examples of the
installed namespace, the README's and the documentation pages' Python blocks, and the tutorial's code
(``docs/examples/``).
"""

from __future__ import annotations

import ast
import doctest
import importlib
import inspect
import pathlib
import pkgutil
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
ROOTS = ("torchrl_lcbt", "torchrl_lcbt.envs", "torchrl_lcbt.trainers")
OPTIONAL = ("torchrl_lcbt.trainers.ray_cluster",)
# The bound's terms that a default could drop: L_s d_s needs d_s.
BOUND_ARGUMENTS = ("cell_diameter",)
CONSTRUCTORS = ("LCBT", "CompiledLCBT")


def _docstring_examples() -> dict[str, str]:
    """Docstring example code of every module of the namespace, by ``module:object``."""
    examples = {}
    parser = doctest.DocTestParser()
    finder = doctest.DocTestFinder(exclude_empty=True)
    names = set(ROOTS)
    for root in ROOTS:
        package = importlib.import_module(root)
        names |= {info.name for info in pkgutil.walk_packages(package.__path__, prefix=f"{root}.")}
    for name in sorted(names):
        if name.startswith(OPTIONAL):
            continue
        try:
            module = importlib.import_module(name)
        except ImportError:  # an optional extra (numba): its source is still read below
            continue
        for test in finder.find(module, name):
            code = "\n".join(example.source for example in parser.get_examples(test.docstring))
            examples[test.name] = code
    return examples


def _page_examples() -> dict[str, str]:
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    examples = {}
    for page in pages:
        blocks = re.findall(r"```python\n(.*?)```", page.read_text(), re.S)
        for index, code in enumerate(blocks):
            examples[f"{page.relative_to(ROOT)}[{index}]"] = code
    for script in sorted((ROOT / "docs" / "examples").glob("*.py")):
        examples[str(script.relative_to(ROOT))] = script.read_text()
    return examples


def _missing(code: str) -> list[str]:
    """One line per constructor call in ``code`` that lacks a bound argument."""
    problems = []
    for node in ast.walk(ast.parse(code)):
        if not isinstance(node, ast.Call):
            continue
        func = node.func
        name = func.id if isinstance(func, ast.Name) else getattr(func, "attr", None)
        if name not in CONSTRUCTORS:
            continue
        given = {keyword.arg for keyword in node.keywords}
        if None in given:
            problems.append(f"line {node.lineno}: {name}(**...) hides which arguments are given")
            continue
        for argument in BOUND_ARGUMENTS:
            if argument not in given:
                problems.append(f"line {node.lineno}: {name}(...) without {argument}=")
    return problems


EXAMPLES = {**_docstring_examples(), **_page_examples()}


def test_examples_bound_arguments_are_keyword_only_in_lcbt():
    """The bound arguments are keyword-only parameters of LCBT (so that the scan below sees them)."""
    from torchrl_lcbt import LCBT

    parameters = inspect.signature(LCBT.__init__).parameters
    for argument in BOUND_ARGUMENTS:
        assert parameters[argument].kind is inspect.Parameter.KEYWORD_ONLY


def test_examples_bound_arguments_scan_finds_the_constructors():
    """The scan reads examples that build an LCBT (a scan that finds none could not fail)."""
    assert sum("LCBT(" in code for code in EXAMPLES.values()) >= 5
    assert _missing("LCBT([-1.0], [1.0], 2, 3)") == ["line 1: LCBT(...) without cell_diameter="]
    assert _missing("LCBT([-1.0], [1.0], 2, 3, cell_diameter=0.5)") == []


@pytest.mark.parametrize("where", sorted(k for k, code in EXAMPLES.items() if "LCBT(" in code))
def test_examples_bound_arguments_given(where):
    """The example passes every bound-changing argument to each LCBT it builds."""
    assert _missing(EXAMPLES[where]) == []
