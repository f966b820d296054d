"""Render a Document to markdown, figures as PNG files beside it."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from mpcbench.reports.document import Bullets, Document, Figure, Heading, Table, Text, write_atomically

FIGURE_DIR = "figures"


def table_markdown(frame: pd.DataFrame, floatfmt: str = ".4g") -> str:
    """A DataFrame as a GitHub-flavoured markdown table."""
    if frame.empty:
        return "_(empty)_"
    # A "|" inside a cell would end the cell: escape it.
    escaped = frame.apply(
        lambda col: col.map(lambda v: v.replace("|", "\\|") if isinstance(v, str) else v)
    )
    return escaped.to_markdown(index=False, floatfmt=floatfmt)


def render(doc: Document) -> str:
    """The document as markdown; figures are referenced under ``figures/``."""
    out = [f"# {doc.title}", ""]
    for block in doc.blocks:
        if isinstance(block, Heading):
            out += ["#" * block.level + " " + block.text, ""]
        elif isinstance(block, Text):
            out += [block.text, ""]
        elif isinstance(block, Bullets):
            out += [f"- {item}" for item in block.items] + [""]
        elif isinstance(block, Table):
            out += [f"**{block.title}**", "", table_markdown(block.frame, block.floatfmt), ""]
        elif isinstance(block, Figure):
            out += [f"![{block.title}]({FIGURE_DIR}/{block.file_name})", ""]
            if block.caption:
                out += [f"_{block.caption}_", ""]
    return "\n".join(out)


def write(doc: Document, path: Path) -> list[Path]:
    """Write the markdown file and its figures (``path.parent / figures``); returns every path written."""
    fig_dir = path.parent / FIGURE_DIR
    fig_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for fig in doc.figures():
        written.append(write_atomically(fig_dir / fig.file_name, fig.png))
    return [*written, write_atomically(path, render(doc))]
