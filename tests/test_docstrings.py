"""Every docstring example of the torchrl_lcbt namespace runs, imported under its installed name."""

from __future__ import annotations

import doctest
import importlib
import pkgutil

import pytest

# The installed packages whose modules hold examples; envs/ and trainers/ live outside torchrl_lcbt/
# in the repository, so each is walked from its own __path__.
ROOTS = ("torchrl_lcbt", "torchrl_lcbt.envs", "torchrl_lcbt.trainers")
# Modules that need an optional extra, skipped when it is missing.
OPTIONAL = {"torchrl_lcbt.algorithm.compiled": "numba", "torchrl_lcbt.trainers.ray_cluster": "ray"}


def _module_names() -> list[str]:
    names = set(ROOTS)
    for root in ROOTS:
        package = importlib.import_module(root)
        for info in pkgutil.walk_packages(package.__path__, prefix=f"{root}."):
            names.add(info.name)
    return sorted(names)


@pytest.mark.parametrize("name", _module_names())
def test_docstrings_examples_run(name):
    """The module's docstring examples give the outputs they show."""
    for prefix, extra in OPTIONAL.items():
        if name.startswith(prefix):
            pytest.importorskip(extra)
    module = importlib.import_module(name)
    finder = doctest.DocTestFinder(exclude_empty=True)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    for test in finder.find(module, name):
        runner.run(test)
    failed, attempted = runner.summarize(verbose=False)
    assert failed == 0, f"{failed} of {attempted} examples of {name} failed (output above)"
