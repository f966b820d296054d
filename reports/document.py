"""A report as a list of blocks, rendered the same way to markdown and to HTML."""

from __future__ import annotations

import hashlib
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

NA = "\u2014"  # an em dash: what a cell shows where a value does not apply (never inf or nan)


@dataclass
class Heading:
    """A section title; level-2 headings are listed by ``Contents``."""

    text: str
    level: int = 2

    @property
    def anchor(self) -> str:
        """The heading's id, as GitHub makes it: lower case, spaces to hyphens, punctuation dropped."""
        return re.sub(r"[^a-z0-9 _-]", "", self.text.lower()).strip().replace(" ", "-")


@dataclass
class Text:
    """A paragraph; ``code`` spans in backticks are kept in both renderings."""

    text: str


@dataclass
class Bullets:
    """A bulleted list; ``box``: set apart (the verdict at the top of a report)."""

    items: list[str]
    box: bool = False


@dataclass
class Contents:
    """Where the list of the document's sections (its level-2 headings) goes."""


@dataclass
class Details:
    """Blocks a reader opens on demand (HTML ``<details>``; a plain section in markdown)."""

    summary: str
    blocks: list[Block]


@dataclass
class Table:
    """A table with a one-line title, so two reports diff cleanly.

    ``formats`` maps a column to its format: a ``format()`` spec, or ``sig3`` (three
    significant digits, no exponent). Other float columns use ``floatfmt``. Missing and
    non-finite values show as an em dash; numeric columns are right-aligned.
    """

    title: str
    frame: pd.DataFrame
    floatfmt: str = ".4g"
    formats: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class Image:
    """A rendered PNG with what a reader's eye needs to know of it: size in pixels, dpi, smallest font."""

    data: bytes
    width: int
    height: int
    dpi: float
    font_pt: float


@dataclass
class Figure:
    """A PNG figure; ``name`` is its file name in the markdown rendering (see ``file_name``)."""

    title: str
    name: str
    image: Image
    caption: str = ""

    @property
    def file_name(self) -> str:
        """``name`` made safe as one file name: no folders, no leading dot, at most 120 characters."""
        safe = re.sub(r"[^A-Za-z0-9._+=-]", "_", self.name).lstrip(".") or "figure.png"
        if len(safe) <= 120:
            return safe
        return safe[:100] + "-" + hashlib.sha256(safe.encode()).hexdigest()[:8] + ".png"


Block = Heading | Text | Bullets | Contents | Details | Table | Figure


def plural(n: int, word: str) -> str:
    """``1 episode``, ``2 episodes``."""
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


def sig(value: float, digits: int = 3) -> str:
    """``value`` to ``digits`` significant digits, in plain notation (1230, 12.3, 0.0123)."""
    if value == 0:
        return "0"
    decimals = max(0, digits - 1 - math.floor(math.log10(abs(value))))
    return f"{value:.{decimals}f}"


def cell(value: Any, fmt: str) -> str:
    """One table cell as text."""
    if value is None or value is pd.NA or value is pd.NaT:
        return NA
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float | int):
        if not math.isfinite(value):
            return NA
        if fmt == "sig3":
            return sig(float(value))
        if fmt == "d":
            return str(round(value))
        if not fmt:
            return str(value)
        return format(float(value) if isinstance(value, int) and fmt[-1] in "eEfFgG%" else value, fmt)
    text = str(value)
    return text if text else NA


def table_cells(table: Table) -> tuple[list[str], list[list[str]], list[bool]]:
    """Headers, rows of cell texts and which columns are numeric (right-aligned)."""
    frame = table.frame
    numeric = [pd.api.types.is_numeric_dtype(frame[c]) and not pd.api.types.is_bool_dtype(frame[c])
               for c in frame.columns]
    rows = []
    for rec in frame.itertuples(index=False):
        row = []
        for col, value, num in zip(frame.columns, rec, numeric, strict=True):
            v = value.item() if hasattr(value, "item") else value
            if isinstance(v, float) and math.isnan(v) and not num:
                v = None
            row.append(cell(v, table.formats.get(str(col), table.floatfmt if isinstance(v, float) else "")))
        rows.append(row)
    return [str(c) for c in frame.columns], rows, numeric


@dataclass
class Document:
    """A titled list of blocks."""

    title: str
    blocks: list[Block] = field(default_factory=list)

    def add(self, *blocks: Block) -> None:
        """Append blocks in order."""
        self.blocks.extend(blocks)

    def flat(self) -> list[Block]:
        """Every block in order, those inside ``Details`` included."""
        out: list[Block] = []
        for b in self.blocks:
            out += [b, *b.blocks] if isinstance(b, Details) else [b]
        return out

    def figures(self) -> list[Figure]:
        """Every figure, in order."""
        return [b for b in self.flat() if isinstance(b, Figure)]

    def sections(self) -> list[Heading]:
        """The level-2 headings, which ``Contents`` lists."""
        return [b for b in self.flat() if isinstance(b, Heading) and b.level == 2]


def write_atomically(path: Path, data: str | bytes) -> Path:
    """Write ``data`` to a temporary file beside ``path`` and move it into place: no reader sees half."""
    tmp = path.with_name(f".{path.name}.tmp")
    if isinstance(data, bytes):
        tmp.write_bytes(data)
    else:
        tmp.write_text(data)
    os.replace(tmp, path)
    return path
