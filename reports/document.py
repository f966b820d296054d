"""A report as a list of blocks, rendered the same way to markdown and to HTML."""

from __future__ import annotations

import hashlib
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd


@dataclass
class Heading:
    """A section title."""

    text: str
    level: int = 2


@dataclass
class Text:
    """A paragraph; ``code`` spans in backticks are kept in both renderings."""

    text: str


@dataclass
class Bullets:
    """A bulleted list."""

    items: list[str]


@dataclass
class Table:
    """A table with a one-line title, so two reports diff cleanly."""

    title: str
    frame: pd.DataFrame
    floatfmt: str = ".4g"


@dataclass
class Figure:
    """A PNG figure; ``name`` is its file name in the markdown rendering (see ``file_name``)."""

    title: str
    name: str
    png: bytes
    caption: str = ""

    @property
    def file_name(self) -> str:
        """``name`` made safe as one file name: no folders, no leading dot, at most 120 characters."""
        safe = re.sub(r"[^A-Za-z0-9._+=-]", "_", self.name).lstrip(".") or "figure.png"
        if len(safe) <= 120:
            return safe
        return safe[:100] + "-" + hashlib.sha256(safe.encode()).hexdigest()[:8] + ".png"


Block = Heading | Text | Bullets | Table | Figure


@dataclass
class Document:
    """A titled list of blocks."""

    title: str
    blocks: list[Block] = field(default_factory=list)

    def add(self, *blocks: Block) -> None:
        """Append blocks in order."""
        self.blocks.extend(blocks)

    def figures(self) -> list[Figure]:
        """Every figure, in order."""
        return [b for b in self.blocks if isinstance(b, Figure)]


def write_atomically(path: Path, data: str | bytes) -> Path:
    """Write ``data`` to a temporary file beside ``path`` and move it into place: no reader sees half."""
    tmp = path.with_name(f".{path.name}.tmp")
    if isinstance(data, bytes):
        tmp.write_bytes(data)
    else:
        tmp.write_text(data)
    os.replace(tmp, path)
    return path
