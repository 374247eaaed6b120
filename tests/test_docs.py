"""Every Python code block of the documentation runs (blocks of a page share one namespace, in order)."""

import os
import pathlib
import re

import pytest

DOCS = pathlib.Path(__file__).resolve().parents[1] / "docs"
PAGES = sorted(p for p in DOCS.rglob("*.md") if re.search(r"```python\n", p.read_text()))


@pytest.mark.slow
@pytest.mark.parametrize("page", PAGES, ids=[str(p.relative_to(DOCS)) for p in PAGES])
def test_docs_code_blocks_run(page, tmp_path, monkeypatch):
    """The page's Python blocks execute without error, from a scratch working directory."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("WANDB_MODE", os.environ.get("WANDB_MODE", "disabled"))
    namespace: dict = {"__name__": "__docs__"}
    for index, code in enumerate(re.findall(r"```python\n(.*?)```", page.read_text(), re.S)):
        exec(compile(code, f"{page.name}[block {index}]", "exec"), namespace)
