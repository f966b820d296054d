"""Render a Document to one self-contained HTML file (figures embedded, opens offline)."""

from __future__ import annotations

import base64
import html
import re
from pathlib import Path

import jinja2

from mpcbench.reports.document import Bullets, Document, Figure, Heading, Table, Text, write_atomically

_ENV = jinja2.Environment(
    loader=jinja2.PackageLoader("mpcbench.reports", "templates"),
    autoescape=jinja2.select_autoescape(["html", "j2"]),
)


def inline(text: str) -> str:
    """Escape text and turn ``code`` spans into <code> elements."""
    return re.sub(r"`([^`]+)`", r"<code>\1</code>", html.escape(text))


def _block(block: object) -> dict[str, object]:
    if isinstance(block, Heading):
        return {"kind": "heading", "level": block.level, "text": block.text}
    if isinstance(block, Text):
        return {"kind": "text", "html": inline(block.text)}
    if isinstance(block, Bullets):
        return {"kind": "bullets", "entries": [inline(i) for i in block.items]}
    if isinstance(block, Table):
        table = block.frame.to_html(index=False, border=0, classes="tbl", na_rep="",
                                    float_format=lambda v: format(v, block.floatfmt))
        return {"kind": "table", "title": block.title, "html": table}
    if isinstance(block, Figure):
        data = base64.b64encode(block.png).decode("ascii")
        return {"kind": "figure", "title": block.title, "src": f"data:image/png;base64,{data}",
                "caption": block.caption}
    raise TypeError(f"unknown block {type(block).__name__}")


def render(doc: Document) -> str:
    """The document as one HTML page."""
    template = _ENV.get_template("report.html.j2")
    return template.render(title=doc.title, blocks=[_block(b) for b in doc.blocks])


def write(doc: Document, path: Path) -> list[Path]:
    """Write the HTML file; returns the path written."""
    return [write_atomically(path, render(doc))]
