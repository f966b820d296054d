"""Episode ids as numpy arrays: the 64-bit numbers their 16 hex digits spell, sorted for set work.

A grid of 10^6 episodes holds 8 MB of ids this way (Python strings in a set cost about 200
bytes each). Sorted numbers are in the order of the sorted strings, so a grid's digest is that
of its sorted id strings. Ids that are not 16 hex digits (none mpcbench makes) are held as
fixed-width bytes; the two forms meet as bytes. Set work is numpy's: ``np.unique``,
``np.isin``, ``np.setdiff1d``.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Iterable
from typing import Any

import numpy as np

Ids = np.ndarray  # one episode id each: uint64 (16 hex digits) or fixed-width bytes (numpy "S")
WIDTH = 16  # hex digits of an episode id
CHUNK = 65_536  # ids hashed at a time (``digest``)
_HEX = re.compile(r"[0-9a-f]*")


def id_values(ids: Iterable[str] | Ids) -> Ids:
    """``ids`` as an array, in their order: numbers when every one is 16 hex digits, else bytes."""
    if isinstance(ids, np.ndarray) and (ids.dtype == np.uint64 or ids.dtype.kind == "S"):
        strings = ids if ids.dtype == np.uint64 else [bytes(i).decode("ascii", "replace") for i in ids]
        if isinstance(strings, np.ndarray):
            return strings
    else:
        strings = ids if isinstance(ids, list) else [str(i) for i in ids]
    text = "".join(strings)
    if len(text) == WIDTH * len(strings) and _HEX.fullmatch(text):
        return np.frombuffer(bytes.fromhex(text), dtype=">u8").astype(np.uint64)
    return np.array(strings, dtype="S") if strings else np.array([], dtype=np.uint64)


def as_bytes(ids: Ids) -> Ids:
    """``ids`` as fixed-width bytes (numbers spelled in 16 hex digits)."""
    if ids.dtype != np.uint64:
        return ids
    return np.frombuffer(ids.astype(">u8").tobytes().hex().encode("ascii"), dtype=f"S{WIDTH}")


def alike(a: Ids, b: Ids) -> tuple[Ids, Ids]:
    """``a`` and ``b`` in one form: as they are, or both as bytes."""
    return (a, b) if a.dtype == b.dtype or (a.dtype.kind == b.dtype.kind == "S") else (as_bytes(a), as_bytes(b))


def id_set(ids: Iterable[str] | Ids) -> Ids:
    """``ids`` sorted, each once (``np.unique``)."""
    return np.unique(id_values(ids))


def contains(held: Ids, values: Ids) -> np.ndarray:
    """Which of ``values`` are in ``held``: a boolean mask, in ``values``' order (``np.isin``)."""
    held, values = alike(held, values)
    return np.isin(values, held)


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
    if isinstance(ids, list):
        return id_set([str(i) for i in ids])
    if isinstance(ids, str) and isinstance(width, int) and width > 0 and len(ids) % width == 0:
        return id_set(np.frombuffer(ids.encode("ascii"), dtype=f"S{width}"))
    return None
