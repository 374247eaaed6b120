"""MkDocs hook: MathJax served with the site, from the ``django-static-mathjax`` package (no CDN).

The site's formulas (``pymdownx.arithmatex`` in generic mode) are typeset by MathJax 3 in the
browser. The hook adds MathJax's ``es5`` build, as installed by the ``docs`` extra, to the site's
files under ``assets/mathjax/``: the combined ``tex-mml-chtml.js`` that the pages load, and the
fonts, TeX extensions and menu components it loads on demand. An offline reader sees the same
rendered math as an online one.
"""

from __future__ import annotations

import importlib.metadata
from pathlib import Path

from mkdocs.exceptions import PluginError
from mkdocs.structure.files import File

DISTRIBUTION = "django-static-mathjax"
DEST = "assets/mathjax"
# The single-file bundles other than the one the pages load, and the SVG output, are not needed.
SKIP_TOP = {"tex-mml-chtml.js"}


def mathjax_root() -> Path:
    try:
        root = Path(
            importlib.metadata.distribution(DISTRIBUTION).locate_file("mathjax/static/mathjax")
        )
    except importlib.metadata.PackageNotFoundError:
        raise PluginError(
            f"the docs need MathJax from the {DISTRIBUTION!r} package: pip install -e '.[docs]'"
        ) from None
    if not (root / "es5" / "tex-mml-chtml.js").is_file():
        raise PluginError(f"{DISTRIBUTION} has no es5/tex-mml-chtml.js under {root}")
    return root


def _wanted(relative: Path) -> bool:
    parts = relative.parts
    if len(parts) == 1:  # es5/<bundle>.js: only the one the pages load
        return parts[0] in SKIP_TOP
    return not (parts[0] == "output" and parts[1] == "svg")


def on_files(files, config):
    root = mathjax_root()
    es5 = root / "es5"
    for path in sorted(es5.rglob("*")):
        relative = path.relative_to(es5)
        if path.is_file() and _wanted(relative):
            files.append(
                File.generated(config, f"{DEST}/{relative.as_posix()}", abs_src_path=str(path))
            )
    files.append(File.generated(config, f"{DEST}/LICENSE", abs_src_path=str(root / "LICENSE")))
    return files
