"""mkdocs hook: formulas rendered to MathML when the site is built.

``pymdownx.arithmatex`` (generic mode) wraps each formula as ``\\( ... \\)`` in a
``span.arithmatex`` or ``\\[ ... \\]`` in a ``div.arithmatex``; this replaces them by the
MathML that ``latex2mathml`` makes of the TeX. Browsers draw MathML themselves, so the
formulas show with no JavaScript and no network. A formula it cannot convert fails the
build with the page's name.
"""

from __future__ import annotations

import html
import re

from latex2mathml.converter import convert
from mkdocs.exceptions import PluginError

FORMULA = re.compile(r'<(span|div) class="arithmatex">(.*?)</\1>', re.S)


def mathml(tex: str, display: bool) -> str:
    return convert(tex, display="block" if display else "inline")


def on_page_content(content, page, config, files):
    def render(match: re.Match) -> str:
        tag, body = match.groups()
        tex = html.unescape(body).strip()
        if tex[:2] not in ("\\(", "\\[") or tex[-2:] not in ("\\)", "\\]"):
            raise PluginError(f"{page.file.src_uri}: unexpected formula markup {tex[:40]!r}")
        try:
            return mathml(tex[2:-2], display=tag == "div")
        except Exception as e:  # latex2mathml raises many kinds; the build must say which
            raise PluginError(f"{page.file.src_uri}: cannot render {tex!r}: {e}") from e

    return FORMULA.sub(render, content)
