"""Assemble the report's sections (tables, figures, notes) into one HTML page and one Markdown file.

The HTML is static and self-contained apart from the PNG files it references next to it
(``figures/``), so it opens from disk, in a browser on a cluster's head node, or headless.
"""
from __future__ import annotations

import html
from dataclasses import dataclass, field

from dashboards.table_model import Table, to_html, to_markdown

STYLE = """
body { font-family: -apple-system, 'Segoe UI', Helvetica, Arial, sans-serif; margin: 2em auto; max-width: 1500px;
       color: #222; padding: 0 1em; }
h1 { border-bottom: 2px solid #444; } h2 { margin-top: 2.2em; border-bottom: 1px solid #bbb; }
table { border-collapse: collapse; margin: 0.6em 0; font-size: 13px; }
th, td { border: 1px solid #ccc; padding: 3px 7px; text-align: right; white-space: nowrap; }
thead th { background: #eef1f5; text-align: center; } th.row { text-align: left; background: #fafafa; }
figure { margin: 1.2em 0; } figcaption { margin-bottom: 0.4em; } img { max-width: 100%; border: 1px solid #ddd; }
p.note, p.meta { color: #555; font-size: 13px; margin: 0.2em 0; } nav a { margin-right: 1em; }
p.warning { color: #a40000; font-weight: bold; margin: 0.3em 0; }
a.run { font-size: 11px; font-weight: normal; margin-left: 0.4em; }
"""


@dataclass
class FigureRef:
    src: str  # relative to the page
    caption: str


@dataclass
class Section:
    title: str
    anchor: str
    meta: list[str] = field(default_factory=list)
    tables: list[Table] = field(default_factory=list)
    figures: list[FigureRef] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def html_page(title: str, intro: list[str], sections: list[Section]) -> str:
    nav = " ".join(f"<a href='#{html.escape(s.anchor)}'>{html.escape(s.title)}</a>" for s in sections)
    parts = [f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>{html.escape(title)}</title>",
             f"<style>{STYLE}</style></head><body><h1>{html.escape(title)}</h1>",
             *(f"<p class='meta'>{html.escape(line)}</p>" for line in intro), f"<nav>{nav}</nav>"]
    for s in sections:
        parts.append(f"<section id='{html.escape(s.anchor)}'><h2>{html.escape(s.title)}</h2>")
        parts += [f"<p class='meta'>{html.escape(m)}</p>" for m in s.meta]
        parts += [to_html(t) for t in s.tables]
        for f in s.figures:
            parts.append(f"<figure><figcaption>{html.escape(f.caption)}</figcaption>"
                         f"<img src='{html.escape(f.src)}' alt='{html.escape(f.caption)}'></figure>")
        parts += [f"<p class='note'>{html.escape(n)}</p>" for n in s.notes]
        parts.append("</section>")
    parts.append("</body></html>")
    return "\n".join(parts)


def markdown_page(title: str, intro: list[str], sections: list[Section]) -> str:
    lines = [f"# {title}", "", *(f"{line}  " for line in intro)]
    for s in sections:
        lines += ["", f"## {s.title}", "", *(f"{m}  " for m in s.meta), ""]
        for t in s.tables:
            lines += [to_markdown(t), ""]
        lines += [f"![{f.caption}]({f.src})" for f in s.figures]
        lines += ["", *s.notes]
    return "\n".join(lines).rstrip() + "\n"
