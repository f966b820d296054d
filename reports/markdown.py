"""Render a Document to markdown, figures as PNG files beside it.

Plain and diff-friendly, like qpbenchmark's results files: one table per block, numbers
right-aligned by the table's alignment row, no HTML.
"""

from __future__ import annotations

from pathlib import Path

from tabulate import tabulate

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

FIGURE_DIR = "figures"


def table_markdown(table: Table) -> str:
    """A table as a GitHub-flavoured markdown table."""
    headers, rows, numeric = table_cells(table)
    if not rows:
        return "_(none)_"
    # A "|" inside a cell would end the cell: escape it.
    rows = [[c.replace("|", "\\|") for c in row] for row in rows]
    return tabulate(rows, headers, tablefmt="pipe", disable_numparse=True,
                    colalign=["right" if n else "left" for n in numeric])


def _block(block: Block, doc: Document) -> list[str]:
    if isinstance(block, Heading):
        return ["#" * block.level + " " + block.text, ""]
    if isinstance(block, Text):
        return [block.text, ""]
    if isinstance(block, Bullets):
        return [*(f"- {item}" for item in block.items), ""]
    if isinstance(block, Contents):
        return [*(f"{i}. [{h.text}](#{h.anchor})" for i, h in enumerate(doc.sections(), 1)), ""]
    if isinstance(block, Details):
        return [f"### {block.summary}", "", *(line for b in block.blocks for line in _block(b, doc))]
    if isinstance(block, Table):
        return [f"**{block.title}**", "", table_markdown(block), ""]
    if isinstance(block, Figure):
        out = [f"![{block.title}]({FIGURE_DIR}/{block.file_name})", ""]
        return out + ([f"_{block.caption}_", ""] if block.caption else [])
    raise TypeError(f"unknown block {type(block).__name__}")


def render(doc: Document) -> str:
    """The document as markdown; figures are referenced under ``figures/``."""
    out = [f"# {doc.title}", ""]
    for block in doc.blocks:
        out += _block(block, doc)
    return "\n".join(out)


def write(doc: Document, path: Path) -> list[Path]:
    """Write the markdown file and its figures (``path.parent / figures``); returns every path written."""
    fig_dir = path.parent / FIGURE_DIR
    fig_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for fig in doc.figures():
        written.append(write_atomically(fig_dir / fig.file_name, fig.image.data))
    return [*written, write_atomically(path, render(doc))]
