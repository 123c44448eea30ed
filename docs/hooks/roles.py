"""griffe extension: Sphinx roles in docstrings (``:func:`dmtjax.x```) as Markdown.

The package's docstrings name other objects the Sphinx way. mkdocstrings would print the
role literally; this turns a role naming a public ``dmtjax`` object into a cross-reference
(``[`dmtjax.x`][dmtjax.x]``, checked by the strict build) and any other into plain code.
A leading ``~`` (Sphinx: show the last part only) is honoured. A ``.. math::`` directive
(its formula on the same line and the more indented lines after it) becomes a ``$$``
block and a ``:math:`` role inline ``$...$``, which ``pymdownx.arithmatex`` and
``hooks/math.py`` render. A code span naming a private object (``tessellate.delaunay``,
``dmtjax._criteria.terms``, ``_volume_with_unknowns``) has no API page to link to: it is
rewritten to name the source file that holds it.
"""

from __future__ import annotations

import re
from pathlib import Path

import griffe

ROLE = re.compile(r":(?:func|class|meth|mod|attr|data|obj|exc):`(~?)([\w.]+)`")
MATH_ROLE = re.compile(r":math:`([^`]*)`")
MATH = re.compile(r"^([ \t]*)\.\. math::[ \t]*(.*(?:\n\1[ \t]+\S.*)*)", re.M)


def _math(match: re.Match) -> str:
    indent, tex = match.groups()
    lines = [line.strip() for line in tex.splitlines()]
    return f"{indent}$$\n" + "".join(f"{indent}{line}\n" for line in lines) + f"{indent}$$"


PACKAGE = Path(__file__).resolve().parents[2] / "dmtjax"
#: The modules of the private subpackages by their last name (``cpu`` -> dmtjax/_smoothing/cpu.py).
MODULES = {p.stem: p.relative_to(PACKAGE.parent).as_posix() for p in PACKAGE.glob("_*/**/*.py")
           if p.stem != "__init__"}
PRIVATE = re.compile(r"``((?:dmtjax\.)?_\w+(?:\.\w+)*|(?:%s)\.\w+(?:\.\w+)*)``" % "|".join(MODULES))


def _source(parts: list[str]) -> tuple[str, str] | None:
    """The file that holds a dotted name (``dmtjax._smoothing.cpu.Pass``, ``cpu.Pass``) and
    the rest of the name, or None where no private module holds it."""
    if parts[0] in MODULES:
        return MODULES[parts[0]], ".".join(parts[1:])
    if parts[0] != "dmtjax":
        return None
    for i in range(len(parts), 1, -1):
        path = "/".join(parts[:i])
        for file in (f"{path}.py", f"{path}/__init__.py"):
            if (PACKAGE.parent / file).exists():
                return file, ".".join(parts[i:])
    return None


def _private(match: re.Match, module: str) -> str:
    """``dmtjax._pkg.mod`` -> dmtjax/_pkg/mod.py; ``mod.name`` -> name in dmtjax/_pkg/mod.py; a
    bare ``_name`` -> _name in ``module`` (the docstring's own file)."""
    name = match.group(1)
    found = _source(name.split("."))
    if found is None:
        return f"`{name}` in `{module}`"
    path, rest = found
    return f"`{rest}` in `{path}`" if rest else f"`{path}`"


def _markdown(match: re.Match) -> str:
    short, target = match.groups()
    title = target.rsplit(".", 1)[-1] if short else target
    parts = target.split(".")
    if parts[0] == "dmtjax" and any(p.startswith("_") for p in parts):
        found = _source(parts)  # no API page: name the file that holds it
        if found is not None:
            path, rest = found
            return f"`{rest}` in `{path}`" if rest else f"`{path}`"
    return f"[`{title}`][{target}]" if parts[0] == "dmtjax" else f"`{title}`"


class SphinxRoles(griffe.Extension):
    def on_instance(self, *, obj, **kwargs) -> None:
        if obj.docstring is not None:
            value = ROLE.sub(_markdown, obj.docstring.value)
            module = str(obj.filepath.relative_to(obj.filepath.parents[1])) if isinstance(
                obj.filepath, Path) else "the source"
            value = PRIVATE.sub(lambda m: _private(m, module), value)
            obj.docstring.value = MATH.sub(_math, MATH_ROLE.sub(r"$\1$", value))
