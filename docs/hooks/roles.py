"""griffe extension: Sphinx roles in docstrings (``:func:`dmtjax.x```) as Markdown.

The package's docstrings name other objects the Sphinx way. mkdocstrings would print the
role literally; this turns a role naming a public ``dmtjax`` object into a cross-reference
(``[`dmtjax.x`][dmtjax.x]``, checked by the strict build) and any other into plain code.
A leading ``~`` (Sphinx: show the last part only) is honoured.
"""

from __future__ import annotations

import re

import griffe

ROLE = re.compile(r":(?:func|class|meth|mod|attr|data|obj|exc):`(~?)([\w.]+)`")


def _markdown(match: re.Match) -> str:
    short, target = match.groups()
    title = target.rsplit(".", 1)[-1] if short else target
    public = target.startswith("dmtjax.") and not any(p.startswith("_") for p in
                                                     target.split("."))
    return f"[`{title}`][{target}]" if public else f"`{title}`"


class SphinxRoles(griffe.Extension):
    def on_instance(self, *, obj, **kwargs) -> None:
        if obj.docstring is not None:
            obj.docstring.value = ROLE.sub(_markdown, obj.docstring.value)
