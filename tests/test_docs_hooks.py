"""The documentation's build hooks: Sphinx roles become links and math, MathJax ships with the site."""

from __future__ import annotations

import importlib.util
import os
import pathlib
import re

import pytest
import yaml

griffe = pytest.importorskip("griffe")

ROOT = pathlib.Path(__file__).resolve().parents[1]
HOOKS = ROOT / "docs" / "hooks"


def _hook(name: str):
    spec = importlib.util.spec_from_file_location(f"docs_hook_{name}", HOOKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _load(search_path: pathlib.Path, package: str):
    roles = _hook("sphinx_roles")
    extensions = griffe.load_extensions(roles.SphinxRoles())
    return griffe.load(package, search_paths=[str(search_path)], extensions=extensions)


def _docstrings(obj, seen=None):
    seen = set() if seen is None else seen
    if id(obj) in seen:
        return
    seen.add(id(obj))
    if obj.docstring is not None:
        yield obj.path, obj.docstring.value
    for member in obj.members.values():
        if not member.is_alias:
            yield from _docstrings(member, seen)


def test_docs_hooks_roles_become_links_and_math(tmp_path):
    """Roles resolve to the documented object (absolute, relative, titled); math becomes MathJax."""
    package = tmp_path / "pkg"
    package.mkdir()
    (package / "__init__.py").write_text('"""The package."""\nfrom pkg.core import Tree\n')
    (package / "core.py").write_text(
        '"""Core.\n\nSee :class:`Tree` and :func:`~pkg.core.grow`, :meth:`the walk <Tree.walk>`,\n'
        ":mod:`.core`, :class:`nowhere.Thing`; :math:`\\\\rho^D` and\n\n"
        '.. math::\n\n    L = \\\\hat Q - \\\\beta\n\nafter.\n"""\n\n\n'
        'class Tree:\n    """A tree (:attr:`size`)."""\n\n    size = 1\n\n'
        '    def walk(self):\n        """Walks."""\n\n\ndef grow():\n    """Grows."""\n'
    )
    loaded = _load(tmp_path, "pkg")
    text = loaded["core"].docstring.value
    assert '<autoref identifier="pkg.core.Tree" optional><code>Tree</code></autoref>' in text
    assert '<autoref identifier="pkg.core.grow" optional><code>grow()</code></autoref>' in text
    assert '<autoref identifier="pkg.core.Tree.walk" optional><code>the walk</code>' in text
    assert '<autoref identifier="pkg.core" optional><code>core</code></autoref>' in text
    assert "<code>nowhere.Thing</code>" in text and 'identifier="nowhere' not in text
    assert r"\(\rho^D\)" in text
    assert "$$\nL = \\hat Q - \\beta\n$$" in text and "after." in text
    size = loaded["core"]["Tree"].docstring.value
    assert 'identifier="pkg.core.Tree.size"' in size


def test_docs_hooks_no_sphinx_role_is_left_in_the_api_sources(tmp_path):
    """Once rewritten, no docstring of the installed namespace holds a Sphinx role or math directive."""
    tree = tmp_path / "torchrl_lcbt"
    tree.mkdir()
    for entry in (ROOT / "torchrl_lcbt").iterdir():
        if entry.name != "__pycache__":
            os.symlink(entry, tree / entry.name)
    os.symlink(ROOT / "envs", tree / "envs")
    os.symlink(ROOT / "trainers", tree / "trainers")
    left = [
        path
        for path, text in _docstrings(_load(tmp_path, "torchrl_lcbt"))
        if re.search(r":(class|meth|func|mod|data|attr|exc|obj|math):`|\.\. math::", text)
    ]
    assert left == []


def test_docs_hooks_mathjax_is_served_with_the_site():
    """The pages load MathJax from the site itself, and the hook finds its files installed."""
    config = yaml.safe_load((ROOT / "mkdocs.yml").read_text().replace("!!python", "#"))
    scripts = config["extra_javascript"]
    assert not [script for script in scripts if "://" in script]
    assert "assets/mathjax/tex-mml-chtml.js" in scripts
    root = _hook("mathjax").mathjax_root()
    assert (root / "es5" / "output" / "chtml" / "fonts" / "woff-v2").is_dir()
