"""griffe extension: Sphinx roles in docstrings (``:func:`dmtjax.x```) as Markdown.

The package's docstrings name other objects the Sphinx way. mkdocstrings would print the
role literally; this turns a role naming a public ``dmtjax`` object into a cross-reference
(``[`dmtjax.x`][dmtjax.x]``, checked by the strict build) and any other into plain code.
A leading ``~`` (Sphinx: show the last part only) is honoured. A ``.. math::`` directive
(its formula on the same line and the more indented lines after it) becomes a ``$$``
block and a ``:math:`` role inline ``$...$``, which ``pymdownx.arithmatex`` and
``hooks/math.py`` render. A code span naming a private object (``_tessellate.delaunay``,
``dmtjax._criteria``, ``_volume_with_unknowns``) has no API page to link to: it is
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


PRIVATE = re.compile(r"``(dmtjax\.)?(_\w+)((?:\.\w+)*)``")


def _private(match: re.Match, module: str) -> str:
    """``dmtjax._mod`` -> dmtjax/_mod.py; ``_mod.name`` -> name in dmtjax/_mod.py; a bare
    ``_name`` -> _name in ``module`` (the docstring's own file)."""
    package, first, rest = match.groups()
    if rest:
        return f"`{rest[1:]}` in `dmtjax/{first}.py`"
    return f"`dmtjax/{first}.py`" if package else f"`{first}` in `{module}`"


def _markdown(match: re.Match) -> str:
    short, target = match.groups()
    title = target.rsplit(".", 1)[-1] if short else target
    parts = target.split(".")
    private = [i for i, p in enumerate(parts) if p.startswith("_")]
    if parts[0] == "dmtjax" and private:  # no API page: name the file that holds it
        i = private[0]
        path, rest = "/".join(parts[:i + 1]) + ".py", ".".join(parts[i + 1:])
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
