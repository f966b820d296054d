"""Episode ids held compactly: arrays of fixed-width bytes, not Python strings in sets and dicts.

A grid's ids live from the scan of its folder to the end of the run. As Python strings in
sets and dicts they cost about 200 bytes an episode (200 MB at a million); as numpy arrays of
fixed-width bytes (``S16``: ids are 16 hex digits), 16. An ``id_set`` is sorted and holds each
id once, so membership is a binary search (``contains``).
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from typing import Any

import numpy as np

CHUNK = 65_536  # ids converted (or hashed) at a time, so that no list of a grid's strings is built
Ids = np.ndarray  # of fixed-width bytes (numpy "S"), one episode id each


def id_values(ids: Iterable[str] | Ids) -> Ids:
    """``ids`` as an array of fixed-width bytes, in their order (ids are ASCII: hex hashes)."""
    if isinstance(ids, np.ndarray) and ids.dtype.kind == "S":
        return ids
    values = np.array(list(ids) if not isinstance(ids, list) else ids, dtype="S")
    return values if len(values) else np.array([], dtype="S16")


def id_set(ids: Iterable[str] | Ids) -> Ids:
    """``ids`` sorted, each once: what ``contains`` and ``np.array_equal`` take."""
    return np.unique(id_values(ids))


def contains(held: Ids, values: Ids) -> np.ndarray:
    """Which of ``values`` are in ``held`` (an ``id_set``): a boolean mask, in ``values``' order."""
    if not len(held) or not len(values):
        return np.zeros(len(values), dtype=bool)
    at = np.minimum(np.searchsorted(held, values), len(held) - 1)
    return np.asarray(held[at] == values, dtype=bool)


def id_strings(ids: Ids) -> list[str]:
    """The ids as Python strings (for a small set, or one row group)."""
    return [bytes(i).decode() for i in ids]


def column_ids(table: Any) -> Ids:
    """A table's episode_id column as ``id_values``."""
    return id_values(table.column("episode_id").to_pylist())


def digest(ids: Ids) -> str:
    """The hash of sorted ids joined by newlines (a grid's identity), without joining them all at once."""
    h = hashlib.sha256()
    for start in range(0, len(ids), CHUNK):
        if start:
            h.update(b"\n")
        h.update(b"\n".join(ids[start:start + CHUNK].tolist()))
    return h.hexdigest()[:16]



def pack(ids: Ids) -> dict[str, Any]:
    """Sorted ids for a JSON file: one string of fixed-width ids, not a list of a million strings."""
    width = ids.dtype.itemsize if len(ids) else 16
    padded = ids.astype(f"S{width}")
    if len(padded) and (np.char.str_len(padded) != width).any():  # ids of several widths: a list
        return {"ids": id_strings(padded)}
    return {"ids": padded.tobytes().decode("ascii"), "id_width": width}


def unpack(data: dict[str, Any]) -> Ids | None:
    """What ``pack`` wrote (or a list, as older folders hold), as an ``id_set``; ``None`` if neither."""
    ids, width = data.get("ids"), data.get("id_width")
    if isinstance(ids, list):
        return id_set(map(str, ids))
    if isinstance(ids, str) and isinstance(width, int) and width > 0 and len(ids) % width == 0:
        return id_set(np.frombuffer(ids.encode("ascii"), dtype=f"S{width}"))
    return None
