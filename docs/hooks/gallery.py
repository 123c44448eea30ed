"""mkdocs hook: fill gallery.md with every image under docs/figures/, one section per folder.

The list is built from the files mkdocs found, at build time, so a figure an experiment adds
or renames shows up (or goes) without editing the page, and every link is to a real file.
Each figure is shown with its caption from docs/figures/captions.yml; a figure without one
(or a caption without its figure) fails the build.
"""

from __future__ import annotations

import posixpath
from pathlib import Path

import yaml
from mkdocs.exceptions import PluginError

MARKER = "<!-- gallery -->"
IMAGES = (".png", ".svg", ".jpg", ".jpeg", ".gif")


def on_page_markdown(markdown, page, config, files):
    if page.file.src_uri != "gallery.md" or MARKER not in markdown:
        return markdown
    folders: dict[str, list[str]] = {}
    for f in files:
        uri = f.src_uri
        if uri.startswith("figures/") and uri.lower().endswith(IMAGES):
            folders.setdefault(posixpath.dirname(uri), []).append(uri)
    if not folders:
        return markdown.replace(MARKER, "*No figures yet.*")
    captions = yaml.safe_load((Path(config.docs_dir) / "figures" / "captions.yml").read_text(
        encoding="utf-8")) or {}
    figures = {posixpath.relpath(u, "figures") for us in folders.values() for u in us}
    if figures != set(captions):
        raise PluginError("docs/figures/captions.yml: no caption for "
                          f"{sorted(figures - set(captions))}; no figure for "
                          f"{sorted(set(captions) - figures)}")
    parts = []
    for folder in sorted(folders):
        parts.append(f"## {posixpath.relpath(folder, 'figures')}\n")
        for uri in sorted(folders[folder]):
            caption = captions[posixpath.relpath(uri, "figures")]
            parts.append(f"![{caption}]({uri})\n\n*{caption}* "
                         f"(`{posixpath.basename(uri)}`)\n")
    return markdown.replace(MARKER, "\n".join(parts))
