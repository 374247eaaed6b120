"""Every Python code block of the documentation runs (blocks of a page share one namespace, in order)."""

import os
import pathlib
import re

import pytest

DOCS = pathlib.Path(__file__).resolve().parents[1] / "docs"
PAGES = sorted(p for p in DOCS.rglob("*.md") if re.search(r"```python\n", p.read_text()))
# pymdownx.snippets lines ('--8<-- "file.py:section"'), resolved against docs/examples/ as in mkdocs.yml.
SNIPPET = re.compile(r'^--8<-- "(?P<file>[^":]+)(?::(?P<section>[\w-]+))?"$', re.M)


def included(code: str) -> str:
    """``code`` with each snippet line replaced by the file (section) it includes on the site."""

    def expand(match: re.Match) -> str:
        text = (DOCS / "examples" / match["file"]).read_text()
        section = match["section"]
        if section is None:
            return text
        start, end = f"# --8<-- [start:{section}]\n", f"# --8<-- [end:{section}]"
        assert start in text and end in text, f"{match['file']} has no section {section!r}"
        return text.split(start, 1)[1].split(end, 1)[0]

    return SNIPPET.sub(expand, code)


@pytest.mark.slow
@pytest.mark.parametrize("page", PAGES, ids=[str(p.relative_to(DOCS)) for p in PAGES])
def test_docs_code_blocks_run(page, tmp_path, monkeypatch):
    """The page's Python blocks execute without error, from a scratch working directory."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("WANDB_MODE", os.environ.get("WANDB_MODE", "disabled"))
    namespace: dict = {"__name__": "__docs__"}
    for index, code in enumerate(re.findall(r"```python\n(.*?)```", page.read_text(), re.S)):
        exec(compile(included(code), f"{page.name}[block {index}]", "exec"), namespace)
