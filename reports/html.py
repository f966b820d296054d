"""Render a Document to one self-contained HTML file (figures embedded, opens offline)."""

from __future__ import annotations

import base64
import html
import re
from pathlib import Path

import jinja2

from mpcbench.reports.document import (
    Block,
    Bullets,
    Contents,
    Details,
    Document,
    Figure,
    Heading,
    Table,
    Text,
    table_cells,
    write_atomically,
)

_ENV = jinja2.Environment(
    loader=jinja2.PackageLoader("mpcbench.reports", "templates"),
    autoescape=jinja2.select_autoescape(["html", "j2"]),
)


_HYPHENATED = re.compile(r"(?<![\w.-])(\w[\w.]*(?:[-/]\w[\w.]*)+)")


def inline(text: str) -> str:
    """Escape text, turn ``code`` spans into <code> elements, and keep hyphenated names whole.

    Chromium breaks a line after a hyphen, so "ipopt-ms" could read "ipopt-" / "ms": every
    word with a hyphen or a slash inside goes into a span that does not wrap.
    """
    out, at = [], 0
    for m in _LINK.finditer(text):  # [label](page.html): a link to a page beside this one, never a scheme
        out += [_plain(text[at:m.start()]), f'<a href="{html.escape(m.group(2))}">{_plain(m.group(1))}</a>']
        at = m.end()
    return "".join([*out, _plain(text[at:])])


# the label may hold one level of brackets (a scenario[variant]); a relative target: no colon, no scheme
_LINK = re.compile(r"\[((?:[^\[\]\n]|\[[^\[\]\n]*\])+)\]\(([\w./=,+%-]+)\)")


def _plain(text: str) -> str:
    escaped = _HYPHENATED.sub(r'<span class="nw">\1</span>', html.escape(text, quote=False))
    return re.sub(r"`([^`]+)`", r"<code>\1</code>", escaped)


def table_html(table: Table) -> str:
    """A table in a box of its own that scrolls sideways when it is wider than the page.

    Numbers are right-aligned; a cell without spaces (a backend name, a number) never breaks.
    """
    headers, rows, numeric = table_cells(table)
    head = "".join(f'<th class="{"num" if num else ""}">{html.escape(h)}</th>'
                   for h, num in zip(headers, numeric, strict=True))
    body = []
    for row in rows:
        tds = []
        for text, num in zip(row, numeric, strict=True):
            cls = "num nw" if num else ("nw" if " " not in text else "")
            tds.append(f'<td class="{cls}">{inline(text)}</td>' if cls else f"<td>{inline(text)}</td>")
        body.append("<tr>" + "".join(tds) + "</tr>")
    return (f'<div class="tbl-title">{inline(table.title)}</div>\n<div class="scroll"><table class="tbl">'
            f"<thead><tr>{head}</tr></thead><tbody>\n" + "\n".join(body) + "\n</tbody></table></div>")


def figure_html(fig: Figure) -> str:
    """An embedded PNG shown at half its pixel width (it is rendered at 2x), never wider than the page.

    ``data-font-pt`` and ``data-dpi`` let a browser check compute the displayed size of its smallest text.
    """
    img = fig.image
    data = base64.b64encode(img.data).decode("ascii")
    caption = inline(fig.title) + (": " + inline(fig.caption) if fig.caption else "")
    return (f'<figure><img alt="{html.escape(fig.title)}" width="{(img.width + 1) // 2}" '
            f'data-font-pt="{img.font_pt:g}" data-dpi="{img.dpi:g}" src="data:image/png;base64,{data}">'
            f"<figcaption>{caption}</figcaption></figure>")


def block_html(block: Block, doc: Document) -> str:
    """One block as HTML."""
    if isinstance(block, Heading):
        return f'<h{block.level} id="{block.anchor}">{inline(block.text)}</h{block.level}>'
    if isinstance(block, Text):
        return f"<p>{inline(block.text)}</p>"
    if isinstance(block, Bullets):
        items = "".join(f"<li>{inline(i)}</li>" for i in block.items)
        return f'<ul class="verdict">{items}</ul>' if block.box else f"<ul>{items}</ul>"
    if isinstance(block, Contents):
        links = "".join(f'<li><a href="#{h.anchor}">{inline(h.text)}</a></li>' for h in doc.sections())
        return f'<nav><div class="tbl-title">Contents</div><ol>{links}</ol></nav>'
    if isinstance(block, Details):
        inner = "\n".join(block_html(b, doc) for b in block.blocks)
        return f"<details><summary>{inline(block.summary)}</summary>\n{inner}\n</details>"
    if isinstance(block, Table):
        return table_html(block)
    if isinstance(block, Figure):
        return figure_html(block)
    raise TypeError(f"unknown block {type(block).__name__}")


def render(doc: Document) -> str:
    """The document as one HTML page."""
    return page(doc.title, [block_html(b, doc) for b in doc.blocks])


def page(title: str, blocks: list[str]) -> str:
    """An HTML page of blocks already rendered (trusted: made by mpcbench)."""
    return _ENV.get_template("report.html.j2").render(title=title, blocks=blocks)


def write(doc: Document, path: Path) -> list[Path]:
    """Write the HTML file; returns the path written."""
    return [write_atomically(path, render(doc))]
