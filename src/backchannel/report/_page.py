"""A report page as records: sections of text, tables, figures and the commands that recompute them,
written as ``report.md`` and ``index.html`` from the same records."""

from __future__ import annotations

import html
from dataclasses import dataclass
from pathlib import Path

from backchannel._io import atomic_write_text

__all__ = ["Commands", "Figure", "Section", "Table", "columns", "write_page"]


@dataclass(frozen=True)
class Table:
    header: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]

    def markdown(self) -> str:
        lines = ["| " + " | ".join(self.header) + " |", "|" + "---|" * len(self.header)]
        return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in self.rows])

    def html(self) -> str:
        head = "".join(f"<th>{html.escape(h)}</th>" for h in self.header)
        body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in self.rows)
        return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def columns(header: str) -> tuple[str, ...]:
    """A table's header from its column names written as one line, ``"fold | policy | ..."``."""
    return tuple(name.strip() for name in header.split(" | "))


@dataclass(frozen=True)
class Figure:
    path: str
    """relative to the report's folder"""


@dataclass(frozen=True)
class Commands:
    """Command lines that recompute what the section shows; ``REPORT`` stands for the report's folder."""

    lines: tuple[str, ...]


Item = Table | Figure | Commands


@dataclass(frozen=True)
class Section:
    title: str
    text: str
    items: tuple[Item, ...] = ()


_STYLE = (
    "body{font-family:sans-serif;max-width:60em;margin:2em auto;line-height:1.4}"
    "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:.3em .6em;text-align:right}"
    "pre{background:#f4f4f4;padding:.6em;overflow-x:auto}"
)


def write_page(root: Path, title: str, intro: str, sections: list[Section]) -> Path:
    """``root/report.md`` and ``root/index.html``; returns the page."""
    md = [f"# {title}", "", intro, ""]
    body = [f"<h1>{html.escape(title)}</h1><p>{html.escape(intro)}</p>"]
    for section in sections:
        md += [f"## {section.title}", "", section.text, ""]
        body.append(f"<h2>{html.escape(section.title)}</h2><p>{html.escape(section.text)}</p>")
        for item in section.items:
            if isinstance(item, Figure):
                md += [f"![{section.title}]({item.path})", ""]
                alt = html.escape(section.title)
                body.append(f'<p><img src="{item.path}" alt="{alt}" style="max-width:100%"></p>')
            elif isinstance(item, Table):
                md += [item.markdown(), ""]
                body.append(item.html())
            else:
                md += ["Recompute:", "", "```", *item.lines, "```", ""]
                body.append(f"<p>Recompute:</p><pre>{html.escape(chr(10).join(item.lines))}</pre>")
    atomic_write_text(root / "report.md", "\n".join(md))
    page = f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
    page += f"<style>{_STYLE}</style></head><body>{''.join(body)}</body></html>\n"
    return atomic_write_text(root / "index.html", page)
