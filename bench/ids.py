"""Episode ids held compactly: arrays of 64-bit numbers, not Python strings in sets and dicts.

A grid's ids live from the scan of its folder to the end of the run. As Python strings in
sets and dicts they cost about 200 bytes an episode (200 MB at a million); as fixed-width
bytes (``S16``) 16; as the numbers they spell (an episode id is 16 hex digits: 64 bits), 8,
and numbers sort several times faster. Sorted numbers are in the order of the sorted
strings, so the grid's digest is the same. Ids that are not 16 hex digits (none mpcbench
makes) are held as fixed-width bytes, and the two forms meet as bytes (``contains``,
``joined``). An ``id_set`` is sorted and holds each id once, so membership is a binary
search (``contains``).
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Iterable, Iterator, Sequence
from typing import Any

import numpy as np

CHUNK = 65_536  # ids converted (or hashed) at a time, so that no list of a grid's strings is built
Ids = np.ndarray  # one episode id each: uint64 (16 hex digits) or fixed-width bytes (numpy "S")
WIDTH = 16  # hex digits of an episode id
_HEX = re.compile(r"[0-9a-f]*")


def _numbers(text: str, count: int) -> Ids | None:
    """``count`` ids of 16 hex digits, joined in ``text``, as numbers; ``None`` if they are not that."""
    if len(text) != WIDTH * count or not _HEX.fullmatch(text):
        return None
    return np.frombuffer(bytes.fromhex(text), dtype=">u8").astype(np.uint64)


def id_values(ids: Iterable[str] | Ids) -> Ids:
    """``ids`` as an array, in their order: numbers when every one is 16 hex digits, else bytes."""
    if isinstance(ids, np.ndarray) and ids.dtype == np.uint64:
        return ids
    if isinstance(ids, np.ndarray) and ids.dtype.kind == "S":
        # shorter ids are padded with NUL, which is not a hex digit: they stay bytes
        numbers = _numbers(ids.astype(f"S{WIDTH}").tobytes().decode("ascii", "replace"), len(ids)) \
            if ids.dtype.itemsize <= WIDTH else None
        return numbers if numbers is not None else ids
    strings = ids if isinstance(ids, list) else list(ids)
    numbers = _numbers("".join(strings), len(strings))
    if numbers is not None:
        return numbers
    values = np.array(strings, dtype="S")
    return values if len(values) else np.array([], dtype=np.uint64)


def _bytes(ids: Ids) -> Ids:
    """``ids`` as fixed-width bytes (numbers spelled in 16 hex digits)."""
    if ids.dtype != np.uint64:
        return ids
    return np.frombuffer(ids.astype(">u8").tobytes().hex().encode("ascii"), dtype=f"S{WIDTH}")


def _alike(a: Ids, b: Ids) -> tuple[Ids, Ids]:
    """``a`` and ``b`` in one form: as they are, or both as bytes."""
    return (a, b) if a.dtype == b.dtype or (a.dtype.kind == b.dtype.kind == "S") else (_bytes(a), _bytes(b))


def joined(arrays: Sequence[Ids]) -> Ids:
    """The ids of ``arrays``, one after the other (``np.concatenate``, in one form)."""
    if not arrays:
        return id_values([])
    if all(a.dtype == np.uint64 for a in arrays) or all(a.dtype.kind == "S" for a in arrays):
        return np.concatenate(arrays)
    return np.concatenate([_bytes(a) for a in arrays])


class Gathered:
    """Ids added a chunk (or an id) at a time, written into one array when their number is known.

    So that the chunks and their concatenation are not held at once at the end (80 MB more
    at 10^7 episodes). Chunks of another form (bytes), or past ``size``, are joined instead.
    """

    def __init__(self, size: int | None = None) -> None:
        self._into = np.empty(size, dtype=np.uint64) if size else None
        self._count = 0
        self._parts: list[Ids] = []
        self._strings: list[str] = []

    def append(self, eid: str) -> None:
        """Append one id, as a string: they are converted ``CHUNK`` at a time."""
        self._strings.append(eid)
        if len(self._strings) >= CHUNK:
            self.add(id_values(self._strings))
            self._strings = []

    def add(self, values: Ids) -> None:
        """Append ``values`` (``id_values``)."""
        into, n = self._into, self._count
        if into is not None and values.dtype == np.uint64 and n + len(values) <= len(into):
            into[n:n + len(values)] = values
            self._count += len(values)
            return
        if into is not None:  # not what was expected: the rest is joined
            self._parts, self._into = [into[:n]], None
        self._parts.append(values)

    def ids(self) -> Ids:
        """Every id added, in order."""
        if self._strings:
            self.add(id_values(self._strings))
            self._strings = []
        if self._into is not None:
            return self._into[:self._count]
        return joined(self._parts) if len(self._parts) != 1 else self._parts[0]


def id_set(ids: Iterable[str] | Ids) -> Ids:
    """``ids`` sorted, each once: what ``contains`` and ``np.array_equal`` take.

    One sorted copy and a byte an id to find repeats (``np.unique`` holds two copies); an
    array that is one already (grid-ids.npy) is returned as it is, not copied.
    """
    values = id_values(ids)
    if _is_set(values):
        return values
    values = np.sort(values)
    if len(values) < 2:
        return values
    new = np.empty(len(values), dtype=bool)
    new[0] = True
    np.not_equal(values[1:], values[:-1], out=new[1:])
    return values if new.all() else values[new]


TOP_BITS = 4  # an id set made a piece at a time (``set_pieces``) is split by its ids' top bits
PIECES = 1 << TOP_BITS


def set_pieces(ids: Iterable[str] | Ids) -> Iterator[Ids]:
    """``id_set(ids)`` a piece at a time, in order: each piece sorted, each id once, after the last piece's.

    Numeric ids are split by their top 4 bits, so that a 16th of them (hashes spread evenly)
    is held sorted at a time, not a sorted copy of them all (80 MB at 10^7 episodes). Ids
    held as bytes, and a small set, come in one piece.
    """
    values = id_values(ids)
    if values.dtype != np.uint64 or len(values) <= PIECES * CHUNK or _is_set(values):
        yield id_set(values)
        return
    shift = np.uint64(64 - TOP_BITS)
    for top in range(PIECES):
        piece = np.concatenate([c[(c >> shift) == top] for c in
                                (values[a:a + CHUNK] for a in range(0, len(values), CHUNK))])
        yield id_set(piece)


def _is_set(values: Ids) -> bool:
    """Whether ``values`` is sorted with no repeats, looked at a chunk at a time (no mask of them all)."""
    for start in range(0, len(values) - 1, CHUNK):
        piece = values[start:start + CHUNK + 1]
        if not (piece[1:] > piece[:-1]).all():
            return False
    return True


def _found(held: Ids, values: Ids) -> tuple[np.ndarray, np.ndarray]:
    """Where each of ``values`` is or would be in ``held`` (a non-empty ``id_set``), and whether it is."""
    at = np.minimum(np.searchsorted(held, values), len(held) - 1)
    return at, held[at] == values


def contains(held: Ids, values: Ids) -> np.ndarray:
    """Which of ``values`` are in ``held`` (an ``id_set``): a boolean mask, in ``values``' order."""
    if not len(held) or not len(values):
        return np.zeros(len(values), dtype=bool)
    held, values = _alike(held, values)
    found = np.empty(len(values), dtype=bool)
    for start in range(0, len(values), CHUNK):  # a chunk at a time: no positions of every value at once
        found[start:start + CHUNK] = _found(held, values[start:start + CHUNK])[1]
    return found


def positions(held: Ids, values: Ids) -> np.ndarray:
    """Where each of ``values`` is in ``held`` (an ``id_set``), -1 for those it lacks (8 bytes a value)."""
    at = np.full(len(values), -1, dtype=np.int64)
    if not len(held) or not len(values):
        return at
    held, values = _alike(held, values)
    for start in range(0, len(values), CHUNK):
        where, found = _found(held, values[start:start + CHUNK])
        at[start:start + CHUNK][found] = where[found]
    return at


class Marks:
    """A bit for each id of a set, by its position (``positions``): which have been seen.

    A grid's ids are 8 bytes each; their marks are an eighth of a byte each (1.25 MB at 10^7
    episodes), so that what is counted against a set does not hold a byte an id.
    """

    def __init__(self, size: int) -> None:
        self.size = size
        self.count = 0  # how many are marked
        self._bits = np.zeros((size + 7) // 8, dtype=np.uint8)

    def first(self, at: np.ndarray) -> np.ndarray:
        """Mark positions ``at`` (each ``>= 0``); which of them were not marked before (a repeat: its first)."""
        at = np.asarray(at, dtype=np.int64)
        byte, bit = at >> 3, np.left_shift(1, at & 7).astype(np.uint8)
        new = (self._bits[byte] & bit) == 0
        if len(at) > 1:  # a position twice in ``at``: only its first counts as new
            order = np.argsort(at, kind="stable")
            again = np.zeros(len(at), dtype=bool)
            again[order[1:]] = at[order[1:]] == at[order[:-1]]
            new &= ~again
        np.bitwise_or.at(self._bits, byte[new], bit[new])
        self.count += int(new.sum())
        return new

    def all(self) -> bool:
        """Whether every position is marked."""
        return self.count == self.size

    def marked(self, start: int, stop: int) -> np.ndarray:
        """Which of positions ``start:stop`` are marked (``start`` a multiple of 8)."""
        bits = np.unpackbits(self._bits[start // 8:(stop + 7) // 8], bitorder="little")
        return bits[:stop - start].astype(bool)


_MIXERS = ((0x9E3779B97F4A7C15, 0xBF58476D1CE4E5B9, 0x94D049BB133111EB),  # splitmix64's finalizer, and one
           (0xD6E8FEB86659FD93, 0xFF51AFD7ED558CCD, 0xC4CEB9FE1A85EC53))  # with MurmurHash3's constants


class Tally:
    """A fingerprint of a multiset of ids, added in any order: their count, two sums of two mixes of each.

    Each sum is mod 2^64, of a different 64-bit mix of the ids. Two multisets with the same
    tally differ with a chance of about 2^-128, so a set too large to hold sorted (16 bytes
    an id, 160 MB at 10^7) is compared with another a row group at a time: each id once, and
    no other, is the same tally as the set's.
    """

    def __init__(self) -> None:
        self.count = 0
        self.sums = [0, 0]

    def add(self, values: Ids) -> None:
        """Count ``values`` (``id_values``) in."""
        numbers = values if values.dtype == np.uint64 else _as_numbers(values)
        with np.errstate(over="ignore"):
            for k, (add, m1, m2) in enumerate(_MIXERS):
                z = numbers + np.uint64(add)
                z = (z ^ (z >> np.uint64(30))) * np.uint64(m1)
                z = (z ^ (z >> np.uint64(27))) * np.uint64(m2)
                self.sums[k] = (self.sums[k] + int(np.sum(z ^ (z >> np.uint64(31)), dtype=np.uint64))) % 2**64
        self.count += len(values)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Tally) and (self.count, self.sums) == (other.count, other.sums)

    __hash__ = None  # type: ignore[assignment]  # it changes as ids are added


def _as_numbers(values: Ids) -> Ids:
    """Ids held as bytes as numbers: those of 16 hex digits the number they spell, others a hash of them."""
    out = np.empty(len(values), dtype=np.uint64)
    for k, v in enumerate(values.tolist()):
        text = v.decode("ascii", "replace")
        out[k] = int(text, 16) if len(text) == WIDTH and _HEX.fullmatch(text) else \
            int.from_bytes(hashlib.blake2b(v, digest_size=8).digest(), "big")
    return out


def same(a: Ids, b: Ids) -> bool:
    """Whether two id sets hold the same ids."""
    return len(a) == len(b) and bool(np.array_equal(*_alike(a, b)))


def id_strings(ids: Ids) -> list[str]:
    """The ids as Python strings (for a small set, or one row group)."""
    return [bytes(i).decode() for i in _bytes(ids)]


def column_ids(table: Any) -> Ids:
    """A table's episode_id column as ``id_values``."""
    return id_values(table.column("episode_id").to_pylist())


def digest(ids: Ids | Iterable[Ids]) -> str:
    """The hash of sorted ids joined by newlines (a grid's identity), without joining them all at once.

    ``ids``: an ``id_set``, or its pieces in order (``set_pieces``).
    """
    h = hashlib.sha256()
    first = True
    for piece in [ids] if isinstance(ids, np.ndarray) else ids:
        for start in range(0, len(piece), CHUNK):
            if not first:
                h.update(b"\n")
            h.update(b"\n".join(_bytes(piece[start:start + CHUNK]).tolist()))
            first = False
    return h.hexdigest()[:16]


def unpack(data: dict[str, Any]) -> Ids | None:
    """The ids an older grid.json holds (a string of fixed-width ids, or a list) as an ``id_set``, or ``None``."""
    ids, width = data.get("ids"), data.get("id_width")
    if isinstance(ids, list):
        return id_set(map(str, ids))
    if isinstance(ids, str) and isinstance(width, int) and width > 0 and len(ids) % width == 0:
        return id_set(np.frombuffer(ids.encode("ascii"), dtype=f"S{width}"))
    return None
