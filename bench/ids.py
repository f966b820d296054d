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
import os
import re
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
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


SPILL_AT = 1 << 21  # numeric ids a grid holds in memory (16 MB) before they go to a scratch file


def spill_at() -> int:
    """How many ids ``Gathered`` holds before it spills: ``$MPCBENCH_SPILL`` (a count), else ``SPILL_AT``."""
    raw = os.environ.get("MPCBENCH_SPILL", "").strip()
    return int(raw) if raw.isdigit() and int(raw) > 0 else SPILL_AT


class Spilled:
    """Numeric ids in their order, in an unnamed scratch file in the run folder: memory holds none of them.

    A grid of 10^8 episodes has 800 MB of ids, which the start-up needs until grid-ids.npy
    holds them sorted. The file (``tempfile.TemporaryFile``: no name on Linux, or unlinked
    as soon as made) is gone when it is closed or its process ends, however the run ends,
    and nothing that lists or clears the folder sees it. Read a range at a time (``pread``);
    a slice or positions give an array (``__getitem__``).
    """

    dtype = np.dtype(np.uint64)

    def __init__(self, where: Path) -> None:
        self._file = tempfile.TemporaryFile(dir=where, prefix=".mpcbench-ids-", suffix=".tmp")
        self._where = where
        self._size = 0
        self._pick: Picked | None = None

    def add(self, values: Ids) -> None:
        """Append ``values`` (numbers). A full disk names the folder (an ``OSError``, one line from the CLI)."""
        if self._pick is not None:
            raise TypeError("a view of spilled ids takes none")
        try:
            self._file.write(np.ascontiguousarray(values, dtype=np.uint64).data)  # no copy of them as bytes
            self._file.flush()
        except OSError as exc:
            raise OSError(exc.errno, f"out = '{self._where}': no room for the grid's episode ids there "
                                     f"({exc.strerror})") from None
        self._size += len(values)

    def view(self, pick: Picked) -> Spilled:
        """The ids at positions ``pick``, in that order, read from the same file when asked for."""
        seen = Spilled.__new__(Spilled)
        seen._file, seen._where, seen._size = self._file, self._where, self._size
        seen._pick = pick if self._pick is None else Picked.listing(self._pick[pick[0:len(pick)]], self._size)
        return seen

    def __len__(self) -> int:
        return len(self._pick) if self._pick is not None else self._size

    def _read(self, start: int, stop: int) -> Ids:
        out = np.empty(max(stop - start, 0), dtype=np.uint64)
        view, offset = out.data.cast("B"), start * 8
        while len(view):
            n = os.preadv(self._file.fileno(), [view[:1 << 28]], offset)
            if n <= 0:
                raise OSError(f"scratch ids: {len(view)} bytes missing at {offset}")
            view, offset = view[n:], offset + n
        return out

    def __getitem__(self, k: slice | np.ndarray) -> Ids:
        if self._pick is not None:
            return self._take(self._pick[k])
        if isinstance(k, slice):
            start, stop, step = k.indices(self._size)
            return self._read(start, stop) if step == 1 else self._take(np.arange(start, stop, step))
        return self._take(k)

    def _take(self, k: np.ndarray) -> Ids:
        at = np.asarray(k, dtype=np.int64)
        got = np.empty(len(at), dtype=np.uint64)
        if not len(at):
            return got
        order = np.argsort(at, kind="stable")
        window = at[order] // CHUNK  # read each CHUNK of the file that holds one of them, once
        bounds = np.flatnonzero(np.diff(window)) + 1
        for lo, hi in zip([0, *bounds.tolist()], [*bounds.tolist(), len(at)], strict=True):
            w = int(window[lo])
            piece = self._read(w * CHUNK, min((w + 1) * CHUNK, self._size))
            got[order[lo:hi]] = piece[at[order[lo:hi]] - w * CHUNK]
        return got

    def chunks(self) -> Iterator[Ids]:
        """The ids ``CHUNK`` at a time, in order."""
        for start in range(0, len(self), CHUNK):
            yield self[start:start + CHUNK]


class Gathered:
    """Ids added a chunk (or an id) at a time, written into one array when their number is known.

    So that the chunks and their concatenation are not held at once at the end (80 MB more
    at 10^7 episodes). Chunks of another form (bytes), or past ``size``, are joined instead.
    ``spill``: the run folder, where numeric ids past ``spill_at()`` go (``Spilled``), so that a
    grid's ids are not held at all; if no file can be made there, they are held.
    """

    def __init__(self, size: int | None = None, spill: Path | None = None) -> None:
        self._limit = spill_at() if spill is not None else None
        self._spill_to = spill
        self._spilled: Spilled | None = None
        start = min(size, self._limit) if size and self._limit else size
        self._into = np.empty(start, dtype=np.uint64) if start else None
        self._count = 0  # how many ``_into`` holds
        self._held_n = 0  # how many are held, in ``_into`` or ``_parts``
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
        if self._spilled is not None:
            if values.dtype == np.uint64:
                self._spilled.add(values)
                return
            self._parts, self._spilled = [self._spilled[0:len(self._spilled)]], None  # bytes: all held, joined
            self._limit = None
        if self._limit is not None and self._held_n + len(values) > self._limit and values.dtype == np.uint64:
            self._spill(values)
            return
        self._held_n += len(values)
        into, n = self._into, self._count
        if into is not None and values.dtype == np.uint64 and n + len(values) <= len(into):
            into[n:n + len(values)] = values
            self._count += len(values)
            return
        if into is not None:  # not what was expected: the rest is joined
            self._parts, self._into = [into[:n]], None
        self._parts.append(values)

    def _spill(self, values: Ids) -> None:
        """Move what is held, and ``values``, to a scratch file in the run folder (held if none can be made)."""
        held = self._held()
        if held.dtype == np.uint64:
            try:
                assert self._spill_to is not None
                self._spill_to.mkdir(parents=True, exist_ok=True)
                spilled = Spilled(self._spill_to)
            except OSError:  # not a folder mpcbench can write: it is refused later, in one line
                self._limit = None
            else:
                spilled.add(held)
                spilled.add(values)
                self._spilled, self._into, self._parts, self._count, self._held_n = spilled, None, [], 0, 0
                return
        self._limit = None  # held as bytes, or nowhere to spill: held, and joined
        self.add(values)

    def _held(self) -> Ids:
        if self._into is not None:
            return self._into[:self._count]
        return joined(self._parts) if len(self._parts) != 1 else self._parts[0]

    def ids(self) -> Ids | Spilled:
        """Every id added, in order (a ``Spilled`` once they went to the run folder)."""
        if self._strings:
            self.add(id_values(self._strings))
            self._strings = []
        return self._spilled if self._spilled is not None else self._held()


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


TOP_BITS = 4  # an id set made a piece at a time (``set_pieces``) is split by its ids' top bits, at least 4
PIECES = 1 << TOP_BITS
PIECE_IDS = 1 << 20  # ids a piece holds at most, about (8 MB): a larger grid is split by more top bits


def _top_bits(count: int) -> int:
    """How many top bits split ``count`` ids into pieces of about ``PIECE_IDS`` at most (4 to 16)."""
    return min(16, max(TOP_BITS, (max(count - 1, 0) // PIECE_IDS).bit_length()))


def set_pieces(ids: Iterable[str] | Ids | Spilled) -> Iterator[Ids]:
    """``id_set(ids)`` a piece at a time, in order: each piece sorted, each id once, after the last piece's.

    Numeric ids are split by their top bits (4, or more for more than 16 pieces of
    ``PIECE_IDS``), so that a piece of them (hashes spread evenly) is held sorted at a
    time, not a sorted copy of them all (80 MB at 10^7 episodes). Each piece is one pass
    over the ids, a chunk at a time: over a ``Spilled`` grid's file, none of them held. Ids
    held as bytes, and a small set, come in one piece.
    """
    values = ids if isinstance(ids, Spilled) else id_values(ids)
    if values.dtype != np.uint64 or len(values) <= PIECES * CHUNK or _is_set(values):
        yield id_set(values if isinstance(values, np.ndarray) else values[0:len(values)])
        return
    bits = _top_bits(len(values))
    shift = np.uint64(64 - bits)
    for top in range(1 << bits):
        piece = np.concatenate([c[(c >> shift) == top] for c in
                                (values[a:a + CHUNK] for a in range(0, len(values), CHUNK))])
        yield id_set(piece)


def _is_set(values: Ids | Spilled) -> bool:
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

    def has(self, at: np.ndarray) -> np.ndarray:
        """Which of positions ``at`` (each ``>= 0``) are marked."""
        at = np.asarray(at, dtype=np.int64)
        return (self._bits[at >> 3] & np.left_shift(1, at & 7).astype(np.uint8)) != 0

    def all(self) -> bool:
        """Whether every position is marked."""
        return self.count == self.size

    def marked(self, start: int, stop: int) -> np.ndarray:
        """Which of positions ``start:stop`` are marked (``start`` a multiple of 8)."""
        bits = np.unpackbits(self._bits[start // 8:(stop + 7) // 8], bitorder="little")
        return bits[:stop - start].astype(bool)


PICK_BLOCK = 1 << 16  # positions a ``Picked`` counts its marks by
_ONES = np.array([bin(b).count("1") for b in range(256)], dtype=np.int64)  # set bits in each byte


class Picked:
    """Ascending positions in a grid, held as a bit each (``Marks``), read by index like an array of them.

    What a resume still has to run is a subset of the grid's positions: 8 bytes each as a
    list, an eighth of a byte an episode of the grid as marks. ``[a:b]`` and ``[indices]``
    give positions, found through the number of marks in each ``PICK_BLOCK`` positions.
    """

    def __init__(self, marks: Marks) -> None:
        self._bits = marks._bits
        per = PICK_BLOCK // 8
        counts = [int(_ONES[self._bits[a:a + per]].sum()) for a in range(0, len(self._bits), per)]
        self._rank = np.cumsum([0, *counts], dtype=np.int64)  # marks before each block

    @classmethod
    def listing(cls, at: np.ndarray, size: int) -> Picked:
        """``at`` (ascending positions below ``size``) as a ``Picked``."""
        marks = Marks(size)
        marks.first(np.asarray(at, dtype=np.int64))
        return cls(marks)

    def __len__(self) -> int:
        return int(self._rank[-1])

    def _block(self, b: int) -> np.ndarray:
        per = PICK_BLOCK // 8
        return np.flatnonzero(np.unpackbits(self._bits[b * per:(b + 1) * per], bitorder="little")) + b * PICK_BLOCK

    def __getitem__(self, k: slice | np.ndarray) -> np.ndarray:
        if isinstance(k, slice):
            start, stop, step = k.indices(len(self))
            if step != 1:
                return self[np.arange(start, stop, step, dtype=np.int64)]
            if stop <= start:
                return np.zeros(0, dtype=np.int64)
            first, last = (np.searchsorted(self._rank, [start, stop - 1], side="right") - 1).tolist()
            blocks = np.flatnonzero(np.diff(self._rank[first:last + 2])) + first  # those holding any
            got = np.concatenate([self._block(int(b)) for b in blocks])
            return got[start - int(self._rank[first]):stop - int(self._rank[first])]
        at = np.asarray(k, dtype=np.int64)
        at = np.where(at < 0, at + len(self), at)
        if len(at) and (at.min() < 0 or at.max() >= len(self)):
            raise IndexError(f"position {int(at.max())} of {len(self)}")
        got = np.empty(len(at), dtype=np.int64)
        block = np.searchsorted(self._rank, at, side="right") - 1
        for b in np.unique(block).tolist():
            mine = block == b
            got[mine] = self._block(b)[at[mine] - self._rank[b]]
        return got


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
