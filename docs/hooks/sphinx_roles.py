"""Griffe extension: the docstrings' Sphinx roles as mkdocstrings Markdown, at build time.

The docstrings follow TorchRL's form (Google sections with Sphinx roles such as
``:class:`~torchrl_lcbt.LCBT``` and ``:math:`\\rho```, and ``.. math::`` blocks), which reads well in
``help()`` and in an editor. mkdocstrings renders Markdown, where those roles would show as plain text.
Rewriting them here, once the whole package is loaded, keeps one docstring form in the sources (no
edit of every module) and gives the API page links and rendered math:

- ``:class:`~a.b.C``` (and ``:meth:``, ``:func:``, ``:mod:``, ``:data:``, ``:attr:``, ``:exc:``,
  ``:obj:``) becomes an optional cross-reference to ``a.b.C`` titled ``C`` (``a.b.C`` without the
  tilde, ``title`` for ``title <target>``); a name that is not absolute is looked up in the enclosing
  class, module and packages. A target the site does not document stays plain code, without a warning;
- ``:math:`x``` becomes ``\\(x\\)`` and a ``.. math::`` block a ``$$`` block, which
  ``pymdownx.arithmatex`` hands to MathJax.
"""

from __future__ import annotations

import html
import re
import textwrap

import griffe

ROLE = re.compile(r":(?:py:)?(class|meth|func|mod|data|attr|exc|obj|math):`([^`]+)`")
TITLED = re.compile(r"^(?P<title>.*?)\s*<(?P<target>[^<>]+)>$")
MATH_BLOCK = re.compile(r"^(?P<indent>[ \t]*)\.\. math::[ \t]*(?P<inline>.*)$")
# Names written without their package in the sources' docstrings (``envs.SliderEnv``).
PREFIXES = ("", "torchrl_lcbt.")


class SphinxRoles(griffe.Extension):
    """Rewrites the Sphinx roles and ``.. math::`` blocks of every docstring of the package."""

    def on_package(self, *, pkg: griffe.Module, loader: griffe.GriffeLoader, **kwargs) -> None:
        self.collection = loader.modules_collection
        seen: set[int] = set()
        self._walk(pkg, seen)

    def _walk(self, obj: griffe.Object, seen: set[int]) -> None:
        if id(obj) in seen:
            return
        seen.add(id(obj))
        if obj.docstring is not None:
            obj.docstring.value = self.rewrite(obj.docstring.value, obj)
        for member in obj.members.values():
            if not member.is_alias:
                self._walk(member, seen)

    # ------------------------------------------------------------------ rewriting
    def rewrite(self, text: str, context: griffe.Object) -> str:
        text = math_blocks(text)
        return ROLE.sub(lambda match: self._role(match, context), text)

    def _role(self, match: re.Match, context: griffe.Object) -> str:
        role, body = match.group(1), match.group(2)
        if role == "math":
            return rf"\({body}\)"
        titled = TITLED.match(body)
        if titled:
            title, target = titled["title"], titled["target"]
        else:
            short = body.startswith("~")
            target = body.lstrip("~")
            title = target.rsplit(".", 1)[-1] if short else target.lstrip(".")
            if role in ("meth", "func"):
                title += "()"
        target = target.lstrip("~")
        path = self.resolve(target, context)
        code = f"<code>{html.escape(title)}</code>"
        if path is None:
            return code
        return f'<autoref identifier="{html.escape(path)}" optional>{code}</autoref>'

    def resolve(self, target: str, context: griffe.Object) -> str | None:
        """The path of the object ``target`` names, seen from ``context``, or ``None``."""
        candidates = []
        if target.startswith("."):
            # As a relative import: one dot is the package of the docstring's module.
            package = context.module
            if not package.is_package and package.parent is not None:
                package = package.parent
            name = target.lstrip(".")
            for _ in range(len(target) - len(name) - 1):
                package = package.parent or package
            candidates.append(f"{package.path}.{name}")
        else:
            scope = context
            while scope is not None:
                candidates.append(f"{scope.path}.{target}")
                scope = scope.parent
            candidates += [prefix + target for prefix in PREFIXES]
        for candidate in candidates:
            found = self._lookup(candidate)
            if found is not None:
                return found
        return None

    def _lookup(self, path: str) -> str | None:
        try:
            obj = self.collection.get_member(path)
        except (KeyError, ValueError, IndexError, AttributeError, griffe.AliasResolutionError):
            return None
        if obj is None:
            return None
        try:
            return obj.canonical_path if obj.is_alias else obj.path
        except griffe.AliasResolutionError:
            return None


def math_blocks(text: str) -> str:
    """``.. math::`` directives (and their indented body) as ``$$`` blocks."""
    lines = text.splitlines()
    out: list[str] = []
    index = 0
    while index < len(lines):
        directive = MATH_BLOCK.match(lines[index])
        if directive is None:
            out.append(lines[index])
            index += 1
            continue
        indent = len(directive["indent"].expandtabs())
        body = [directive["inline"]] if directive["inline"].strip() else []
        index += 1
        while index < len(lines):
            line = lines[index]
            if line.strip() and len(line) - len(line.lstrip()) <= indent:
                break
            body.append(line)
            index += 1
        while body and not body[-1].strip():
            body.pop()
        formula = textwrap.dedent("\n".join(line for line in body if line.strip() or body))
        prefix = " " * indent
        out += ["", f"{prefix}$$"]
        out += [prefix + line if line.strip() else "" for line in formula.strip("\n").splitlines()]
        out += [f"{prefix}$$", ""]
    return "\n".join(out)
