"""Episode ids as numpy arrays: the 64-bit numbers their 16 hex digits spell, sorted for set work.

A grid of 10^6 episodes holds 8 MB of ids this way (Python strings in a set cost about 200
bytes each). Sorted numbers are in the order of the sorted strings, so a grid's digest is that
of its sorted id strings. Set work is numpy's: ``np.unique``, ``np.isin``.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Iterable
from typing import Any

import numpy as np

Ids = np.ndarray  # one episode id each, as uint64
WIDTH = 16  # hex digits of an episode id
CHUNK = 65_536  # ids hashed at a time (``digest``)
_HEX = re.compile(r"[0-9a-f]*")


def id_values(ids: Iterable[str | bytes] | Ids) -> Ids:
    """``ids`` as numbers, in their order; ``ValueError`` for one that is not 16 hex digits."""
    if isinstance(ids, np.ndarray) and ids.dtype == np.uint64:
        return ids
    strings = [i.decode("ascii", "replace") if isinstance(i, bytes) else str(i) for i in ids]
    text = "".join(strings)
    if len(text) != WIDTH * len(strings) or not _HEX.fullmatch(text):
        bad = next(s for s in strings if len(s) != WIDTH or not _HEX.fullmatch(s))
        raise ValueError(f"episode_id = {bad[:40]!r}: not an episode id (16 hex digits)")
    return np.frombuffer(bytes.fromhex(text), dtype=">u8").astype(np.uint64)


def as_bytes(ids: Ids) -> np.ndarray:
    """``ids`` spelled in their 16 hex digits, as fixed-width bytes."""
    return np.frombuffer(ids.astype(">u8").tobytes().hex().encode("ascii"), dtype=f"S{WIDTH}")


def id_set(ids: Iterable[str] | Ids) -> Ids:
    """``ids`` sorted, each once (``np.unique``)."""
    return np.unique(id_values(ids))


def id_strings(ids: Ids) -> list[str]:
    """The ids as Python strings."""
    return [bytes(i).decode() for i in as_bytes(ids)]


def column_ids(table: Any) -> Ids:
    """A table's episode_id column as ``id_values``."""
    return id_values(table.column("episode_id").to_pylist())


def digest(ids: Ids) -> str:
    """The hash of sorted ids joined by newlines: a grid's identity (``ids``: an ``id_set``)."""
    h = hashlib.sha256()
    for start in range(0, len(ids), CHUNK):
        if start:
            h.update(b"\n")
        h.update(b"\n".join(as_bytes(ids[start:start + CHUNK]).tolist()))
    return h.hexdigest()[:16]


def unpack(data: dict[str, Any]) -> Ids | None:
    """The ids an older grid.json holds (a string of fixed-width ids, or a list) as an ``id_set``, or ``None``."""
    ids, width = data.get("ids"), data.get("id_width")
    try:
        if isinstance(ids, list):
            return id_set([str(i) for i in ids])
        if isinstance(ids, str) and width == WIDTH and len(ids) % WIDTH == 0:
            return id_set(np.frombuffer(ids.encode("ascii"), dtype=f"S{WIDTH}"))
    except ValueError:  # not ours (UnicodeEncodeError included)
        pass
    return None
