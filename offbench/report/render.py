"""Rendering for reports: one document, as Markdown and as a self-contained HTML page.

A document is a list of :data:`Block` s, ``(kind, payload)`` pairs: ``h1``/``h2``/``h3`` (text),
``p`` and ``warning`` (text with `code` spans), ``list`` (items), ``table`` (a :class:`Table`) and
``figure`` (a :class:`~offbench.report.analysis.Figure`). Both renderings come from the same
blocks, so the page and the Markdown always say the same. The HTML page has inline CSS and its
figures as data URIs: no script, font or stylesheet from anywhere else.
"""

from __future__ import annotations

import base64
import html
from dataclasses import dataclass
from typing import Any

__all__ = ["Table", "Block", "to_markdown", "to_html"]


@dataclass
class Table:
    """A table as strings, rendered to Markdown and HTML from the same cells.

    Attributes:
        columns: header cells.
        rows: body cells, one list per row.
        align: ``"l"`` or ``"r"`` per column.
    """

    columns: list[str]
    rows: list[list[str]]
    align: list[str]


#: One piece of a document: ``(kind, payload)``.
Block = tuple[str, Any]


def _md_cell(text: str) -> str:
    return text.replace("|", "\\|")


def to_markdown(blocks: list[Block]) -> str:
    """The document as Markdown (figures linked by file name)."""
    out = []
    for kind, payload in blocks:
        if kind in ("h1", "h2", "h3"):
            out.append("#" * int(kind[1]) + " " + payload)
        elif kind == "p":
            out.append(payload)
        elif kind == "warning":
            out.append(f"**Warning:** {payload}")
        elif kind == "list":
            out.append("\n".join(f"- {item}" for item in payload))
        elif kind == "table":
            rule = ["---:" if a == "r" else ":---" for a in payload.align]
            lines = [payload.columns, rule, *payload.rows]
            out.append("\n".join("| " + " | ".join(_md_cell(c) for c in line) + " |" for line in lines))
        elif kind == "figure":
            out.append(f"![{payload.caption}]({payload.name})")
    return "\n\n".join(out) + "\n"


def _inline_html(text: str) -> str:
    """Escape text, turning `code` spans into <code> elements."""
    parts = html.escape(text, quote=False).split("`")
    return "".join(f"<code>{p}</code>" if i % 2 else p for i, p in enumerate(parts))


_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,Helvetica,Arial,sans-serif;margin:0;color:#1d2329;background:#fff}
main{max-width:1180px;margin:0 auto;padding:1.5rem 2rem 3rem;line-height:1.45}
h1{font-size:1.7rem;margin-bottom:.4rem}h2{font-size:1.3rem;margin-top:2.2rem;border-bottom:1px solid #d8dee4;padding-bottom:.2rem}
h3{font-size:1.05rem;margin-top:1.4rem}
table{border-collapse:collapse;font-size:.82rem;margin:.6rem 0;display:block;overflow-x:auto}
th,td{padding:.28rem .55rem;border-bottom:1px solid #e4e8ec;white-space:nowrap}
th{background:#f3f5f7;text-align:left}td.r{text-align:right;font-variant-numeric:tabular-nums}
tr:hover td{background:#fafbfc}
code{font-family:ui-monospace,SFMono-Regular,Menlo,Consolas,monospace;font-size:.85em;background:#f3f5f7;padding:.05rem .25rem;border-radius:3px}
.warning{background:#fff8e1;border-left:4px solid #f0b400;padding:.4rem .7rem}
figure{margin:1rem 0}figure img{max-width:100%;height:auto;border:1px solid #e4e8ec}
figcaption{font-size:.85rem;color:#57606a;max-width:760px}
"""


def _table_html(table: Table) -> str:
    head = "".join(f"<th>{html.escape(c)}</th>" for c in table.columns)
    body = "".join(
        "<tr>" + "".join(f'<td class="{a}">{html.escape(c)}</td>' for c, a in zip(row, table.align)) + "</tr>"
        for row in table.rows
    )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def to_html(blocks: list[Block]) -> str:
    """The document as one self-contained HTML page (figures embedded)."""
    out = []
    for kind, payload in blocks:
        if kind in ("h1", "h2", "h3"):
            out.append(f"<{kind}>{html.escape(payload)}</{kind}>")
        elif kind == "p":
            out.append(f"<p>{_inline_html(payload)}</p>")
        elif kind == "warning":
            out.append(f'<p class="warning"><strong>Warning:</strong> {_inline_html(payload)}</p>')
        elif kind == "list":
            out.append("<ul>" + "".join(f"<li>{_inline_html(item)}</li>" for item in payload) + "</ul>")
        elif kind == "table":
            out.append(_table_html(payload))
        elif kind == "figure":
            data = base64.b64encode(payload.png).decode("ascii")
            caption = html.escape(payload.caption)
            out.append(f'<figure><img src="data:image/png;base64,{data}" alt="{caption}">'
                       f"<figcaption>{caption}</figcaption></figure>")
    return (
        '<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
        '<meta name="viewport" content="width=device-width, initial-scale=1">\n'
        f"<title>offbench leaderboard</title>\n<style>{_CSS}</style>\n</head>\n<body>\n<main>\n"
        + "\n".join(out) + "\n</main>\n</body>\n</html>\n"
    )
