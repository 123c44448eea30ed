"""mkdocs hook: fill gallery.md with every image under docs/figures/, one section per folder.

The list is built from the files mkdocs found, at build time, so a figure an experiment adds
or renames shows up (or goes) without editing the page, and every link is to a real file.
"""

from __future__ import annotations

import posixpath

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
    parts = []
    for folder in sorted(folders):
        parts.append(f"## {posixpath.relpath(folder, 'figures')}\n")
        for uri in sorted(folders[folder]):
            name = posixpath.splitext(posixpath.basename(uri))[0]
            parts.append(f"![{name}]({uri})\n\n`{posixpath.basename(uri)}`\n")
    return markdown.replace(MARKER, "\n".join(parts))
